"""Sensor statistics of a dataroot, to hold the synthetic world against the real scene."""
from __future__ import annotations

import itertools
import math

import numpy as np

from ..geometry import pitch_roll_of_rot
from ..grid import RADAR_CHANNELS
from ..nuscenes_io import RADAR_COL, NuScenesIndex, radar_quality_mask, read_lidar, read_radar

RANGE_BINS = (0.0, 25.0, 50.0, 100.0, 250.0)   # radar range histogram edges (m, sensor frame)


def synth_stats(dataroot, version, keyframes_only: bool = True) -> dict:
    """Sensor statistics of a dataroot, over keyframes (or all sweeps).

    lidar_points: mean points per LIDAR_TOP sweep; radar_points: channel -> mean points per
    sweep (unfiltered); dyn_prop: fractions of dyn_prop 0..7 over the static radar points (compensated
    speed < 1 m/s: sensor behaviour, not traffic); moving_unknown: the share of dyn_prop 4 ("unknown")
    among the moving ones (>= 1 m/s);
    radar_range: fractions of radar points per RANGE_BINS bin (range in the sensor frame);
    radar_valid: per RANGE_BINS bin, the share of points that pass the devkit's default state
    filter (invalid_state 0, ambig_state 3; dyn_prop not filtered): the clusters a store's input is made of.
    """
    idx = NuScenesIndex(dataroot, version)
    n_lidar, radar_n, radar_pts = [], {ch: [] for ch in RADAR_CHANNELS}, []
    for name in idx.scene_names:
        sc = idx.scene(name)
        for ch, sweeps in sc.sweeps.items():
            for sw in sweeps:
                if keyframes_only and not sw.is_key_frame:
                    continue
                if ch == "LIDAR_TOP":
                    n_lidar.append(len(read_lidar(sw.path)))
                elif ch in radar_n:
                    p = read_radar(sw.path)
                    radar_n[ch].append(len(p))
                    q = radar_quality_mask(p, dynprop_states=tuple(range(8)))
                    speed = np.hypot(p[:, RADAR_COL["vx_comp"]], p[:, RADAR_COL["vy_comp"]])
                    radar_pts.append(np.c_[p[:, [RADAR_COL["x"], RADAR_COL["y"], RADAR_COL["dyn_prop"]]], q, speed])
    pts = np.concatenate(radar_pts) if radar_pts else np.zeros((0, 5), np.float32)
    total = max(len(pts), 1)
    static, moving = pts[:, 4] < 1.0, pts[:, 4] >= 1.0
    dyn = np.bincount(pts[static, 2].astype(np.int64).clip(0, 7), minlength=8)[:8] / max(static.sum(), 1)
    moving_unknown = float((pts[moving, 2] == 4).mean()) if moving.any() else 0.0
    ranges = np.hypot(pts[:, 0], pts[:, 1])
    per_bin = np.histogram(ranges, bins=RANGE_BINS)[0]
    rng_hist = per_bin / total
    valid = np.histogram(ranges, bins=RANGE_BINS, weights=pts[:, 3])[0] / np.maximum(per_bin, 1)
    return {"lidar_points": float(np.mean(n_lidar)) if n_lidar else 0.0,
            "radar_points": {ch: float(np.mean(v)) if v else 0.0 for ch, v in radar_n.items()},
            "dyn_prop": [float(v) for v in dyn], "moving_unknown": moving_unknown,
            "radar_range": [float(v) for v in rng_hist],
            "radar_valid": [float(v) for v in valid],
            "range_bins": list(RANGE_BINS),
            "n_lidar_sweeps": len(n_lidar), "n_radar_sweeps": sum(len(v) for v in radar_n.values())}


