"""`occ map`: occupancy-grid mapping with a sensor model: one global map per scene, all five radars fused.

Each sensor model turns a target frame into a per-frame class grid in its sensor frame
(labelgen GridSpec): `net` the net's argmax of its stored probabilities, `delta` / `gaussian`
the classic ISMs of occnet.baselines (per-frame Bayesian grids over the frame's K sweeps,
classified by their thresholds), `raytrace` labelgen.raytrace on the K-sweep input grid, and the
reference, the store's lidar ground truth. The mapper treats every model alike (OctoMap, Hornung
et al. 2013): a cell a frame calls OCCUPIED is a hit, FREE a miss, anything else no measurement;

    l <- clamp(l + logit(p_hit) [hit] or logit(p_miss) [miss], logit(p_min), logit(p_max)), l0 = 0.

We take OctoMap's defaults, p_hit 0.7, p_miss 0.4, clamp 0.12-0.97: they are the published values
of a mapper built for noisy range sensors; a miss weighs less than a hit (|logit 0.4| = 0.41 <
logit 0.7 = 0.85) so a thin obstacle seen now and then survives the free rays of other frames,
and the clamp bounds how many contrary frames it takes to turn a cell from one bound to the other
((logit .97 - logit .12) / 0.41 = 14 misses, / 0.85 = 7 hits), so the map follows a changing world. A cell
is OCCUPIED if l > 0, FREE if l < 0, UNOBSERVED if it never got a measurement (or l is exactly 0).

Frames: the global map is a GridSpec over global (x, y), metres, at its own resolution (`map_grid`);
a frame is fused by inverse mapping: every map cell whose centre falls into the frame's sensor
grid gets that sensor cell's measurement (one update per map cell per frame).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numba as nb
import numpy as np

from labelgen.grid import FREE, IGNORE, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.store import read_array

SENSOR_MODELS = ("net", "delta", "gaussian", "raytrace")


def logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


@dataclass(frozen=True)
class MapParams:
    """OctoMap's log-odds update (probabilities) and the map's cell size (metres)."""

    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    res: float = 0.2

    def __post_init__(self):
        from labelgen.errors import ConfigError
        if not (0.0 < self.p_min < self.p_miss < 0.5 < self.p_hit < self.p_max < 1.0):
            raise ConfigError(f"p_hit {self.p_hit}, p_miss {self.p_miss}, p_min {self.p_min}, p_max {self.p_max}: "
                              f"expected 0 < p_min < p_miss < 0.5 < p_hit < p_max < 1", param="p_hit", value=self.p_hit)
        if not self.res > 0:
            raise ConfigError(f"res {self.res}: expected a positive cell size in metres", param="res", value=self.res)

    def logodds(self) -> tuple[float, float, float, float]:
        return logit(self.p_hit), logit(self.p_miss), logit(self.p_min), logit(self.p_max)

    def to_dict(self) -> dict:
        return asdict(self)


def footprint(pose: np.ndarray, grid: GridSpec) -> np.ndarray:
    """The 4 corners (4, 2) in the global frame (m) of a sensor grid at pose (sensor -> global 4x4)."""
    c = np.array([[grid.x_min, grid.y_min], [grid.x_min, grid.y_max], [grid.x_max, grid.y_min], [grid.x_max, grid.y_max]])
    return c @ pose[:2, :2].T + pose[:2, 3]


def map_grid(poses: np.ndarray, grid: GridSpec, res: float, margin: float = 2.0) -> GridSpec:
    """A global-frame GridSpec (x, y metres) at `res` covering every frame's sensor grid, edges on multiples of res."""
    pts = np.concatenate([footprint(p, grid) for p in poses]) if len(poses) else np.zeros((1, 2))
    lo = np.floor((pts.min(0) - margin) / res) * res
    hi = np.ceil((pts.max(0) + margin) / res) * res
    # round to a whole number of cells (GridSpec checks it), without float drift
    nx, ny = int(round((hi[0] - lo[0]) / res)), int(round((hi[1] - lo[1]) / res))
    return GridSpec(x_min=float(lo[0]), x_max=float(lo[0] + nx * res), y_min=float(lo[1]), y_max=float(lo[1] + ny * res),
                    res=float(res))


