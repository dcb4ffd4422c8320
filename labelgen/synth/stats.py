"""Sensor statistics of a dataroot, to hold the synthetic world against the real scene."""
from __future__ import annotations

import numpy as np

from ..grid import RADAR_CHANNELS
from ..nuscenes_io import RADAR_COL, NuScenesIndex, read_lidar, read_radar

RANGE_BINS = (0.0, 25.0, 50.0, 100.0, 250.0)   # radar range histogram edges (m, sensor frame)


def synth_stats(dataroot, version, keyframes_only: bool = True) -> dict:
    """Sensor statistics of a dataroot, over keyframes (or all sweeps).

    lidar_points: mean points per LIDAR_TOP sweep; radar_points: channel -> mean points per
    sweep (unfiltered); dyn_prop: fractions of dyn_prop 0..7 over all radar points;
    radar_range: fractions of radar points per RANGE_BINS bin (range in the sensor frame).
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
                    radar_pts.append(p[:, [RADAR_COL["x"], RADAR_COL["y"], RADAR_COL["dyn_prop"]]])
    pts = np.concatenate(radar_pts) if radar_pts else np.zeros((0, 3), np.float32)
    total = max(len(pts), 1)
    dyn = np.bincount(pts[:, 2].astype(np.int64).clip(0, 7), minlength=8)[:8] / total
    rng_hist = np.histogram(np.hypot(pts[:, 0], pts[:, 1]), bins=RANGE_BINS)[0] / total
    return {"lidar_points": float(np.mean(n_lidar)) if n_lidar else 0.0,
            "radar_points": {ch: float(np.mean(v)) if v else 0.0 for ch, v in radar_n.items()},
            "dyn_prop": [float(v) for v in dyn],
            "radar_range": [float(v) for v in rng_hist],
            "range_bins": list(RANGE_BINS),
            "n_lidar_sweeps": len(n_lidar), "n_radar_sweeps": sum(len(v) for v in radar_n.values())}


def compare_stats(synth: dict, real: dict) -> list[tuple[str, float, float, float]]:
    """Rows (quantity, synth, real, synth / real) for every statistic of synth_stats."""
    rows = [("lidar points/sweep", synth["lidar_points"], real["lidar_points"])]
    rows += [(f"radar points/sweep {ch}", synth["radar_points"][ch], real["radar_points"][ch]) for ch in RADAR_CHANNELS]
    rows += [(f"dyn_prop={k} fraction", synth["dyn_prop"][k], real["dyn_prop"][k]) for k in range(8)]
    b = synth["range_bins"]
    rows += [(f"radar range {b[k]:g}-{b[k + 1]:g} m fraction", synth["radar_range"][k], real["radar_range"][k])
             for k in range(len(b) - 1)]
    return [(q, float(s), float(r), float(s / r) if r > 0 else float("inf") if s > 0 else 1.0) for q, s, r in rows]