def compare_stats(synth: dict, real: dict) -> list[tuple[str, float, float, float]]:
    """Rows (quantity, synth, real, synth / real) for every statistic of synth_stats."""
    rows = [("lidar points/sweep", synth["lidar_points"], real["lidar_points"])]
    rows += [(f"radar points/sweep {ch}", synth["radar_points"][ch], real["radar_points"][ch]) for ch in RADAR_CHANNELS]
    rows += [(f"dyn_prop={k} fraction of static points", synth["dyn_prop"][k], real["dyn_prop"][k]) for k in range(8)]
    rows += [("dyn_prop=4 share of moving points", synth["moving_unknown"], real["moving_unknown"])]
    b = synth["range_bins"]
    rows += [(f"radar range {b[k]:g}-{b[k + 1]:g} m fraction", synth["radar_range"][k], real["radar_range"][k])
             for k in range(len(b) - 1)]
    rows += [(f"radar valid share {b[k]:g}-{b[k + 1]:g} m", synth["radar_valid"][k], real["radar_valid"][k])
             for k in range(len(b) - 1)]
    return [(q, float(s), float(r), float(s / r) if r > 0 else float("inf") if s > 0 else 1.0) for q, s, r in rows]


def compare_dataroots(dataroot, version, real, real_version: str | None = None) -> list[tuple[str, float, float, float]]:
    """compare_stats of dataroot `dataroot` (version `version`) against the real dataroot `real`
    (its version folder found on disk unless given)."""
    from ..nuscenes_io import find_version
    return compare_stats(synth_stats(dataroot, version), synth_stats(real, real_version or find_version(real)))


DETAIL_BIN_M = 10.0                 # range histogram bin (m) of radar_detail
DETAIL_MAX_M = 250.0                # the ARS408's far-scan reach (datasheet)
RCS_BANDS_M = (0.0, 30.0, 60.0, 100.0, 250.0)   # range bands of the RCS-against-range rows
CAP = 125                           # clusters per sweep the ARS408 reports at most


def radar_detail(dataroot, version, keyframes_only: bool = True, scenes=None) -> dict:
    """Per radar channel, over keyframes (or all sweeps), unfiltered clusters:

    n: clusters per sweep (mean, p10, p90) and cap: the share of sweeps at the 125 cap; median_m and
    beyond_60: the median range (m) and the share of clusters beyond 60 m; hist: the share of clusters
    per DETAIL_BIN_M bin to DETAIL_MAX_M (the last bin holds everything beyond); rcs: per RCS_BANDS_M band
    the median and 10th percentile RCS (dBsm); invalid / ambig: the share of clusters per invalid_state
    (0-17) and ambig_state (0-4). "ALL" pools the five channels. scenes: only these scene names (default all)."""
    idx = NuScenesIndex(dataroot, version)
    cols = [RADAR_COL[c] for c in ("x", "y", "rcs", "invalid_state", "ambig_state")]
    per = {ch: ([], []) for ch in RADAR_CHANNELS}
    for name in idx.scene_names if scenes is None else [n for n in idx.scene_names if n in set(scenes)]:
        for ch, sweeps in idx.scene(name).sweeps.items():
            if ch in per:
                for sw in sweeps:
                    if keyframes_only and not sw.is_key_frame:
                        continue
                    p = read_radar(sw.path)
                    per[ch][0].append(len(p))
                    per[ch][1].append(p[:, cols])
    out = {}
    pooled_n, pooled_p = [], []
    for ch, (n, p) in list(per.items()) + [("ALL", (None, None))]:
        if ch == "ALL":
            n, p = pooled_n, pooled_p
        else:
            pooled_n, pooled_p = pooled_n + n, pooled_p + p
        out[ch] = _detail(np.array(n, np.float64), np.concatenate(p) if p else np.zeros((0, 5), np.float32))
    return out


def _detail(n: np.ndarray, p: np.ndarray) -> dict:
    r = np.hypot(p[:, 0], p[:, 1]).astype(np.float64)
    edges = np.arange(0.0, DETAIL_MAX_M + DETAIL_BIN_M / 2, DETAIL_BIN_M)
    hist = np.histogram(np.minimum(r, DETAIL_MAX_M - 1e-6), bins=edges)[0] / max(len(r), 1)
    rcs = {}
    for lo, hi in itertools.pairwise(RCS_BANDS_M):
        q = p[(r >= lo) & (r < hi), 2]
        rcs[f"{lo:g}-{hi:g}"] = (float(np.median(q)), float(np.percentile(q, 10)), len(q)) if len(q) else \
            (float("nan"), float("nan"), 0)
    tot = max(len(p), 1)
    return {"sweeps": len(n),
            "n": (float(n.mean()), float(np.percentile(n, 10)), float(np.percentile(n, 90))) if len(n) else (0.0,) * 3,
            "cap": float((n >= CAP).mean()) if len(n) else 0.0,
            "median_m": float(np.median(r)) if len(r) else float("nan"),
            "beyond_60": float((r > 60.0).mean()) if len(r) else 0.0,
            "hist": [float(v) for v in hist], "hist_edges": [float(e) for e in edges],
            "rcs": rcs,
            "invalid": [float(v) for v in np.bincount(p[:, 3].astype(np.int64).clip(0, 17), minlength=18)[:18] / tot],
            "ambig": [float(v) for v in np.bincount(p[:, 4].astype(np.int64).clip(0, 4), minlength=5)[:5] / tot]}


