"""`occ map`: the driver. Each scene of a prediction store is fused under each sensor model into one
global map (occnet.deploy.fusion: the update rule and its reasons), saved as .npz + .png (and ROS
map_server maps, occnet.deploy.map_output), and, with a dataset store, scored against the reference
map of its lidar ground truth (occnet.deploy.map_scores) into map_eval.json.

Sensor models (per target frame, in its sensor frame): `net` the net's stored class probabilities,
`delta` / `gaussian` the classic ISMs of occnet.eval.baselines over the frame's K sweeps,
`raytrace` labelgen.raytrace on the K-sweep input grid (`scene_measurements`).
"""
from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from labelgen.grid import IGNORE, UNOBSERVED, GridSpec
from labelgen.store import read_array
from occnet.deploy.fusion import FUSIONS, MapParams, Mapper, fuse, map_grid, time_order
from occnet.deploy.map_output import free_pr_figure, render_png, write_ros_map
from occnet.deploy.map_scores import (add_counts, claim_counts, claim_scores, map_counts, map_scores, pr_thresholds,
                                      precision_at_recall, track_distance)

SENSOR_MODELS = ("net", "delta", "gaussian", "raytrace")


def default_ism_params(ism: str, params: MapParams = MapParams()):
    """Classic ISM parameters when none were chosen on a val split: the mapper's own hit / miss
    log-odds per sweep, a frame's class by the sign of its log-odds (p > 0.5 occupied, < 0.5 free),
    sigma_r 0.5 m and sigma_theta 1.5 deg (ARS408 range and azimuth accuracy, about)."""
    from occnet.eval.baselines import ISMParams
    from occnet.eval.ism_fit import SIGMA_GRID
    l_hit, l_miss, _, _ = params.logodds()
    sr, st = SIGMA_GRID[0] if ism == "gaussian" else (None, None)
    return ISMParams(ism, l_hit, l_miss, 1e-9, -1e-9, sr, st)


def check_pred_grid(g, where) -> GridSpec:
    """The sensor grid of a prediction store; StoreError (one line) when its probs / inputs are of another grid."""
    from labelgen.common.errors import StoreError
    grid = GridSpec.from_dict(g.attrs["grid"])
    for name in ("probs", "inputs"):
        if name in g and tuple(g[name].shape[-2:]) != grid.shape:
            raise StoreError(f"{where}: {name} is {tuple(g[name].shape[-2:])} cells per frame but the store's grid "
                             f"{grid.to_dict()} has {grid.shape}; a prediction store from another grid, rerun occ predict")
    return grid


def scene_classes(g, rows: slice, model: str, ism_params=None, chunk: int = 256) -> np.ndarray:
    """Class grids (n, H, W) uint8 of pred-store frames `rows` under a sensor model, in store order."""
    return scene_measurements(g, rows, model, "classes", ism_params, chunk=chunk)[1]