@nb.njit(cache=True)
def _fuse(lo, seen, cls, rot, trans, sparams, mparams, i0, i1, j0, j1, l_hit, l_miss, l_min, l_max):
    """Fuse one frame's class grid `cls` (sensor frame) into the log-odds map `lo` over map cells
    rows i0..i1, cols j0..j1. rot (2x2) and trans (2,): sensor -> global; params: GridSpec.params()."""
    sx0, sy0, sres, srows, scols = sparams
    mx0, my0, mres = mparams[0], mparams[1], mparams[2]
    for i in range(i0, i1):
        gx = mx0 + (i + 0.5) * mres - trans[0]
        for j in range(j0, j1):
            gy = my0 + (j + 0.5) * mres - trans[1]
            # global -> sensor: R^T (g - t)
            sx = rot[0, 0] * gx + rot[1, 0] * gy
            sy = rot[0, 1] * gx + rot[1, 1] * gy
            r = int(math.floor((sx - sx0) / sres))
            c = int(math.floor((sy - sy0) / sres))
            if r < 0 or r >= srows or c < 0 or c >= scols:
                continue
            v = cls[r, c]
            if v == 1:  # OCCUPIED
                x = lo[i, j] + l_hit
            elif v == 0:  # FREE
                x = lo[i, j] + l_miss
            else:
                continue
            lo[i, j] = min(max(x, l_min), l_max)
            seen[i, j] = 1


class Mapper:
    """A global log-odds map that fuses per-frame class grids (see the module doc)."""

    def __init__(self, mgrid: GridSpec, sensor_grid: GridSpec, params: MapParams = MapParams()):
        self.mgrid, self.sgrid, self.params = mgrid, sensor_grid, params
        self.lo = np.zeros(mgrid.shape, np.float32)
        self.seen = np.zeros(mgrid.shape, np.uint8)
        self._l = params.logodds()
        self.n_frames = 0

    def add(self, cls: np.ndarray, pose: np.ndarray) -> None:
        """One frame: class grid (rows, cols) in its sensor frame, pose sensor -> global (4x4)."""
        assert FREE == 0 and OCCUPIED == 1  # the kernel's codes
        corners = footprint(pose, self.sgrid)
        r, c, _ = self.mgrid.to_cells(np.array([corners.min(0), corners.max(0)]))
        i0, j0 = max(int(r[0]), 0), max(int(c[0]), 0)
        i1, j1 = min(int(r[1]) + 1, self.mgrid.rows), min(int(c[1]) + 1, self.mgrid.cols)
        if i0 >= i1 or j0 >= j1:
            return
        _fuse(self.lo, self.seen, np.ascontiguousarray(cls, np.uint8), np.ascontiguousarray(pose[:2, :2], np.float64),
              np.ascontiguousarray(pose[:2, 3], np.float64), self.sgrid.params(), self.mgrid.params(),
              i0, i1, j0, j1, *self._l)
        self.n_frames += 1

    def classes(self) -> np.ndarray:
        """uint8 class per map cell: OCCUPIED l > 0, FREE l < 0, else UNOBSERVED."""
        return map_classes(self.lo, self.seen)