def compare_radar_detail(synth: dict, real: dict) -> dict[str, list[tuple[str, float, float, float]]]:
    """Per channel (and ALL), rows (quantity, synth, real, synth / real; synth - real dB for the RCS rows,
    named '... diff') of radar_detail, the same rows for
    every channel; state rows only for states either side holds at >= 0.5 % of all clusters."""
    def ratio(s, r):
        return float(s / r) if r > 0 else float("inf") if s > 0 else 1.0
    inv = [k for k in range(18) if max(synth["ALL"]["invalid"][k], real["ALL"]["invalid"][k]) >= 0.005]
    amb = [k for k in range(5) if max(synth["ALL"]["ambig"][k], real["ALL"]["ambig"][k]) >= 0.005]
    out = {}
    for ch, r in real.items():
        s = synth[ch]
        rows = [("clusters/sweep mean", s["n"][0], r["n"][0]), ("clusters/sweep p10", s["n"][1], r["n"][1]),
                ("clusters/sweep p90", s["n"][2], r["n"][2]), ("share of sweeps at the 125 cap", s["cap"], r["cap"]),
                ("median range (m)", s["median_m"], r["median_m"]), ("share beyond 60 m", s["beyond_60"], r["beyond_60"])]
        e = r["hist_edges"]
        rows += [(f"range {e[k]:g}-{e[k + 1]:g} m share", s["hist"][k], r["hist"][k]) for k in range(len(e) - 1)]
        for band in r["rcs"]:
            rows += [(f"RCS median {band} m dBsm, diff", s["rcs"][band][0], r["rcs"][band][0]),
                     (f"RCS p10 {band} m dBsm, diff", s["rcs"][band][1], r["rcs"][band][1])]
        rows += [(f"invalid_state {k} share", s["invalid"][k], r["invalid"][k]) for k in inv]
        rows += [(f"ambig_state {k} share", s["ambig"][k], r["ambig"][k]) for k in amb]
        # RCS in dBsm: the last column is the difference synth - real (dB), not a ratio
        out[ch] = [(q, float(a), float(b), float(a - b) if q.endswith("diff") else ratio(a, b)) for q, a, b in rows]
    return out


SHADOW_RANGE_M = 70.0    # clusters this near the radar: scene-0916's annotations reach 70 m (99 %)
SHADOW_MARGIN_M = 0.5    # a cluster this far or farther beyond a vehicle's far side is in its shadow


def _yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def segment_exit(sx, sy, px, py, cx, cy, yaw, half_l, half_w) -> tuple[np.ndarray, np.ndarray]:
    """Where 2-D segments from (sx, sy) to the points (px, py) (N,) cross one box (centre cx, cy, yaw, half
    length along the heading and half width, m): entry and exit as fractions of each segment (nan: no crossing)."""
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = c * (sx - cx) + s * (sy - cy), -s * (sx - cx) + c * (sy - cy)
    dx, dy = c * (px - sx) + s * (py - sy), -s * (px - sx) + c * (py - sy)
    t0, t1 = np.zeros(len(dx)), np.ones(len(dx))
    for o, d, h in ((ox, dx, half_l), (oy, dy, half_w)):
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (-h - o) / d, (h - o) / d
        lo, hi = np.where(np.abs(d) < 1e-12, np.where(abs(o) <= h, -np.inf, np.inf), np.minimum(a, b)), \
            np.where(np.abs(d) < 1e-12, np.where(abs(o) <= h, np.inf, -np.inf), np.maximum(a, b))
        t0, t1 = np.maximum(t0, lo), np.minimum(t1, hi)
    ok = t1 >= t0
    return np.where(ok, t0, np.nan), np.where(ok, t1, np.nan)