def scene_measurements(g, rows: slice, model: str, fusion: str = "classes", ism_params=None,
                       params: MapParams = MapParams(), chunk: int = 256) -> tuple[str, np.ndarray]:
    """What a sensor model gives the mapper for pred-store frames `rows`, in store order:
    ("classes", (n, H, W) uint8) under --fusion classes and for raytrace; under probabilistic
    ("probs", (n, 3, H, W) uint8 * 255) for the net and ("logodds", (n, H, W) float32, the ISM's
    l_occ * OCC + l_free * FREE of the frame's K sweeps) for delta / gaussian."""
    grid = GridSpec.from_dict(g.attrs["grid"])
    k = int(g.attrs["frames"])
    if model not in SENSOR_MODELS:
        raise ValueError(f"sensor model {model!r}: expected one of {', '.join(SENSOR_MODELS)}")
    kind = "classes" if fusion == "classes" or model == "raytrace" else ("probs" if model == "net" else "logodds")
    off_all = read_array(g, "points/offsets", slice(rows.start, rows.stop + 1)) if model in ("delta", "gaussian") else None
    parts = []
    for s in range(rows.start, rows.stop, chunk):
        e = min(s + chunk, rows.stop)
        if model == "net":
            q = read_array(g, "probs", slice(s, e))
            out = q if kind == "probs" else q.argmax(1).astype(np.uint8)
        elif model == "raytrace":
            from occnet.eval.baselines import raytrace_baseline
            out = raytrace_baseline(read_array(g, "inputs", slice(s, e)), grid)
        else:
            from occnet.eval.baselines import classify_evidence, ism_evidence
            off = off_all[s - rows.start:e - rows.start + 1]
            a, b = int(off[0]), int(off[-1])
            p = ism_params or default_ism_params(model, params)
            kw = {"sigma_r": p.sigma_r, "sigma_theta_deg": p.sigma_theta_deg} if model == "gaussian" else {}
            xy, sxy, age = (read_array(g, f"points/{f}", slice(a, b)) for f in ("xy", "sensor_xy", "age"))
            occ, free = ism_evidence(off - a, xy, sxy, age, k, grid, model, **kw)
            if kind == "logodds":
                out = (np.float32(p.l_occ) * occ + np.float32(p.l_free) * free.astype(np.float32)).astype(np.float32)
            else:
                out = classify_evidence(occ, free, p.l_occ, p.l_free, p.tau_occ, p.tau_free)
        parts.append(out)
    if parts:
        return kind, np.concatenate(parts)
    shape = (0, 3) + grid.shape if kind == "probs" else (0,) + grid.shape
    return kind, np.zeros(shape, np.float32 if kind == "logodds" else np.uint8)


def fuse_stream(kind: str, frames: np.ndarray, poses: np.ndarray, order: np.ndarray, mgrid: GridSpec,
                sensor_grid: GridSpec, params: MapParams = MapParams(), fusion: str = "classes",
                clusters: np.ndarray | None = None) -> Mapper:
    """Fuse scene_measurements' frames one by one in `order` (time order): each frame's update touches
    only its footprint, as a car would fuse each frame when it arrives. clusters (n, H, W): the frames'
    radar input grids, for the net's visibility gating (kind "probs", params.visibility "gated")."""
    m = Mapper(mgrid, sensor_grid, params, fusion)
    if kind == "probs" and clusters is not None:
        for i in order:
            m.add_probs(frames[i], poses[i], clusters[i])
        return m
    add = {"classes": m.add, "logodds": m.add_logodds, "probs": m.add_probs}[kind]
    for i in order:
        add(frames[i], poses[i])
    return m


def scene_clusters(g, rows: slice, kind: str, params: MapParams) -> np.ndarray | None:
    """The radar input grids (n, H, W) of pred-store frames `rows` when the net's frames are gated, else None."""
    return read_array(g, "inputs", rows) if kind == "probs" and params.visibility == "gated" else None


def fusion_benchmark(pred, model: str = "net", fusion: str = "probabilistic", scene: str | None = None,
                     params: MapParams = MapParams(), repeat: int = 1) -> dict:
    """Time streaming map fusion alone (the frames of one scene already read and evaluated by the
    sensor model): {"frames", "seconds", "frames_per_s", ...}, for bench/predict.py. The first call
    of each kernel (numba compile or cache load) is run once before timing."""
    import time
    from occnet.deploy.pred_store import open_pred, scene_slices
    g = open_pred(pred)
    sgrid = check_pred_grid(g, pred)
    slices = scene_slices(g)
    name = scene or next(iter(slices))
    rows = slices[name]
    poses = read_array(g, "frames/pose", rows)
    order = time_order(read_array(g, "frames/timestamp", rows), read_array(g, "frames/channel", rows))
    kind, frames = scene_measurements(g, rows, model, fusion, params=params)
    clusters = scene_clusters(g, rows, kind, params)
    mgrid = map_grid(poses, sgrid, params.res)
    fuse_stream(kind, frames[:1], poses[:1], np.zeros(1, np.int64), mgrid, sgrid, params, fusion,
                None if clusters is None else clusters[:1])  # warm-up
    t = time.perf_counter()
    for _ in range(repeat):
        fuse_stream(kind, frames, poses, order, mgrid, sgrid, params, fusion, clusters)
    sec = (time.perf_counter() - t) / repeat
    return {"scene": name, "model": model, "fusion": fusion, "visibility": params.visibility if kind == "probs" else None,
            "frames": int(len(order)), "seconds": sec,
            "frames_per_s": len(order) / sec if sec > 0 else float("inf"), "map_cells": int(mgrid.rows * mgrid.cols)}


