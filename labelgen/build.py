"""`occ build-dataset`: per-scene pure function + the driver (staging, resume, workers, split).

Each scene's frames are computed by `process_scene` (a pure function of the scene and the
config, so any engine can run it) and staged atomically as `<out>.partial/scenes/NNNNN.npz`.
When every scene is staged, one writer assembles the Zarr store in scene order and moves it
into place. A killed build keeps its staged scenes; rerunning the same command finishes the
rest, and the result equals an uninterrupted build whatever the number of workers. The partial
folder, its manifest, resume, lock and assembly are labelgen.common.staged, as occ predict's.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .common.errors import ConfigError
from .grid import LABEL_CODES, RADAR_CHANNELS
from .common.staged import Staging, lock, stage_json, stage_npz
from .lidar_gt import aggregate_scene, fov_mask, label_frame
from .nuscenes_io import DataError, NuScenesIndex, Scene
from .config import BuildConfig, validate_config
from .scenes import resolve_scenes, scene_strata
from .window import check_sweep_files, scene_window_arrays, window_scene
from .store import POINT_FIELDS, SPLITS, open_npz, read_array, write_store

def ego_travel(scene: Scene) -> float:
    """Path length (m) of the ego over the scene, from the densest channel's ego poses."""
    best = max(scene.sweeps.values(), key=len) if scene.sweeps else []
    xy = np.array([s.ego_to_global[:2, 3] for s in best]).reshape(-1, 2)
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def exclusion_reason(scene: Scene, cfg: BuildConfig) -> str | None:
    if not scene.sweeps.get("LIDAR_TOP"):
        return "no LIDAR_TOP sweeps"
    if not any(scene.sweeps.get(ch) for ch in RADAR_CHANNELS):
        return "no radar sweeps"
    travel = ego_travel(scene)
    if travel < cfg.min_ego_travel:
        return f"ego travels {travel:.1f} m < min_ego_travel {cfg.min_ego_travel} m (standing still)"
    return None


def process_scene(scene: Scene, cfg: BuildConfig) -> dict:
    """All target frames of one scene -> arrays (see labelgen/SCHEMA.md), or {'excluded': reason}."""
    scene = window_scene(scene, cfg.window)  # the lidar labels read the sweeps the radar windows read
    reason = exclusion_reason(scene, cfg)
    if reason:
        return {"excluded": reason}
    check_sweep_files(scene, ("LIDAR_TOP",) + RADAR_CHANNELS)
    agg = aggregate_scene(scene, cfg.labels)
    if agg.n_points == 0 or agg.hull is None:
        return {"excluded": "no usable lidar returns"}
    win = scene_window_arrays(scene, cfg.window, POINT_FIELDS)
    n = len(win["channel"])
    if n == 0:
        return {"excluded": f"no radar channel has {cfg.k_max} sweeps (the largest K)"}
    fov = fov_mask(cfg.grid, cfg.labels)
    H, W = cfg.grid.shape
    labels = [label_frame(agg, pose, cfg.labels, cfg.grid, fov) for pose in win["pose"]]
    out = {"labels": np.array(labels, np.uint8).reshape(n, H, W),
           **{key: win[key] for key in ("channel", "token", "timestamp", "pose", "offsets")},
           "n_lidar_sweeps": agg.n_sweeps, "n_lidar_points": agg.n_points, "n_annotations": len(scene.boxes)}
    for k in cfg.frames:
        out[f"input_k{k}"] = win["inputs"][k]
    for f in POINT_FIELDS:
        out[f"pt_{f}"] = win[f"pt_{f}"]
    return out


# ---------------------------------------------------------------- split