def keyframe_boxes(boxes, keep=None):
    """t (µs) -> the boxes (labelgen.nuscenes_io.Box; those `keep` accepts, default all) of the keyframe nearest
    t, [] where there are none: what the radar statistics hold a sweep against."""
    by_t: dict[int, list] = {}
    for bx in boxes:
        if keep is None or keep(bx):
            by_t.setdefault(bx.timestamp, []).append(bx)
    stamps = np.array(sorted(by_t), np.int64)
    return lambda t: by_t[int(stamps[np.argmin(np.abs(stamps - t))])] if len(stamps) else []


def vehicle_shadow_share(dataroot, version, scenes=None) -> dict[str, tuple[float, int]]:
    """Per radar channel (and "ALL"), over keyframes: the share of the clusters (unfiltered) within
    SHADOW_RANGE_M of the radar that lie in the shadow of an annotated vehicle (vehicle.*) of the nearest
    keyframe, at least SHADOW_MARGIN_M beyond where the line of sight leaves its box (2-D, global frame): the
    returns a radar gets from under vehicle bodies and through them, which no lidar sees. (share, clusters)."""
    idx = NuScenesIndex(dataroot, version)
    count = {ch: [0, 0] for ch in RADAR_CHANNELS + ("ALL",)}
    for name in idx.scene_names if scenes is None else [n for n in idx.scene_names if n in set(scenes)]:
        sc = idx.scene(name)
        vehicles_at = keyframe_boxes(sc.boxes, lambda bx: bx.category.startswith("vehicle."))
        for ch in RADAR_CHANNELS:
            for sw in sc.sweeps.get(ch, []):
                if not sw.is_key_frame:
                    continue
                p = read_radar(sw.path)
                T = sw.sensor_to_global
                xy = p[:, [RADAR_COL["x"], RADAR_COL["y"]]].astype(np.float64)
                near = np.hypot(xy[:, 0], xy[:, 1]) <= SHADOW_RANGE_M
                g = xy[near] @ T[:2, :2].T + T[:2, 3]
                shadow = np.zeros(len(g), bool)
                if len(g):
                    sx, sy = T[0, 3], T[1, 3]
                    seg = np.hypot(g[:, 0] - sx, g[:, 1] - sy)
                    for bx in vehicles_at(sw.timestamp):
                        _, t1 = segment_exit(sx, sy, g[:, 0], g[:, 1], bx.center[0], bx.center[1], _yaw_of(bx.rotation),
                                             bx.size[1] / 2.0, bx.size[0] / 2.0)
                        shadow |= np.nan_to_num(t1, nan=2.0) * seg <= seg - SHADOW_MARGIN_M
                for key in (ch, "ALL"):
                    count[key][0] += int(shadow.sum())
                    count[key][1] += len(g)
    return {k: (v[0] / v[1] if v[1] else float("nan"), v[1]) for k, v in count.items()}


def _keyframe_radar(dataroot, version, scenes=None):
    """(channel, points) of every keyframe radar sweep of the dataroot (of these scene names, default all)."""
    idx = NuScenesIndex(dataroot, version)
    for name in idx.scene_names if scenes is None else [n for n in idx.scene_names if n in set(scenes)]:
        for ch, sweeps in idx.scene(name).sweeps.items():
            if ch in RADAR_CHANNELS:
                for sw in sweeps:
                    if sw.is_key_frame:
                        yield ch, read_radar(sw.path)


NEIGHBOUR_RANGE_M = 0.4                               # about the ARS408's near-scan range resolution (0.39 m)
NEIGHBOUR_AZ_DEG = (1.0, 3.2)                         # deg; 3.2: its near-scan azimuth resolution at boresight
NEIGHBOUR_RANGE_BANDS = (0.0, 30.0, 60.0, 300.0)      # m
NEIGHBOUR_AZ_BANDS = (10.0, 30.0, 45.0, 61.0)         # |azimuth| deg; from 10 deg on, outside the far scan (+-9)