# ---------------------------------------------------------------- the driver

def ignore_to_unobserved(labels: np.ndarray) -> np.ndarray:
    """Ground-truth codes -> measurement classes: IGNORE cells (ego body, outside the FOV) measure nothing."""
    out = labels.copy()
    out[labels == IGNORE] = UNOBSERVED
    return out


def reference_scene(store_g, scene: str):
    """(class grids, poses) of a dataset store's frames of `scene` in time order: lidar ground truth,
    IGNORE as no measurement. None if the store lacks the scene."""
    names = store_g.attrs["scenes"]
    if scene not in names:
        return None
    sc = store_g["frames/scene"][:]
    idx = np.flatnonzero(sc == names.index(scene))
    if idx.size == 0:
        return None
    a, b = int(idx[0]), int(idx[-1]) + 1  # a scene's frames are consecutive in the store
    order = time_order(store_g["frames/timestamp"][a:b], store_g["frames/channel"][a:b])
    return ignore_to_unobserved(read_array(store_g, "labels", slice(a, b)))[order], store_g["frames/pose"][a:b][order]


def build_maps(pred, out, models=("net",), params: MapParams = MapParams(), store=None, ism_params=None,
               scenes=None, overwrite: bool = False, progress=None, fusion: str = "probabilistic",
               export: tuple = (), gate_params=None, choose_gate: bool = False, workers: int = 1) -> dict:
    """Fuse every scene of the prediction store `pred` under each sensor model into out/<scene>/<model>.npz
    (log-odds float32, class uint8, the map grid) and .png; fusion: probabilistic | classes (module doc);
    export ("ros",): also <model>.pgm + <model>.yaml (map_server). With `store` (a dataset store)
    also the reference map and out/map_eval.json (per model: the scores of map_scores).
    choose_gate: `pred` holds the store's val scenes; the visibility gate's operating point is chosen
    on them (occnet.deploy.gate) into out/gate.json and the maps are gated at it. gate_params: a
    gate.json (or its folder) whose blocker and free threshold the gated net map takes. workers: scenes
    fused in parallel processes, the gate's sweep too (the same files and scores for any number)."""
    import time
    from dataclasses import replace
    from labelgen.common.atomic import write_json
    from labelgen.common.errors import ConfigError, StoreError, check_int
    from labelgen.names import check_name, inside
    from occnet.deploy.pred_store import open_pred, scene_slices
    out = Path(out)
    bad = [m for m in models if m not in SENSOR_MODELS]
    if bad or not models:
        raise ConfigError(f"models {','.join(models)}: expected net, delta, gaussian, raytrace or all", param="models",
                          value=",".join(models))
    if fusion not in FUSIONS:
        raise ConfigError(f"fusion {fusion!r}: expected {' or '.join(FUSIONS)}", param="fusion", value=fusion)
    bad = [e for e in export if e != "ros"]
    if bad:
        raise ConfigError(f"export {bad[0]!r}: expected ros", param="export", value=bad[0])
    summary_path = out / "maps.json"
    if summary_path.exists() and not overwrite:
        raise StoreError(f"{out}: already holds maps (maps.json); pass --overwrite to replace them")
    if gate_params is not None:
        from occnet.deploy.gate import load_gate_params
        if choose_gate or params.visibility != "gated" or fusion != "probabilistic":
            raise ConfigError(f"gate_params {gate_params}: only with --visibility gated under --fusion probabilistic "
                              f"and without --choose-gate", param="gate_params", value=str(gate_params))
        params = replace(params, **load_gate_params(gate_params))
    if fusion == "classes":  # argmax classes carry no p_free to gate: the maps.json / map_eval.json say so
        params = replace(params, visibility="none")
    check_int("workers", workers)
    if choose_gate:
        if store is None or fusion != "probabilistic" or "net" not in models:
            raise ConfigError("choose_gate: needs --store (a dataset store: its val split's lidar reference), "
                              "--fusion probabilistic and net among --models", param="choose_gate", value=True)
    g = open_pred(pred)
    sgrid = check_pred_grid(g, pred)
    slices = scene_slices(g)
    if isinstance(scenes, int) and not isinstance(scenes, bool):  # a count N: the first N of the store
        if scenes < 1:
            raise ConfigError(f"scenes {scenes}: expected a positive count or scene names", param="scenes", value=scenes)
        scenes = list(slices)[:scenes]
    names = list(slices) if not scenes else list(scenes)
    unknown = [s for s in names if s not in slices]
    if unknown:
        raise ConfigError(f"scenes {unknown[0]!r}: not in {pred} (it has {', '.join(list(slices)[:5])})",
                          param="scenes", value=unknown[0])
    ref_g = None
    if store is not None:
        from labelgen.store import open_store
        ref_g = open_store(store)
        if not set(names) & set(ref_g.attrs["scenes"]):
            raise StoreError(f"{store}: has none of the prediction store's scenes ({', '.join(names[:3])}, ...)")
        if GridSpec.from_dict(ref_g.attrs["grid"]) != sgrid:
            raise StoreError(f"{pred}: a prediction store from another grid ({sgrid.to_dict()}) than the reference "
                             f"store {store} ({ref_g.attrs['grid']}); predict with a net trained on that grid")
    def isms_of(names) -> dict:  # the ISMs' parameters: eval's val choice from --ism-params, else the defaults
        if ism_params is None:
            return {m: default_ism_params(m, params) for m in names}
        from occnet.eval.evaluate import load_ism_params
        return {m: load_ism_params(ism_params, m, int(g.attrs["frames"])) for m in names}
    ism_p = isms_of([m for m in models if m in ("delta", "gaussian")])
    for name in names:  # every scene's map grid (its size under --res) checked before anything is written
        map_grid(read_array(g, "frames/pose", slices[name]), sgrid, params.res)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with scene_pool(workers, len(names), pred, store) as pool:  # one pool for the gate's sweep and the maps
        gate = None
        if choose_gate:
            from occnet.deploy.gate import GATE_FILE, gate_record, sweep_gate
            gp = isms_of(("delta", "gaussian"))  # the baselines' val maps: the chooser's bar
            gate = gate_record(sweep_gate(g, ref_g, pred, store, gp, params, pool=pool), pred, store)
            write_json(out / GATE_FILE, gate, indent=1)
            params = replace(params, **gate["gate"])
        per_scene, totals, seconds = {}, {m: None for m in models}, {m: 0.0 for m in models}
        claims, thresholds = {m: None for m in models}, pr_thresholds(params, fusion)
        jobs = [(name, slices[name], inside(out, out / check_name(name, f"{pred}: scene", StoreError), StoreError),
                 models, fusion, ism_p, params, export, thresholds) for name in names]
        for si, (name, entry, counts, claim, sec) in enumerate(over_scenes(map_scene, jobs, pool, g, ref_g)):
            for m in models:  # integer counts, summed in scene order
                seconds[m] += sec[m]
                if claim[m] is not None:
                    claims[m] = add_counts(claims[m], claim[m])
                if counts[m] is not None:
                    totals[m] = add_counts(totals[m], counts[m])
            per_scene[name] = entry
            if progress:
                progress(si + 1, len(names), name)
    summary = {"pred": str(pred), "net": g.attrs.get("net"), "params": params.to_dict(), "models": list(models),
               "fusion": fusion, "export": list(export),
               "ism_params": {m: p.to_dict() for m, p in ism_p.items()}, "scenes": per_scene,
               "gate_params": None if gate_params is None else str(gate_params),
               "gate": None if gate is None else {k: gate[k] for k in ("gate", "meets_bar", "chosen", "gaussian", "bar")},
               "seconds": {m: round(v, 2) for m, v in seconds.items()}, "total_seconds": round(time.time() - t0, 2)}
    if ref_g is not None:
        net = g.attrs.get("net") or {}
        ev = {"store": str(store), "pred": str(pred), "K": int(g.attrs["frames"]), "fusion": fusion,
              "window": g.attrs.get("window"),
              "net": {k: net.get(k) for k in ("backend", "path", "sha256", "frames", "calibration")},
              "definition": "maps vs the reference map (the store's lidar ground truth fused by the classes mapper): "
                            "miou = mean of free and occupied IoU over the cells the reference observes; "
                            "false_free_share = share of the map's free cells the reference does not call free; "
                            "occupied_recall = share of the reference's occupied cells the map calls occupied; "
                            "miou3 = mean IoU of free, occupied, unobserved over every cell any model of this run "
                            "or the reference maps",
              "models": {m: map_scores(totals[m]) for m in models if totals[m] is not None},
              "scenes": {n: e["models"] for n, e in per_scene.items()}, "params": params.to_dict(),
              "ism_params": summary["ism_params"]}
        add_claim_scores(ev, claims, thresholds, out, fusion)
        write_json(out / "map_eval.json", ev, indent=1)
        summary["evaluation"] = ev["models"]
    write_json(summary_path, summary, indent=1, default=str)
    return summary


