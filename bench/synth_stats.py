"""Realism check: sensor statistics of a synthetic dataroot against the real reference scene.

Usage: python bench/synth_stats.py [--dataroot DIR --version v1.0-synth] [--real DIR] [--scenes N]
Without --dataroot, generates N (default 2) synthetic 20 s scenes into a temporary folder.
Statistics are over keyframes for both (the reference scene has keyframes only).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from labelgen.synth import compare_stats, synth_stats, write_synth  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, help="synthetic dataroot (default: generate one)")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real")
    ap.add_argument("--real-version", default="v1.0-mini")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (args.real / args.real_version).is_dir():
        print(f"{args.real / args.real_version}: reference scene not found; pass --real")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataroot
        if root is None:
            t0 = time.perf_counter()
            root = write_synth(Path(tmp) / "synth", scenes=args.scenes, seed=args.seed)
            dt = time.perf_counter() - t0
            print(f"generated {args.scenes} x 20 s scenes in {dt:.1f} s ({dt / args.scenes:.1f} s per scene)")
        synth = synth_stats(root, args.version)
        real = synth_stats(args.real, args.real_version)
    print(f"synth: {synth['n_lidar_sweeps']} lidar / {synth['n_radar_sweeps']} radar keyframe sweeps; "
          f"real: {real['n_lidar_sweeps']} / {real['n_radar_sweeps']}")
    print(f"{'quantity':<40} {'synth':>10} {'real':>10} {'ratio':>7}")
    for name, s, r, ratio in compare_stats(synth, real):
        print(f"{name:<40} {s:>10.3f} {r:>10.3f} {ratio:>7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
