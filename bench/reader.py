"""Sensor-file readers: labelgen.nuscenes_io vs the nuScenes devkit, on the real scene.

    python -m bench.reader [DATAROOT]      (default ../shared/nuscenes-real beside the repository, or $OCC_NUSCENES_REAL)

Per file, the best of REPEAT runs of each reader; the outputs are checked equal first. Radar is
compared unfiltered on both sides (devkit filters disabled, restored afterwards), since
read_radar does not filter. Speed-up = total devkit time / total our time over all files.
No asserts on time.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud

from labelgen.nuscenes_io import read_lidar, read_radar

REPEAT = 5


def best_of(fn, arg, repeat=REPEAT):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(arg)
        best = min(best, time.perf_counter() - t0)
    return best


def bench(kind, files, ours, devkit, check):
    print(f"{kind}: {len(files)} files, best of {REPEAT}")
    print(f"  {'file':<64} {'points':>7} {'ours ms':>9} {'devkit ms':>10} {'speed-up':>9}")
    t_ours = t_dev = 0.0
    for p in files:
        a, b = ours(p), devkit(p)
        if not check(a, b):
            raise SystemExit(f"{p}: readers disagree")
        to, td = best_of(ours, p), best_of(devkit, p)
        t_ours += to
        t_dev += td
        print(f"  {p.name:<64} {len(a):>7} {to * 1e3:>9.3f} {td * 1e3:>10.3f} {td / to:>8.1f}x")
    print(f"  total: ours {t_ours * 1e3:.1f} ms, devkit {t_dev * 1e3:.1f} ms, speed-up {t_dev / t_ours:.1f}x")
    return t_dev / t_ours


def main(argv):
    root = Path(argv[1] if len(argv) > 1 else os.environ.get("OCC_NUSCENES_REAL", Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"))
    radar = sorted(root.glob("samples/RADAR_*/*.pcd"))
    lidar = sorted(root.glob("samples/LIDAR_TOP/*.pcd.bin"))
    if not radar or not lidar:
        raise SystemExit(f"{root}: no samples/RADAR_*/*.pcd or samples/LIDAR_TOP/*.pcd.bin files")

    saved = {a: getattr(RadarPointCloud, a) for a in ("invalid_states", "dynprop_states", "ambig_states")}
    RadarPointCloud.disable_filters()
    try:
        s_radar = bench("radar", radar, read_radar,
                        lambda p: RadarPointCloud.from_file(str(p)).points.T,
                        lambda a, b: np.array_equal(a.astype(np.float64), b))
    finally:
        for k, v in saved.items():
            setattr(RadarPointCloud, k, v)
    s_lidar = bench("lidar", lidar, read_lidar,
                    lambda p: LidarPointCloud.from_file(str(p)).points.T,
                    lambda a, b: np.array_equal(a[:, :4], b))
    print(f"reader speed-up over devkit: radar {s_radar:.1f}x, lidar {s_lidar:.1f}x")


if __name__ == "__main__":
    main(sys.argv)