def map_scene(g, ref_g, name: str, rows: slice, sdir: Path, models, fusion: str, ism_p: dict, params: MapParams,
              export, thresholds) -> tuple:
    """One scene of build_maps: each model's map (and the reference's, with a dataset store ref_g) fused and
    saved into sdir -> (name, its maps.json entry, per model its map_counts, its claim_counts (None without
    a reference) and its fusion seconds). The scores it returns are integer counts: any order sums them alike."""
    import time
    poses = read_array(g, "frames/pose", rows)
    order = time_order(read_array(g, "frames/timestamp", rows), read_array(g, "frames/channel", rows))
    sgrid = GridSpec.from_dict(g.attrs["grid"])
    mgrid = map_grid(poses, sgrid, params.res)
    sdir.mkdir(exist_ok=True)
    entry = {"map_grid": mgrid.to_dict(), "frames": int(rows.stop - rows.start), "models": {}}
    ref_cls = None
    if ref_g is not None:
        ref = reference_scene(ref_g, name)
        if ref is not None:
            rm = fuse(ref[0], ref[1], mgrid, GridSpec.from_dict(ref_g.attrs["grid"]), params)
            ref_cls = rm.classes()
            _save_map(sdir / "reference", rm, name, "reference (lidar ground truth)", export)
            entry["reference_frames"] = int(len(ref[1]))
    maps, claims, counts, seconds = {}, {m: None for m in models}, {m: None for m in models}, {}
    dist = track_distance(mgrid, poses[:, :2, 3]) if ref_cls is not None else None
    for m in models:
        t = time.time()
        kind, frames = scene_measurements(g, rows, m, fusion, ism_p.get(m), params)
        mp = fuse_stream(kind, frames, poses, order, mgrid, sgrid, params, fusion, scene_clusters(g, rows, kind, params))
        del frames
        seconds[m] = time.time() - t
        maps[m] = _save_map(sdir / m, mp, name, f"{m} ({fusion})", export)
        if ref_cls is not None:
            claims[m] = claim_counts(maps[m], ref_cls, dist, mp.lo, mp.seen, thresholds)
    if ref_cls is not None:
        # every cell any model or the reference maps: the three-class score's domain
        mapped = ref_cls != UNOBSERVED
        for c in maps.values():
            mapped |= c != UNOBSERVED
        for m, c in maps.items():
            counts[m] = map_counts(c, ref_cls, mapped)
            entry["models"][m] = map_scores(counts[m])
    return name, entry, counts, claims, seconds


