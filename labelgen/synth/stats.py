"""Sensor statistics of a dataroot, to hold the synthetic world against the real scene."""
from __future__ import annotations

import numpy as np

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
