"""Ray casting of `occ synth`: the kernel (labelgen.synth.cast.cast_rays) against the previous way,
and one whole scene simulated both ways (previous kernel and lidar model vs current).

    .venv/bin/python -m bench.synth [--scenes 0,2] [--sweeps 40] [--repeat 3]

previous : azimuth bins listing boxes in index order, every box of the bin tested per ray (the
           kernel before the nearest-first bins; copied here, numba-compiled the same way).
current  : labelgen.synth.cast.cast_rays (bins nearest first, a ray stops at the first box that
           cannot beat its hit so far).
kernel   : the LIDAR_TOP sweeps and the five radars' fans of `--sweeps` sweep times along each
           scene's drive; both ways on the same input, alternately, `--repeat` times; the outputs
           (t, hit, face) must be equal element for element.
scene    : writer._scene_tables of the first scene, 20 s, the previous way (the previous kernel in the
           lidar and radar modules) and the current way, alternately; sha256 of every file written and of
           the tables must match. (The previous numpy lidar post-processing, once copied here too, is gone:
           the lidar model has since gained cabin glass, so it no longer simulated the same sensor.)
Times are process CPU seconds (one thread: BLAS and numba limited to 1), steadier than wall time on a shared
machine. Prints the ratio previous / current; nothing is asserted
beyond the equality of outputs.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import tempfile
import time
from pathlib import Path

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"  # single-threaded as the docstring says (before numpy and numba are imported)

import numba as nb  # noqa: E402
import numpy as np  # noqa: E402

from labelgen.geometry import make_transform
from labelgen.grid import RADAR_CHANNELS
from labelgen.synth import cast, lidar, radar, writer
from labelgen.synth.cast import ray_box
from labelgen.synth.world import build_world, dynamic_state, ego_state, is_stationary_scene, scene_type


@nb.njit
def _bin_boxes_prev(ox, oy, boxes, rmax, nbins):
    """The previous bins: the same azimuth spans, each bin's list in box index order."""
    lo, hi, _ = cast.box_bin_spans(ox, oy, boxes, rmax, nbins)
    return cast.fill_bins(lo, hi, np.arange(boxes.shape[0]), nbins)


@nb.njit
def cast_rays_prev(origin, dirs, max_range, boxes, ground, nbins):
    """The previous cast_rays: every box of the ray's bin, in index order."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    m = dirs.shape[0]
    rmax = 0.0
    for j in range(m):
        rmax = max(rmax, max_range[j])
    start, idx = _bin_boxes_prev(ox, oy, boxes, rmax, nbins)
    bw = 2.0 * math.pi / nbins
    t_out = np.empty(m, np.float64)
    hit = np.empty(m, np.int64)
    face = np.empty(m, np.int64)
    for j in range(m):
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        best, bi, bf = max_range[j], cast.MISS, -1
        if ground and dz < -1e-9:
            tg = -oz / dz
            if tg < best:
                best, bi, bf = tg, cast.GROUND, cast.FACE_GROUND
        a = math.atan2(dy, dx)
        b = int(math.floor(a / bw)) % nbins
        for q in range(start[b], start[b + 1]):
            i = idx[q]
            t, f = ray_box(ox, oy, oz, dx, dy, dz, boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3],
                            boxes[i, 4], boxes[i, 5], boxes[i, 6], boxes[i, 7])
            if t < best:
                best, bi, bf = t, i, f
        t_out[j], hit[j], face[j] = best, bi, bf
    return t_out, hit, face


def sweep_inputs(seed: int, index: int, n_sweeps: int) -> list:
    """(origin, dirs, max_range, boxes, ground, nbins) of LIDAR_TOP and the radars at n_sweeps times."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    world = build_world(rng, is_stationary_scene(seed, index), 20.0, scene_type(seed, index))
    calib = {ch: make_transform(*writer.CALIB[ch]) for ch in writer.CALIB}
    out = []
    for t in np.linspace(0.0, 19.9, n_sweeps):
        ego_T = ego_state(world, t)[0]
        dyn, dyn_kinds, _ = dynamic_state(world, t)
        boxes = np.ascontiguousarray(np.concatenate([world.static, dyn]))
        kinds = np.concatenate([world.static_kind, dyn_kinds])
        s2g = ego_T @ calib["LIDAR_TOP"]
        dirs = np.ascontiguousarray(lidar._LIDAR_DIRS @ s2g[:3, :3].T)
        out.append((s2g[:3, 3].copy(), dirs, np.full(len(dirs), lidar.LIDAR_MAX_RANGE), boxes, True,
                    lidar.LIDAR_AZ_STEPS))
        seen = np.flatnonzero(~np.isin(kinds, radar.RADAR_TRANSPARENT))
        for ch in RADAR_CHANNELS:
            s2g = ego_T @ calib[ch]
            dirs = np.ascontiguousarray(radar._LAYER_DIRS[: len(radar._FAN)] @ s2g[:3, :3].T)
            out.append((s2g[:3, 3].copy(), dirs, radar._FAN_RANGE, np.ascontiguousarray(boxes[seen]), False, 720))
    return out, len(world.static)