_WORKER: dict = {}


def _init_worker(pred, store) -> None:
    """A map worker's stores, opened once (the parent checked them); Ctrl-C is the parent's to handle."""
    import signal
    from labelgen.store import open_store
    from occnet.deploy.pred_store import open_pred
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["g"] = open_pred(pred, check_chunks=False)
    _WORKER["ref_g"] = None if store is None else open_store(store)


def _call_in_worker(job):
    fn, args = job
    return fn(_WORKER["g"], _WORKER["ref_g"], *args)


@contextlib.contextmanager
def scene_pool(workers: int, n_scenes: int, pred, store):
    """Processes that fuse scenes, each opening the prediction store `pred` and the dataset store `store`
    (or None) once; None (this process) for one worker or one scene. One pool serves every over_scenes of a
    call (the gate's sweep, then the maps)."""
    if workers <= 1 or n_scenes <= 1:
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    # spawned, not forked: a process that already ran numba's OpenMP pool (a test, an earlier map) cannot fork
    with ProcessPoolExecutor(max_workers=min(workers, n_scenes), mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=(str(pred), None if store is None else str(store))) as pool:
        yield pool


def over_scenes(fn, jobs: list, pool, g, ref_g):
    """fn(g, ref_g, *job) for each job, yielded in job order: in this process (pool None) or in scene_pool's
    processes, on their own handles of the same stores."""
    if pool is None:
        for job in jobs:
            yield fn(g, ref_g, *job)
        return
    yield from pool.map(_call_in_worker, [(fn, job) for job in jobs])