def cluster_neighbours(dataroot, version, scenes=None) -> dict[str, tuple]:
    """How close two clusters of one keyframe sweep come (all five radars, unfiltered): per range band x |azimuth|
    band ("0-30 m, 10-30 deg", ...), the share of the clusters with another of the same sweep within
    NEIGHBOUR_RANGE_M in range and each NEIGHBOUR_AZ_DEG in azimuth, and the clusters counted:
    (share within 1 deg, share within 3.2 deg, n). Only the near scan sees beyond 10 deg, so a pair is of one scan;
    a radar that reports one cluster per resolution cell has few. scenes: only these scene names (default all)."""
    rows = []
    for _, p in _keyframe_radar(dataroot, version, scenes):
        r = np.hypot(p[:, RADAR_COL["x"]], p[:, RADAR_COL["y"]]).astype(np.float64)
        az = np.degrees(np.arctan2(p[:, RADAR_COL["y"]], p[:, RADAR_COL["x"]])).astype(np.float64)
        if len(r) < 2:
            continue
        dr, da = np.abs(r[:, None] - r[None, :]), np.abs(az[:, None] - az[None, :])
        np.fill_diagonal(dr, np.inf)
        near_r = dr < NEIGHBOUR_RANGE_M
        rows.append(np.column_stack([r, np.abs(az)] + [(near_r & (da < a)).any(1) for a in NEIGHBOUR_AZ_DEG]))
    a = np.concatenate(rows) if rows else np.zeros((0, 4))
    out = {}
    for r0, r1 in itertools.pairwise(NEIGHBOUR_RANGE_BANDS):
        for a0, a1 in itertools.pairwise(NEIGHBOUR_AZ_BANDS):
            q = a[(a[:, 0] >= r0) & (a[:, 0] < r1) & (a[:, 1] >= a0) & (a[:, 1] < a1)]
            out[f"{r0:g}-{r1:g} m, {a0:g}-{a1:g} deg"] = (float(q[:, 2].mean()) if len(q) else float("nan"),
                                                         float(q[:, 3].mean()) if len(q) else float("nan"), len(q))
    return out


AZIMUTH_BINS_DEG = (10.0, 20.0, 30.0, 40.0, 45.0, 50.0, 55.0, 60.0, 90.0)   # |azimuth|; beyond 10 deg the near scan alone
AZIMUTH_GROUPS = {"FRONT": ("RADAR_FRONT",), "SIDE": ("RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT"),
                  "BACK": ("RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")}


def near_scan_azimuth(dataroot, version, scenes=None) -> dict[str, dict[str, tuple[float, float, float]]]:
    """The near scan's clusters against azimuth, over keyframes (unfiltered): per radar group (AZIMUTH_GROUPS) and
    |azimuth| bin of AZIMUTH_BINS_DEG ("45-50", ...), the clusters per sweep and per 5 deg of azimuth, their
    median range (m) and median RCS (dBsm) at 10-40 m. The antenna pattern shows as the fall of the count and the
    rise of the RCS (only strong targets clear the threshold) off the boresight. scenes: only these (default all)."""
    rows = {g: [] for g in AZIMUTH_GROUPS}
    sweeps_n = dict.fromkeys(AZIMUTH_GROUPS, 0)
    group_of = {ch: g for g, chs in AZIMUTH_GROUPS.items() for ch in chs}
    for ch, p in _keyframe_radar(dataroot, version, scenes):
        x, y = p[:, RADAR_COL["x"]].astype(np.float64), p[:, RADAR_COL["y"]].astype(np.float64)
        rows[group_of[ch]].append(np.c_[np.hypot(x, y), np.degrees(np.abs(np.arctan2(y, x))), p[:, RADAR_COL["rcs"]]])
        sweeps_n[group_of[ch]] += 1
    out = {}
    for g, rs in rows.items():
        a = np.concatenate(rs) if rs else np.zeros((0, 3))
        out[g] = {}
        for lo, hi in itertools.pairwise(AZIMUTH_BINS_DEG):
            q = a[(a[:, 1] >= lo) & (a[:, 1] < hi)]
            mid = q[(q[:, 0] >= 10.0) & (q[:, 0] < 40.0), 2]
            out[g][f"{lo:g}-{hi:g}"] = (len(q) / max(sweeps_n[g], 1) * 5.0 / (hi - lo),
                                        float(np.median(q[:, 0])) if len(q) else float("nan"),
                                        float(np.median(mid)) if len(mid) else float("nan"))
    return out