def assign_split(names: list[str], cfg: BuildConfig, official: dict | None = None,
                 strata: dict[str, str] | None = None) -> dict[str, list[str]]:
    """Scene names -> {train, val, test}: seeded by scene (cfg.val_fraction / test_fraction, paper
    80/5/15), nuScenes official, or all test. strata (name -> stratum, labelgen.scenes.scene_strata):
    with cfg.stratify and more than one stratum, the random split's val and test take each stratum's
    share of their scenes (_stratified); the split sizes are the same either way."""
    if cfg.split_by == "test":
        return {"train": [], "val": [], "test": list(names)}
    rng = np.random.default_rng(cfg.seed)
    if cfg.split_by == "official":
        if official is None:
            raise ConfigError("split_by official: the devkit's official split lists are not available", param="split_by")
        train_pool = [n for n in names if n in official["train"]]
        test = [n for n in names if n in official["val"]]
        neither = [n for n in names if n not in official["train"] and n not in official["val"]]
        if neither and train_pool and test:
            raise ConfigError(f"split_by official: {len(neither)} scene(s) in neither official list ("
                              f"{', '.join(neither[:5])}{', ...' if len(neither) > 5 else ''}); leave them out with "
                              "--scenes, or use --split-by random", param="split_by")
        if not train_pool or not test:
            raise ConfigError("split_by official: none of the dataroot's scenes are in the official "
                              "train and val lists; use --split-by random", param="split_by")
        n_val = max(1, int(round(cfg.val_fraction * len(train_pool))))
        val = [train_pool[i] for i in sorted(_draw(train_pool, strata if cfg.stratify else None, 0, n_val, rng)[1])]
        train = [n for n in train_pool if n not in set(val)]
        return {"train": train, "val": [n for n in names if n in set(val)], "test": test}
    n = len(names)
    n_test = int(round(cfg.test_fraction * n))
    n_val = int(round(cfg.val_fraction * n))
    if n >= 3:
        n_test, n_val = max(1, n_test), max(1, n_val)
    test_i, val_i = _draw(names, strata if cfg.stratify else None, n_test, n_val, rng)
    return {"train": [x for i, x in enumerate(names) if i not in test_i | val_i],
            "val": [x for i, x in enumerate(names) if i in val_i],
            "test": [x for i, x in enumerate(names) if i in test_i]}


def _draw(names: list[str], strata: dict | None, n_test: int, n_val: int, rng) -> tuple[set, set]:
    """Indices of the test and val scenes among `names`: within strata (_stratified) where `strata`
    gives more than one, else the first n_test and the next n_val of a seeded permutation."""
    groups: dict[str, list[int]] = {}  # stratum -> the indices of its names
    for i, name in enumerate(names):
        groups.setdefault((strata or {}).get(name, ""), []).append(i)
    if len(groups) > 1:
        return _stratified(groups, n_test, n_val, rng)
    perm = rng.permutation(len(names)).tolist()
    return set(perm[:n_test]), set(perm[n_test:n_test + n_val])