def add_claim_scores(ev: dict, claims: dict, thresholds: np.ndarray, out: Path, fusion: str) -> None:
    """Into map_eval `ev`: per model the distance bands and the free PR curve (claim_scores), the free
    precision at the Gaussian ISM's free recall (when the run maps gaussian); the curves' plot out/free_pr.png."""
    sc = {m: claim_scores(c, thresholds) for m, c in claims.items() if c is not None}
    if not sc:
        return
    ev["bands_definition"] = ("map cells by distance from the radar track (the nearest position of any radar over "
                              "the drive, m): false_free_share of the map's free cells, free_recall of the "
                              "reference's free cells; free_pr: a map thresholded at log-odds t calls a seen cell "
                              "free if l < t, precision = share of those the reference calls free, recall = share of "
                              "the reference's free cells called free; free_precision_at_gaussian_recall: the best "
                              "precision of a threshold whose recall reaches the Gaussian ISM map's free recall")
    g_rec = None
    if "gaussian" in ev["models"]:
        cg = claims["gaussian"]
        g_rec = float(np.sum(cg["band_map_free_ref_free"]) / cg["pr_ref_free"]) if cg["pr_ref_free"] else None
    for m, r in sc.items():
        c = claims[m]
        em = ev["models"][m]
        em["bands"] = r["bands"]
        em["free_recall"] = float(np.sum(c["band_map_free_ref_free"]) / c["pr_ref_free"]) if c["pr_ref_free"] else None
        em["free_precision_at_gaussian_recall"] = precision_at_recall(r["free_pr"], g_rec)
        em["free_pr"] = r["free_pr"]
    ev["gaussian_free_recall"] = g_rec
    pts = {m: (ev["models"][m]["free_recall"], None if ev["models"][m]["false_free_share"] is None
               else 1.0 - ev["models"][m]["false_free_share"]) for m in sc}
    free_pr_figure({m: r["free_pr"] for m, r in sc.items()}, pts, out / "free_pr.png",
                   f"free space, swept over the map's log-odds threshold (fusion {fusion})")


def _save_map(stem: Path, m: Mapper, scene: str, model: str, export=()) -> np.ndarray:
    from labelgen.common.atomic import atomic_file
    cls = m.classes()
    with atomic_file(stem.with_suffix(".npz")) as f:
        np.savez_compressed(f, logodds=m.lo, classes=cls, grid=np.array(list(m.mgrid.params()[:3]), np.float64),
                            shape=np.array(m.mgrid.shape))
    render_png(cls, stem.with_suffix(".png"), f"{scene}: {model}")
    if "ros" in export:
        write_ros_map(cls, m.mgrid, stem)
    return cls