def map_classes(lo: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
    out = np.full(lo.shape, UNOBSERVED, np.uint8)
    out[lo > 0] = OCCUPIED
    out[lo < 0] = FREE
    if seen is not None:
        out[seen == 0] = UNOBSERVED
    return out


def fuse(frames_cls, poses: np.ndarray, mgrid: GridSpec, sensor_grid: GridSpec, params: MapParams = MapParams()) -> Mapper:
    """Fuse an iterable of class grids with their poses in the given order (time order)."""
    m = Mapper(mgrid, sensor_grid, params)
    for cls, pose in zip(frames_cls, poses):
        m.add(cls, pose)
    return m


def map_iou(pred: np.ndarray, ref: np.ndarray) -> dict:
    """IoU of free and occupied over the cells the reference observes (ref FREE or OCCUPIED); a predicted
    UNOBSERVED there counts as a miss. Returns per-class IoU, mIoU (of the two), the confusion and cell count."""
    obs = (ref == FREE) | (ref == OCCUPIED)
    r, p = ref[obs].astype(np.int64), pred[obs].astype(np.int64)
    cm = np.bincount(r * 3 + np.minimum(p, 2), minlength=9).reshape(3, 3)[:2]  # rows: ref free, occupied
    return confusion_iou(cm)


def confusion_iou(cm: np.ndarray) -> dict:
    """(2, 3) confusion (ref free/occupied x predicted free/occupied/unobserved) -> IoU dict."""
    cm = np.asarray(cm, np.int64)
    iou = {}
    for c, name in ((FREE, "free"), (OCCUPIED, "occupied")):
        tp = cm[c, c]
        denom = cm[c].sum() + cm[:, c].sum() - tp
        iou[name] = float(tp / denom) if denom else None
    vals = [v for v in iou.values() if v is not None]
    return {"iou": iou, "miou": float(np.mean(vals)) if vals else None, "confusion": cm.tolist(),
            "cells": int(cm.sum())}


# ---------------------------------------------------------------- sensor models on a prediction store

def default_ism_params(ism: str, params: MapParams = MapParams()):
    """Classic ISM parameters when none were chosen on a val split: the mapper's own hit / miss
    log-odds per sweep, a frame's class by the sign of its log-odds (p > 0.5 occupied, < 0.5 free),
    sigma_r 0.5 m and sigma_theta 1.5 deg (ARS408 range and azimuth accuracy, about)."""
    from occnet.baselines import ISMParams
    l_hit, l_miss, _, _ = params.logodds()
    g = ism == "gaussian"
    return ISMParams(ism, l_hit, l_miss, 1e-9, -1e-9, 0.5 if g else None, 1.5 if g else None)


def scene_classes(g, rows: slice, model: str, ism_params=None, chunk: int = 256) -> np.ndarray:
    """Class grids (n, H, W) uint8 of pred-store frames `rows` under a sensor model, in store order."""
    grid = GridSpec.from_dict(g.attrs["grid"])
    k = int(g.attrs["frames"])
    if model not in SENSOR_MODELS:
        raise ValueError(f"sensor model {model!r}: expected one of {', '.join(SENSOR_MODELS)}")
    off_all = read_array(g, "points/offsets", slice(rows.start, rows.stop + 1)) if model in ("delta", "gaussian") else None
    parts = []
    for s in range(rows.start, rows.stop, chunk):
        e = min(s + chunk, rows.stop)
        if model == "net":
            cls = read_array(g, "probs", slice(s, e)).argmax(1).astype(np.uint8)
        elif model == "raytrace":
            from occnet.baselines import raytrace_baseline
            cls = raytrace_baseline(read_array(g, "inputs", slice(s, e)), grid)
        else:
            from occnet.baselines import classify_evidence, ism_evidence
            off = off_all[s - rows.start:e - rows.start + 1]
            a, b = int(off[0]), int(off[-1])
            p = ism_params or default_ism_params(model)
            kw = {"sigma_r": p.sigma_r, "sigma_theta_deg": p.sigma_theta_deg} if model == "gaussian" else {}
            xy, sxy, age = (read_array(g, f"points/{f}", slice(a, b)) for f in ("xy", "sensor_xy", "age"))
            occ, free = ism_evidence(off - a, xy, sxy, age, k, grid, model, **kw)
            cls = classify_evidence(occ, free, p.l_occ, p.l_free, p.tau_occ, p.tau_free)
        parts.append(cls)
    return np.concatenate(parts) if parts else np.zeros((0,) + grid.shape, np.uint8)


def time_order(timestamps: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """Indices that sort frames by time (ties by channel): the order a car would fuse them."""
    return np.lexsort((channel, timestamps))


def render_png(cls: np.ndarray, path: Path, title: str | None = None) -> Path:
    """A map's classes -> PNG in the report's colours (occupied white, free black, unobserved light gray),
    global x to the right, y up."""
    import cv2
    from labelgen.atomic import write_bytes
    from labelgen.show import class_rgb
    img = class_rgb(cls.T[::-1])  # rows = y descending, cols = x
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    write_bytes(path, buf.tobytes())
    return Path(path)


def ignore_to_unobserved(labels: np.ndarray) -> np.ndarray:
    """Ground-truth codes -> measurement classes: IGNORE cells (ego body, outside the FOV) measure nothing."""
    out = labels.copy()
    out[labels == IGNORE] = UNOBSERVED
    return out


# ---------------------------------------------------------------- the driver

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


def build_maps(pred, out, models=("net",), params: MapParams = MapParams(), evaluate=None, ism_params=None,
               scenes=None, overwrite: bool = False, progress=None) -> dict:
    """Fuse every scene of the prediction store `pred` under each sensor model into out/<scene>/<model>.npz
    (log-odds float32, class uint8, the map grid) and .png; with `evaluate` (a dataset store) also the
    reference map and out/map_eval.json (per model: IoU over the cells the reference observes)."""
    import time
    from labelgen.atomic import write_json
    from labelgen.errors import ConfigError, StoreError
    from labelgen.names import check_name, inside
    from occnet.predict import open_pred, scene_slices
    out = Path(out)
    bad = [m for m in models if m not in SENSOR_MODELS]
    if bad or not models:
        raise ConfigError(f"ism {','.join(models)}: expected net, delta, gaussian, raytrace or all", param="ism",
                          value=",".join(models))
    summary_path = out / "maps.json"
    if summary_path.exists() and not overwrite:
        raise StoreError(f"{out}: already holds maps (maps.json); pass --overwrite to replace them")
    g = open_pred(pred)
    sgrid = GridSpec.from_dict(g.attrs["grid"])
    slices = scene_slices(g)
    names = list(slices) if not scenes else list(scenes)
    unknown = [s for s in names if s not in slices]
    if unknown:
        raise ConfigError(f"scenes {unknown[0]!r}: not in {pred} (it has {', '.join(list(slices)[:5])})",
                          param="scenes", value=unknown[0])
    ref_g = None
    if evaluate is not None:
        from labelgen.store import open_store
        ref_g = open_store(evaluate)
        if not set(names) & set(ref_g.attrs["scenes"]):
            raise StoreError(f"{evaluate}: has none of the prediction store's scenes ({', '.join(names[:3])}, ...)")
    ism_p = {}
    for m in models:
        if m in ("delta", "gaussian"):
            if ism_params is not None:
                from occnet.evaluate import load_ism_params
                ism_p[m] = load_ism_params(ism_params, m, int(g.attrs["frames"]))
            else:
                ism_p[m] = default_ism_params(m, params)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    per_scene, totals, seconds = {}, {m: np.zeros((2, 3), np.int64) for m in models}, {m: 0.0 for m in models}
    for si, name in enumerate(names):
        rows = slices[name]
        poses = read_array(g, "frames/pose", rows)
        order = time_order(read_array(g, "frames/timestamp", rows), read_array(g, "frames/channel", rows))
        mgrid = map_grid(poses, sgrid, params.res)
        sdir = inside(out, out / check_name(name, f"{pred}: scene", StoreError), StoreError)
        sdir.mkdir(exist_ok=True)
        entry = {"map_grid": mgrid.to_dict(), "frames": int(rows.stop - rows.start), "models": {}}
        ref_cls = None
        if ref_g is not None:
            ref = reference_scene(ref_g, name)
            if ref is not None:
                rm = fuse(ref[0], ref[1], mgrid, GridSpec.from_dict(ref_g.attrs["grid"]), params)
                ref_cls = rm.classes()
                _save_map(sdir / "reference", rm, name, "reference (lidar ground truth)")
                entry["reference_frames"] = int(len(ref[1]))
        for m in models:
            t = time.time()
            cls = scene_classes(g, rows, m, ism_p.get(m))
            mp = fuse(cls[order], poses[order], mgrid, sgrid, params)
            seconds[m] += time.time() - t
            _save_map(sdir / m, mp, name, m)
            if ref_cls is not None:
                s = map_iou(mp.classes(), ref_cls)
                totals[m] += np.array(s["confusion"])
                entry["models"][m] = s
        per_scene[name] = entry
        if progress:
            progress(si + 1, len(names), name)
    summary = {"pred": str(pred), "net": g.attrs.get("net"), "params": params.to_dict(), "models": list(models),
               "ism_params": {m: p.to_dict() for m, p in ism_p.items()}, "scenes": per_scene,
               "seconds": {m: round(v, 2) for m, v in seconds.items()}, "total_seconds": round(time.time() - t0, 2)}
    if ref_g is not None:
        ev = {"store": str(evaluate), "pred": str(pred), "K": int(g.attrs["frames"]),
              "definition": "per-class IoU of the map vs the reference map (the store's lidar ground truth fused "
                            "by the same mapper) over the cells the reference observes; mIoU = mean of free, occupied",
              "models": {m: confusion_iou(totals[m]) for m in models},
              "scenes": {n: e["models"] for n, e in per_scene.items()}, "params": params.to_dict(),
              "ism_params": summary["ism_params"]}
        write_json(out / "map_eval.json", ev, indent=1)
        summary["evaluation"] = ev["models"]
    write_json(summary_path, summary, indent=1, default=str)
    return summary


def _save_map(stem: Path, m: Mapper, scene: str, model: str) -> None:
    from labelgen.atomic import atomic_file
    cls = m.classes()
    with atomic_file(stem.with_suffix(".npz")) as f:
        np.savez_compressed(f, logodds=m.lo, classes=cls, grid=np.array(list(m.mgrid.params()[:3]), np.float64),
                            shape=np.array(m.mgrid.shape))
    render_png(cls, stem.with_suffix(".png"))


def report_section(results_dir) -> list[str]:
    """REPORT.md lines: 'map mIoU by sensor model' from results_dir/maps/map_eval.json, and the drive video."""
    import json
    results_dir = Path(results_dir)
    L = ["## Map mIoU by sensor model", ""]
    f = results_dir / "maps" / "map_eval.json"
    if not f.exists():
        return L + ["Not run (no `maps/map_eval.json`; run `occ map --evaluate STORE`).", ""]
    ev = json.loads(f.read_text())
    p = ev["params"]
    fmt = (lambda v: "—" if v is None else f"{v:.3f}")
    L += [f"One global map per scene from all five radars (`occ map`, K={ev['K']}): log-odds accumulation with "
          f"clamping (hit {p['p_hit']}, miss {p['p_miss']}, clamp {p['p_min']}–{p['p_max']}, {p['res']} m cells), "
          f"each sensor model's per-frame grid as the measurement. Scored against the reference map, the store's "
          f"lidar ground-truth grids fused by the same mapper, over the cells the reference observes "
          f"({len(ev['scenes'])} scenes).", "",
          "| sensor model | free IoU | occupied IoU | mIoU | cells |", "|---|---|---|---|---|"]
    for m, r in ev["models"].items():
        L.append(f"| {m} | {fmt(r['iou']['free'])} | {fmt(r['iou']['occupied'])} | **{fmt(r['miou'])}** | {r['cells']} |")
    L.append("")
    for m, q in (ev.get("ism_params") or {}).items():
        L.append(f"- {m} ISM per frame: p_occ {q['p_occ']:.3f}, p_free {q['p_free']:.3f}, thresholds t_occ "
                 f"{q['t_occ']:.4g} / t_free {q['t_free']:.4g}" + (f", sigma_r {q['sigma_r']} m, sigma_theta "
                 f"{q['sigma_theta_deg']} deg" if q.get("sigma_r") else ""))
    L.append("")
    pngs = sorted((results_dir / "maps").glob("*/net.png"))
    if pngs:
        rel = pngs[0].relative_to(results_dir)
        L += [f"![net map of {pngs[0].parent.name}]({rel}) ![reference map]({rel.parent / 'reference.png'})", "",
              "Left: the net's map, right: the lidar reference (white occupied, black free, light gray unobserved; "
              "global x to the right).", ""]
    vids = sorted(results_dir.glob("drive.*"))
    if vids:
        L += [f"Video of a drive: [{vids[0].name}]({vids[0].name}) (radar clusters, the net's grid of each radar, "
              f"the fused map growing).", ""]
    return L