ANNOTATION_MARGIN_M = 0.4   # one cell: the labels' morphology grows an object by about that much


def footprint_mask(boxes, global_to_sensor: np.ndarray, grid, margin: float = ANNOTATION_MARGIN_M) -> np.ndarray:
    """Cells (bool) under the 2-D footprints of boxes (labelgen.nuscenes_io.Box, global frame: centre, size w l h
    in m, rotation w x y z), each side grown by `margin` m, seen in the sensor frame of global_to_sensor: the cells
    labelgen.lidar_gt.rasterize_polygon fills, those whose centre lies inside and those the outline crosses."""
    from shapely.geometry import Polygon

    from ..lidar_gt import rasterize_polygon
    out = np.zeros(grid.shape, bool)
    for bx in boxes:
        yaw = _yaw_of(bx.rotation)
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = bx.size[1] / 2.0 + margin, bx.size[0] / 2.0 + margin
        corners = [(bx.center[0] + c * u - s * v, bx.center[1] + s * u + c * v)
                   for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
        out |= rasterize_polygon(Polygon(corners), global_to_sensor, grid)
    return out


def annotation_masks(dataroot, version, g, grid, margin: float = ANNOTATION_MARGIN_M) -> np.ndarray:
    """(N, rows, cols) bool for the N frames of store g built from this dataroot: footprint_mask of the annotated
    objects (any category) of the frame's scene at the keyframe nearest the target sweep, in the target sensor
    frame. What labelgen.store_stats.occupied_blobs calls annotated; a frame whose scene the dataroot lacks, or
    that has no annotation, gets none."""
    from ..store import read_array
    idx = NuScenesIndex(dataroot, version)
    names = list(g.attrs["scenes"])
    scene_of, stamp, pose = read_array(g, "frames/scene"), read_array(g, "frames/timestamp"), read_array(g, "frames/pose")
    out = np.zeros((len(scene_of), *grid.shape), bool)
    known = set(idx.scene_names)
    for si in np.unique(scene_of):
        if names[si] not in known:
            continue
        boxes_at = keyframe_boxes(idx.scene(names[si], channels=()).boxes)
        for f in np.flatnonzero(scene_of == si):
            out[f] = footprint_mask(boxes_at(int(stamp[f])), np.linalg.inv(pose[f]), grid, margin)
    return out


GROUND_BANDS_M = ((5.0, 15.0), (15.0, 30.0), (30.0, 50.0))   # horizontal range from the ego origin (m)
GROUND_SECTOR_DEG = 2.0


def lowest_points_per_sector(xyz: np.ndarray, bands=GROUND_BANDS_M,
                             sector_deg: float = GROUND_SECTOR_DEG) -> list[np.ndarray]:
    """Per band of horizontal range (m), the lowest point (M, 3) of the points (N, 3) in each azimuth sector of
    `sector_deg` that holds one, by sector: where a frame's lidar meets the ground, or the lowest thing in front
    of it. Frame as given (the ego frame: z = 0 is the ego's ground plane)."""
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    sector = np.floor((np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) + 180.0) / sector_deg).astype(np.int64)
    out = []
    for lo, hi in bands:
        m = np.flatnonzero((r >= lo) & (r < hi))
        m = m[np.lexsort((xyz[m, 2], sector[m]))]
        out.append(xyz[m[np.r_[True, sector[m][1:] != sector[m][:-1]]]] if len(m) else xyz[:0])
    return out


def lowest_per_sector(xyz: np.ndarray, bands=GROUND_BANDS_M, sector_deg: float = GROUND_SECTOR_DEG) -> list[np.ndarray]:
    """Per band, the z (m) of lowest_points_per_sector."""
    return [p[:, 2] for p in lowest_points_per_sector(xyz, bands, sector_deg)]


TILT_BAND_M = GROUND_BANDS_M[0]   # the ground plane the body's tilt is measured against: near, where the lidar sees most of it
ACF_LAG_STEP_S = 0.5          # the keyframes' spacing (2 Hz)
ACF_MAX_LAG_S = 8.0