def time_kernel(fn, inputs) -> float:
    t0 = time.process_time()
    for a in inputs:
        fn(*a)
    return time.process_time() - t0


def tree_digest(root: Path, tables: dict) -> str:
    h = hashlib.sha256(json.dumps(tables, sort_keys=True).encode())
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def scene_once(previous: bool, seed: int, index: int) -> tuple[float, str]:
    """writer._scene_tables of one 20 s scene the previous or the current way -> (seconds, digest of
    files + tables)."""
    if previous:
        radar.cast_rays, lidar.cast_rays = cast_rays_prev, cast_rays_prev
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            for sub in ("samples", "sweeps"):
                for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
                    (out / sub / ch).mkdir(parents=True)
            ct = {ch: writer._token(seed, -1, "calibrated_sensor", i) for i, ch in enumerate(writer.CALIB)}
            t0 = time.process_time()
            tables = writer._scene_tables(out, seed, index, 20.0, ct)
            dt = time.process_time() - t0
            return dt, tree_digest(out, tables)
    finally:
        radar.cast_rays, lidar.cast_rays = cast.cast_rays, cast.cast_rays


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="0,2", help="scene indices (seed 0: 0 is a parking lot, 2 a street)")
    ap.add_argument("--sweeps", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-scene", action="store_true", help="skip the whole-scene comparison")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} (2 cores shared)")
    scenes = [int(s) for s in a.scenes.split(",")]
    for index in scenes:
        inputs, n_static = sweep_inputs(a.seed, index, a.sweeps)
        for args in inputs[:6]:  # compile, and check equality on every input below
            cast_rays_prev(*args), cast.cast_rays(*args)
        for args in inputs:
            p, c = cast_rays_prev(*args), cast.cast_rays(*args)
            for u, v in zip(p, c):
                if not np.array_equal(u, v):
                    raise SystemExit(f"scene {index}: current cast_rays differs from the previous one")
        lid = inputs[::6]
        rad = [x for i, x in enumerate(inputs) if i % 6]
        for name, part in (("lidar", lid), ("radar", rad)):
            tp, tc = [], []
            for _ in range(a.repeat):
                tp.append(time_kernel(cast_rays_prev, part))
                tc.append(time_kernel(cast.cast_rays, part))
            print(f"scene {index} ({scene_type(a.seed, index)}, {n_static} static boxes) {name:5s} {len(part)} sweeps: "
                  f"previous {min(tp) / len(part) * 1e3:.2f} ms/sweep, current {min(tc) / len(part) * 1e3:.2f} ms/sweep, "
                  f"ratio {min(tp) / min(tc):.2f} (outputs equal)")
    if not a.no_scene:
        index = scenes[0]
        tp, tc = [], []
        for _ in range(max(1, a.repeat - 1)):
            t, dp = scene_once(True, a.seed, index)
            tp.append(t)
            t, dc = scene_once(False, a.seed, index)
            tc.append(t)
            if dp != dc:
                raise SystemExit(f"scene {index}: files or tables differ between the previous and current way")
        print(f"scene {index} whole 20 s scene: previous {min(tp):.2f} s, current {min(tc):.2f} s, "
              f"ratio {min(tp) / min(tc):.2f} (every file and table identical)")
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared)")


if __name__ == "__main__":
    main()