def _apportion(total: int, sizes: np.ndarray, room: np.ndarray, rng) -> np.ndarray:
    """`total` scenes over strata of `sizes` in proportion (Hamilton's largest remainders, ties in a
    seeded order), at most `room` each. In integers (quota j = num[j] / S): float remainders would
    break exact ties by rounding (3.6 against 0.6) instead of by the seed."""
    sizes, room = np.asarray(sizes, np.int64), np.asarray(room, np.int64)
    num, S = total * sizes, int(sizes.sum())
    out = np.minimum(num // S, room)
    tie = rng.random(len(sizes))
    while out.sum() < min(total, room.sum()):  # one more to the stratum furthest below its quota
        j = min((j for j in range(len(sizes)) if out[j] < room[j]), key=lambda j: (out[j] * S - num[j], tie[j]))
        out[j] += 1
    return out


def _stratified(groups: dict[str, list[int]], n_test: int, n_val: int, rng) -> tuple[set, set]:
    """Indices of the test and val scenes: each stratum (groups: stratum -> scene indices) gives test
    and val its share of their sizes (_apportion), its scenes drawn in a seeded order. A val of 3
    scenes drawn at random from 27 of six layouts had held two of the eight lots and no street, where
    streets are a third of the world. A stratum may give test and val all its scenes (sizes 2 and 1
    of 3 scenes: the pair gives one to each), as an unstratified draw may."""
    keys = sorted(groups)
    sizes = np.array([len(groups[k]) for k in keys])
    t = _apportion(n_test, sizes, sizes, rng)
    v = _apportion(n_val, sizes, sizes - t, rng)
    test_i, val_i = set(), set()
    for k, nt, nv in zip(keys, t, v):
        idx = np.asarray(groups[k])[rng.permutation(len(groups[k]))].tolist()
        test_i |= set(idx[:nt])
        val_i |= set(idx[nt:nt + nv])
    return test_i, val_i


def official_splits() -> dict:
    from nuscenes.utils.splits import create_splits_scenes
    s = create_splits_scenes()
    return {"train": set(s["train"]), "val": set(s["val"])}


# ---------------------------------------------------------------- driver

def _stage_scene(args):
    """Worker: process one scene and stage it; returns (index, n_frames or reason)."""
    i, scene, cfg, staging = args
    res = process_scene(scene, cfg)
    if "excluded" in res:
        stage_json(staging / f"{i:05d}.excluded.json", {"scene": scene.name, "reason": res["excluded"]})
        return i, res["excluded"]
    stage_npz(staging / f"{i:05d}.npz", res)
    return i, int(res["labels"].shape[0])


def build_dataset(dataroot: Path, version: str, out: Path, cfg: BuildConfig, scenes=None, workers: int = 1,
                  overwrite: bool = False, on_scene: Callable | None = None, on_start: Callable | None = None,
                  scheduler: str | None = None) -> dict:
    """Build (or resume) the store at `out`. Returns the summary dict (see `summarize`).

    scheduler: None runs scenes in a local process pool of `workers`; "dask" starts a dask
    LocalCluster of `workers` processes; "tcp://host:port" joins an existing dask scheduler
    (its workers must see the dataroot and `out` on a shared filesystem).
    """
    validate_config(cfg)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers {workers}: expected at least 1", param="workers", value=workers)
    if scheduler and scheduler != "dask" and not scheduler.startswith("tcp://"):
        raise ConfigError(f"scheduler {scheduler!r}: expected 'dask' or tcp://host:port", param="scheduler",
                          value=scheduler)
    out = Path(out)
    with lock(out, "the store"):  # one build at a time into `out` (and its .partial)
        return _build(dataroot, version, out, cfg, scenes, workers, overwrite, on_scene, on_start, scheduler)


def _build(dataroot, version, out: Path, cfg: BuildConfig, scenes, workers, overwrite, on_scene, on_start,
           scheduler) -> dict:
    if out.exists() and not overwrite:
        raise DataError(f"{out}: store already exists; pass --overwrite to rebuild it", param="overwrite")
    index = NuScenesIndex(dataroot, version)
    names = resolve_scenes(index, scenes)
    strata = scene_strata(index, names) if cfg.split_by != "test" and cfg.stratify else None
    if cfg.split_by == "official":  # refused now, not after every scene is processed
        assign_split(names, cfg, official_splits())
    manifest = {"config": cfg.to_dict(), "scenes": names, "dataroot": str(Path(dataroot).resolve()),
                "version": version, "package_version": __version__}
    st = Staging(out, manifest, "build.json")
    st.open(overwrite, lambda partial, what: DataError(
        f"{partial}: an unfinished build with other parameters ({what}) is here; rerun it with the same parameters, "
        "or pass --overwrite to start over", param="overwrite"))
    todo = st.todo(len(names), ("npz", "excluded.json"))
    if on_start:
        on_start(len(names), len(names) - len(todo))
    t0 = time.time()
    jobs = ((i, index.scene(names[i]), cfg, st.scenes) for i in todo)
    if scheduler:
        run_on_dask(scheduler, list(jobs), workers, lambda i, res: on_scene and on_scene(names[i], res))
    else:
        parallel = workers > 1 and len(todo) > 1
        with ProcessPoolExecutor(max_workers=workers) if parallel else nullcontext() as pool:
            for i, res in (pool.map(_stage_scene, jobs) if parallel else map(_stage_scene, jobs)):
                if on_scene:
                    on_scene(names[i], res)
    _assemble(st, names, cfg, dataroot, version, strata)
    summary = summarize(out)
    summary["seconds"] = time.time() - t0
    return summary


def _assemble(st: Staging, names: list, cfg: BuildConfig, dataroot, version: str, strata: dict | None = None) -> None:
    """Split the staged scenes (strata: scene -> stratum of a stratified random split), write the store
    in scene order and move it into place."""
    staging = st.scenes
    excluded, included = {}, []
    for i, name in enumerate(names):
        ex = staging / f"{i:05d}.excluded.json"
        if ex.exists():
            excluded[name] = json.loads(ex.read_text())["reason"]
        else:
            included.append((i, name))
    if not included:  # nothing to resume: a rerun with other flags must not be refused by this partial folder
        shutil.rmtree(st.partial, ignore_errors=True)
        reasons = "; ".join(f"{name}: {why}" for name, why in excluded.items())
        raise DataError(f"{dataroot}: every selected scene was excluded ({reasons}); nothing was written")
    split = assign_split([n for _, n in included], cfg, official_splits() if cfg.split_by == "official" else None,
                         strata)
    split_of = {n: s for s, ns in split.items() for n in ns}
    results, unannotated = [], []
    for si, (i, name) in enumerate(included):
        npz = staging / f"{i:05d}.npz"
        with open_npz(npz, "rerun the build with --overwrite") as z:
            nf, npt = int(z["labels"].shape[0]), int(z["offsets"][-1])
            if "n_annotations" in z.files and int(z["n_annotations"]) == 0:
                unannotated.append(name)
        results.append({"n_frames": nf, "n_points": npt,
                        "load": (lambda npz=npz, si=si, name=name: _load_staged(npz, si, SPLITS.index(split_of[name]), cfg))})
    attrs = {"stride": cfg.window_stride, "channels": list(RADAR_CHANNELS), "scenes": [n for _, n in included],
             "split": split, "split_mode": cfg.split_by, "seed": cfg.seed, "excluded": excluded,
             "strata": {n: strata[n] for _, n in included} if strata else {},
             # scenes without annotations (v1.0-test withholds them): no moving-object box removed
             # their lidar points, so their labels rest on the per-cell sweep count threshold alone
             "unannotated_scenes": unannotated,
             "labelgen": cfg.labels.to_dict(), "radar_input": {**cfg.radar.to_dict(), "input_radars": cfg.input_radars},
             "build": cfg.to_dict(), "dataroot": st.manifest["dataroot"], "version": version,
             "package_version": __version__}
    st.assemble(lambda tmp: write_store(tmp, results, attrs, list(cfg.frames), cfg.grid))


def run_on_dask(scheduler: str, jobs: list, workers: int, on_done: Callable) -> None:
    """Stage scenes on a dask.distributed cluster. Each task writes its own staged file
    atomically, so a task retried after a worker died simply writes it again."""
    if not jobs:  # everything staged already (a resumed build): no cluster to start
        return
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ConfigError("scheduler: dask is not installed; pip install -e '.[dask]'", param="scheduler") from None
    cluster = None
    if scheduler == "dask":
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    elif scheduler.startswith("tcp://"):
        try:
            client = Client(scheduler, timeout=20)
        except OSError as e:
            raise ConfigError(f"scheduler {scheduler}: cannot reach the dask scheduler ({e})", param="scheduler",
                              value=scheduler) from None
    else:
        raise ConfigError(f"scheduler {scheduler!r}: expected 'dask' or tcp://host:port", param="scheduler",
                          value=scheduler)
    # keys name the build (its staging folder) too: two builds sharing a cluster never share a task
    build_id = hashlib.sha1(str(Path(jobs[0][3]).resolve()).encode()).hexdigest()[:10] if jobs else ""
    try:
        futures = [client.submit(_stage_scene, job, key=f"occ-stage-{build_id}-{job[0]:05d}-{job[1].token}",
                                 retries=3, pure=False)
                   for job in jobs]
        for fut in as_completed(futures):
            i, res = fut.result()
            on_done(i, res)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _load_staged(npz: Path, scene_idx: int, split_code: int, cfg: BuildConfig) -> dict:
    with open_npz(npz, "rerun the build with --overwrite") as z:
        n = z["labels"].shape[0]
        r = {"labels": z["labels"], "inputs": {k: z[f"input_k{k}"] for k in cfg.frames},
             "scene": np.full(n, scene_idx, np.int32), "channel": z["channel"], "token": z["token"],
             "timestamp": z["timestamp"], "split": np.full(n, split_code, np.uint8), "pose": z["pose"],
             "offsets": z["offsets"]}
        for f in POINT_FIELDS:
            r[f] = z[f"pt_{f}"]
    return r


def summarize(store: Path) -> dict:
    """Frames per split and channel, class fractions, input density, size on disk of a dataset store."""
    from .store import open_store
    path = store
    g = open_store(path)
    a = g.attrs.asdict()
    split = read_array(g, "frames/split")
    chan = read_array(g, "frames/channel")
    n = len(split)
    per_split = {s: int((split == i).sum()) for i, s in enumerate(SPLITS)}
    per_channel = {c: int((chan == i).sum()) for i, c in enumerate(a["channels"])}
    counts = np.zeros(256, np.int64)
    dens = {k: 0 for k in a["frames"]}
    step = g["labels"].chunks[0]
    for s in range(0, n, step):
        counts += np.bincount(read_array(g, "labels", slice(s, s + step)).ravel(), minlength=256)
        for k in a["frames"]:
            dens[k] += int(read_array(g, f"inputs/k{k}", slice(s, s + step)).sum())
    cells = max(1, counts.sum())
    size = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
    return {"path": str(path), "frames": n, "per_split": per_split, "per_channel": per_channel,
            "class_fraction": {name: counts[code] / cells for name, code in LABEL_CODES.items()},
            "input_density": {k: dens[k] / max(1, g["labels"].size) for k in a["frames"]},
            "scenes": len(a["scenes"]), "excluded": a.get("excluded", {}), "size_bytes": size,
            "k": a["frames"], "split_scenes": {s: len(v) for s, v in a["split"].items()},
            # scenes per stratum of each split (a stratified random split; {} otherwise)
            "split_strata": {s: dict(sorted(Counter(a["strata"][n] for n in v).items())) for s, v in a["split"].items()}
            if len(set((a.get("strata") or {}).values())) > 1 else {}}