def plane_tilt(g: np.ndarray, iters: int = 10) -> tuple[float, float]:
    """(pitch, roll) in deg of the ground plane through points g (M, 3; ego frame, m), as ego_pose signs them
    (pitch > 0 nose down: the ground rises ahead; roll > 0 left side up: the ground falls to the left):
    z = a + b x + c y fitted by iteratively reweighted least squares (residuals past 1.5 robust sd weighted down
    as (1.5 sd / |r|)^2, a redescending M-estimator), as a car or kerb in a few sectors is not the ground;
    (nan, nan) under 8 points."""
    if len(g) < 8:
        return float("nan"), float("nan")
    A = np.c_[np.ones(len(g)), g[:, 0], g[:, 1]]
    w = np.ones(len(g))
    for _ in range(iters):
        # rows scaled by w minimise sum(w^2 r^2): the influence w^2 r falls as 1 / r past the cut, so a kerb
        # or car filling sectors pulls less than under Huber's w r (measured under Huber: the world's plane sd
        # pitch / roll 0.58 / 0.85 deg where this reads 0.54 / 0.55 for 0.29 of roll drawn; scene-0916's 0.53 / 0.48)
        coef = np.linalg.lstsq(A * w[:, None], g[:, 2] * w, rcond=None)[0]
        res = np.abs(g[:, 2] - A @ coef)
        scale = 1.4826 * np.median(res) + 1e-3
        w = np.minimum(1.0, 1.5 * scale / np.maximum(res, 1e-9))
    return math.degrees(math.atan(coef[1])), -math.degrees(math.atan(coef[2]))


def ground_plane_tilt(xyz: np.ndarray, band=TILT_BAND_M, sector_deg: float = GROUND_SECTOR_DEG,
                      iters: int = 10) -> tuple[float, float]:
    """plane_tilt of the lowest point of each azimuth sector (lowest_points_per_sector) of the points xyz (N, 3;
    ego frame, m) at band m: the ground plane under the ego; (nan, nan) under 8 sectors."""
    return plane_tilt(lowest_points_per_sector(xyz, (band,), sector_deg)[0], iters)


def pooled_acf(series, step: float = ACF_LAG_STEP_S, max_lag: float = ACF_MAX_LAG_S) -> tuple[np.ndarray, np.ndarray]:
    """Lags (s) and the autocorrelation at each, the mean over series [(t (s), v)] of each one's own (mean and
    variance its own, over its finite samples in time order; a sample pairs with the one within 0.06 s of its
    time plus the lag, the pairs' mean product over the variance, so a short series may pass 1); each series
    counts once whatever its length; a constant series (a stationary ego), one of under 2 finite samples or
    one with under 4 pairs at a lag adds nothing there."""
    lags = np.arange(0.0, max_lag + 1e-9, step)
    acc = np.zeros(len(lags))
    n = np.zeros(len(lags))
    for t, v in series:
        t, v = np.asarray(t, float), np.asarray(v, float)
        ok = np.isfinite(v)
        if ok.sum() < 2:
            continue
        o = np.argsort(t[ok], kind="stable")
        t, v = t[ok][o], v[ok][o] - v[ok].mean()
        var = float(np.mean(v * v))
        if var < 1e-18:
            continue
        for k, lag in enumerate(lags):
            j = np.clip(np.searchsorted(t, t + lag), 0, len(t) - 1)
            jm = np.clip(j - 1, 0, len(t) - 1)
            j = np.where(np.abs(t[jm] - t - lag) < np.abs(t[j] - t - lag), jm, j)
            m = np.abs(t[j] - t - lag) < 0.06
            if m.sum() >= 4:
                acc[k] += float(np.mean(v[m] * v[j[m]])) / var
                n[k] += 1
    return lags, np.where(n > 0, acc / np.maximum(n, 1), np.nan)


def acf_half_lag(lags: np.ndarray, acf: np.ndarray) -> float:
    """The lag (s) at which acf first falls below 0.5, linear between lags; nan if it never does."""
    for k in range(1, len(lags)):
        if acf[k] < 0.5:
            return float(lags[k - 1] + (acf[k - 1] - 0.5) / (acf[k - 1] - acf[k]) * (lags[k] - lags[k - 1]))
    return float("nan")


def ground_deviation(dataroot, version, z_cut: float = 0.3, scenes=None) -> dict:
    """Over the LIDAR_TOP keyframes: the ego's pitch (deg, > 0 nose down) and roll (deg, > 0 left side up;
    both from ego_pose, p5 / p50 / p95) and per
    GROUND_BANDS_M band (range and azimuth from the ego origin), of the lowest return per azimuth sector in the
    ego frame (lowest_per_sector), the
    p10 / p50 / p90 (m) and the share above z_cut (the labels' ground cut, LabelParams.z_min). Where the
    ground is not the ego's plane (grades, ramps, the body's pitch) its returns rise over the cut or sink
    below the plane, which a flat world never shows.

    "tilt": per axis, of the ground plane under the ego (ground_plane_tilt, per keyframe: the body's attitude
    against the ground, which the world's draw_attitude models; ego_pose also holds the road's grade), over
    the scenes whose ego moves (its global x and y spans summed over 1 m): the median of its within-scene sd
    (deg; over a scene's finite keyframes, scenes of under 2 left out) and the lag (s) at which its
    autocorrelation (pooled_acf over scenes) falls below 0.5, beside ego_pose's ("ego_pose_acf_half_s")."""
    idx = NuScenesIndex(dataroot, version)
    lows = [[] for _ in GROUND_BANDS_M]
    pitch, roll = [], []
    plane, pose = [], []     # per scene: (t (s), pitch, roll (deg), ego x, y (global, m)) of the plane; (t, pitch, roll) of ego_pose
    names = idx.scene_names if scenes is None else [n for n in idx.scene_names if n in set(scenes)]
    for name in names:
        plane.append([])
        pose.append([])
        for sw in idx.scene(name, channels=("LIDAR_TOP",), boxes=False).sweeps.get("LIDAR_TOP", []):
            if not sw.is_key_frame:
                continue
            p_rad, r_rad = pitch_roll_of_rot(sw.ego_to_global)
            pitch.append(math.degrees(p_rad))
            roll.append(math.degrees(r_rad))
            p = read_lidar(sw.path)[:, :3].astype(np.float64)
            ego = p @ sw.sensor_to_ego[:3, :3].T + sw.sensor_to_ego[:3, 3]
            low = lowest_points_per_sector(ego)
            for k, v in enumerate(low):
                lows[k].append(v[:, 2])
            t = sw.timestamp * 1e-6
            plane[-1].append((t,) + plane_tilt(low[0]) + tuple(sw.ego_to_global[:2, 3]))   # low[0]: TILT_BAND_M
            pose[-1].append((t, pitch[-1], roll[-1]))
    # a parked ego's tilt does not change: its series would add only the plane fit's noise to the pooled lags
    moving = [len(s) > 1 and float(np.ptp([x[3] for x in s]) + np.ptp([x[4] for x in s])) > 1.0 for s in plane]
    plane = [s for s, m in zip(plane, moving) if m]
    pose = [s for s, m in zip(pose, moving) if m]
    q = lambda v, p: [float(x) for x in np.percentile(v, p)] if len(v) else [float("nan")] * len(p)
    out = {"pitch_deg": q(pitch, [5, 50, 95]), "roll_deg": q(roll, [5, 50, 95]), "bands": {}, "tilt": {}}
    for a, axis in ((1, "pitch"), (2, "roll")):
        sds = [float(np.std(v)) for v in ([x[a] for x in s if math.isfinite(x[a])] for s in plane) if len(v) > 1]
        series = lambda ss: [([x[0] for x in s], [x[a] for x in s]) for s in ss if len(s) > 1]
        out["tilt"][axis] = {"sd_deg": float(np.median(sds)) if sds else float("nan"),
                             "acf_half_s": acf_half_lag(*pooled_acf(series(plane))),
                             "ego_pose_acf_half_s": acf_half_lag(*pooled_acf(series(pose)))}
    for (lo, hi), v in zip(GROUND_BANDS_M, lows):
        v = np.concatenate(v) if v else np.zeros(0)
        out["bands"][f"{lo:g}-{hi:g}"] = {"lowest_z": q(v, [10, 50, 90]),
                                          "above_cut": float((v > z_cut).mean()) if len(v) else float("nan")}
    return out
