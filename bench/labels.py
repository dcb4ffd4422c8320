"""Lidar ground-truth labelling cost per scene, against the I/O floor and a naive reference.

    .venv/bin/python -m bench.labels                      (one synthetic 20 s scene, generated into a tempdir)
    .venv/bin/python -m bench.labels --dataroot ../shared/nuscenes-real --version v1.0-mini

Single thread throughout (NUMBA/OMP/MKL/OPENBLAS threads = 1, set before any import).
  io floor : np.fromfile of every LIDAR_TOP file of the scene, warm page cache (read once, then
             best of --repeat); with --cold (root only: it drops the whole machine's page cache) also
             from disk.
  ours     : aggregate_scene + label_frame for every target frame of all five radars as the builder
             picks them (target_indices(n, k=20, stride=20)), best of --repeat, numba compiled and
             loaded beforehand (compile excluded). Also: label_frame on *every* radar sweep, measured
             once, and the every-sweep per-scene cost = aggregate + per-frame cost x sweep count.
  naive    : written here: per target frame, LidarPointCloud.from_file on every lidar sweep (or every
             --naive-every-th, scaled linearly), numpy 4x4 transforms of all points, ego-box / height /
             moving-box filters, to the target frame, np.histogram2d distinct-sweep counts, the same
             threshold and cv2 morphology, a pure-Python ray trace, FoV and a per-frame coverage hull.
             It is not the same procedure in two definitions, so its labels differ on 1-2 % of the cells
             both label (printed per frame): it counts distinct sweeps per 0.4 m cell, where ours sums the
             0.1 m raster's distinct-sweep counts at 4 x 4 points a cell (docs/labels.md), and it tests
             the hull by cell centre (shapely), where ours fills it as cv2.fillPoly does. The speed-up is
             of one procedure over the other, not of one answer computed two ways.
  memory   : peak RSS (VmHWM) of a fresh child process that labels the scene; ru_maxrss(RUSAGE_CHILDREN)
             is printed too, but on Linux it also counts the parent's RSS inherited at fork, so it is a bound.
Numbers come from one run; nothing is asserted.
"""
from __future__ import annotations

import os

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("NUMBA_CACHE_DIR", "/tmp/nbc_f")

import argparse
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from labelgen.grid import DEFAULT_GRID, FREE, IGNORE, OCCUPIED, RADAR_CHANNELS, UNOBSERVED
from labelgen.lidar_gt import (LabelParams, aggregate_scene, clean_obstacles, fov_mask, label_frame,
                               moving_boxes_at, moving_instances)
from labelgen.geometry import invert_transform
from labelgen.nuscenes_io import NuScenesIndex
from labelgen.radar_input import target_indices

import cv2

cv2.setNumThreads(1)
from labelgen.raytrace import raytrace

K, STRIDE = 20, 20  # the builder's defaults: frames 20, stride = largest K


# ---------------------------------------------------------------- ours

def targets(scene):
    """(channel, index, sweep) of every target frame as the builder picks them."""
    out = []
    for ch in RADAR_CHANNELS:
        own = scene.sweeps.get(ch, [])
        out += [(ch, t, own[t]) for t in target_indices(len(own), K, STRIDE)]
    return out


def label_scene(scene, params, grid, sweeps):
    """The timed unit: aggregate once, label the given target sweeps. Returns (agg_s, frames_s, labels)."""
    t0, c0 = time.perf_counter(), time.process_time()
    agg = aggregate_scene(scene, params)
    t1, c1 = time.perf_counter(), time.process_time()
    fov = fov_mask(grid, params)
    labels = [label_frame(agg, sw.sensor_to_global, params, grid, fov) for sw in sweeps]
    t2, c2 = time.perf_counter(), time.process_time()
    return t1 - t0, t2 - t1, labels, c1 - c0, c2 - c1


def io_floor(paths):
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for p in paths:
        n += np.fromfile(p, dtype=np.float32).size
    return time.perf_counter() - t0, n // 5, time.process_time() - c0


# ---------------------------------------------------------------- naive reference

def py_segment_cells(r0, c0, dr, dc, t1, rows, cols):
    """Pure-Python Amanatides & Woo (same contract as labelgen.raytrace.segment_cells)."""
    t_lo, t_hi = 0.0, t1
    for p, q in ((-dr, r0), (dr, rows - r0), (-dc, c0), (dc, cols - c0)):
        if p == 0.0:
            if q < 0.0:
                return []
        else:
            t = q / p
            if p < 0.0:
                t_lo = max(t_lo, t)
            else:
                t_hi = min(t_hi, t)
    if t_lo > t_hi:
        return []
    ts = t_lo + 1e-9 * (1.0 + t_hi - t_lo) if t_lo > 0.0 else 0.0
    i = min(max(int(math.floor(r0 + ts * dr)), 0), rows - 1)
    j = min(max(int(math.floor(c0 + ts * dc)), 0), cols - 1)
    si, sj = (1 if dr > 0 else -1), (1 if dc > 0 else -1)
    tmi, tdi = (((i + (dr > 0)) - r0) / dr, abs(1.0 / dr)) if dr != 0.0 else (1e30, 1e30)
    tmj, tdj = (((j + (dc > 0)) - c0) / dc, abs(1.0 / dc)) if dc != 0.0 else (1e30, 1e30)
    cells = []
    while 0 <= i < rows and 0 <= j < cols:
        cells.append((i, j))
        if tmi < tmj:
            if tmi > t_hi:
                break
            i += si
            tmi += tdi
        else:
            if tmj > t_hi:
                break
            j += sj
            tmj += tdj
    return cells


def py_raytrace(obstacles, origin):
    """Pure-Python ray trace, loops over rays and cells; same rays and priorities as raytrace()."""
    rows, cols = obstacles.shape
    obs = obstacles.tolist()
    r0, c0 = origin
    prio = [[0] * cols for _ in range(rows)]
    far = max(math.hypot(cr - r0, cc - c0) for cr in (0.0, float(rows)) for cc in (0.0, float(cols)))
    n_rays = int(math.ceil(2.0 * math.pi * far / 0.25)) + 8
    for k in range(n_rays):
        a = 2.0 * math.pi * k / n_rays
        state = 0
        for i, j in py_segment_cells(r0, c0, math.cos(a), math.sin(a), 2.0 * far + 2.0, rows, cols):
            if obs[i][j]:
                state = 1
                prio[i][j] = 2
            elif state == 1:
                break
            elif prio[i][j] < 1:
                prio[i][j] = 1
    code = (UNOBSERVED, FREE, OCCUPIED)
    return np.array([[code[p] for p in row] for row in prio], np.uint8)


def naive_label(scene, target, params, grid, moving, every=1):
    """Naive per-frame labelling; every: use every n-th lidar sweep. Returns (labels, obstacles, seconds by stage)."""
    import shapely
    from nuscenes.utils.data_classes import LidarPointCloud

    st = {"read": 0.0, "transform+filter+histogram": 0.0, "hull+seen": 0.0, "morphology": 0.0, "raytrace (Python)": 0.0}
    g2t = invert_transform(target.sensor_to_global)
    rng = ((grid.x_min, grid.x_max), (grid.y_min, grid.y_max))
    hits = np.zeros(grid.shape, np.int64)
    voxels, sensors = [], []
    eb = params.ego_box
    for sw in scene.sweeps["LIDAR_TOP"][::every]:
        t0 = time.perf_counter()
        pc = LidarPointCloud.from_file(str(sw.path))
        t1 = time.perf_counter()
        p = np.vstack([pc.points[:3], np.ones((1, pc.points.shape[1]))])
        ego = sw.sensor_to_ego @ p
        keep = ~((ego[0] >= eb[0]) & (ego[0] <= eb[1]) & (ego[1] >= eb[2]) & (ego[1] <= eb[3]))
        glob = sw.ego_to_global @ ego[:, keep]
        voxels.append(np.unique(np.floor(glob[:2].T / params.hull_voxel).astype(np.int64), axis=0))
        band = (ego[2, keep] >= params.z_min) & (ego[2, keep] <= params.z_max)
        glob = glob[:, band]
        for cx, cy, c, s, hl, hw in moving_boxes_at(scene, moving, sw.timestamp, params.moving_margin):
            dx, dy = glob[0] - cx, glob[1] - cy
            glob = glob[:, ~((np.abs(c * dx + s * dy) <= hl) & (np.abs(-s * dx + c * dy) <= hw))]
        tgt = g2t @ glob
        h, _, _ = np.histogram2d(tgt[0], tgt[1], bins=grid.shape, range=rng)
        hits += h > 0
        sensors.append(sw.sensor_to_global[:2, 3])
        t2 = time.perf_counter()
        st["read"] += t1 - t0
        st["transform+filter+histogram"] += t2 - t1
    hits *= every  # scale counts to the full sweep rate
    t0 = time.perf_counter()
    x, y = grid.cell_centers()
    cells = np.stack([x.ravel(), y.ravel(), np.zeros(x.size), np.ones(x.size)])
    gcell = (target.sensor_to_global @ cells)[:2].T
    sensors = np.array(sensors)
    d2 = ((gcell[:, None, :] - sensors[None, :, :]) ** 2).sum(-1)
    seen = (d2 <= params.seen_range ** 2).sum(1).reshape(grid.shape) * every
    vox = np.unique(np.concatenate(voxels), axis=0)
    hull = shapely.concave_hull(shapely.multipoints((vox + 0.5) * params.hull_voxel), ratio=params.hull_ratio)
    in_hull = shapely.contains_xy(hull, gcell[:, 0], gcell[:, 1]).reshape(grid.shape)
    t1 = time.perf_counter()
    obstacles = clean_obstacles(hits >= np.maximum(params.min_hits, params.rel_hits * seen), params)
    obstacles[np.hypot(x, y) < params.radar_clearance] = 0
    t2 = time.perf_counter()
    labels = py_raytrace(obstacles, grid.origin_cell())
    t3 = time.perf_counter()
    labels[~fov_mask(grid, params) | ~in_hull] = IGNORE
    st["hull+seen"] += t1 - t0 + (time.perf_counter() - t3)
    st["morphology"] += t2 - t1
    st["raytrace (Python)"] += t3 - t2
    return labels, obstacles, st


# ---------------------------------------------------------------- memory child

def child_main(args):
    """Label one scene in this fresh process; report the RSS high-water mark after imports and at the end."""
    def hwm():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
        return float("nan")
    before = hwm()
    scene = NuScenesIndex(args.dataroot, args.version).scene(args.scene)
    sweeps = [sw for _, _, sw in targets(scene)]
    label_scene(scene, LabelParams(), DEFAULT_GRID, sweeps)
    print(f"{before:.1f} {hwm():.1f}")


# ---------------------------------------------------------------- main

def fmt_ms(s):
    return f"{s * 1e3:9.1f} ms"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", type=Path, help="nuScenes-format dataroot (default: generate 1 synthetic scene)")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--scene", help="scene name (default: the first)")
    ap.add_argument("--duration", type=float, default=20.0, help="synthetic scene length, s")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--naive-frames", type=int, default=2)
    ap.add_argument("--naive-every", type=int, default=1, help="naive reference reads every n-th lidar sweep, scaled")
    ap.add_argument("--cold", action="store_true", help="also the cold page cache (root only: drops the machine's page cache)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child_main(args)

    tmp = None
    if args.dataroot is None:
        from labelgen.synth import write_synth
        tmp = tempfile.TemporaryDirectory(prefix="bench_labelgen_")
        args.dataroot = Path(tmp.name) / "synth"
        t0 = time.perf_counter()
        write_synth(args.dataroot, scenes=1, seed=0, version=args.version, duration=args.duration)
        print(f"data: synthetic scene ({args.duration:g} s) written by write_synth in {time.perf_counter() - t0:.1f} s "
              f"to {args.dataroot}")
    try:
        run(args)
    finally:
        if tmp is not None:
            tmp.cleanup()


def run(args):
    index = NuScenesIndex(args.dataroot, args.version)
    args.scene = args.scene or index.scene_names[0]
    scene = index.scene(args.scene)
    params, grid = LabelParams(), DEFAULT_GRID
    lidar = scene.sweeps["LIDAR_TOP"]
    tg = targets(scene)
    n_radar = sum(len(scene.sweeps.get(ch, [])) for ch in RADAR_CHANNELS)
    print(f"scene {args.scene} of {args.dataroot} ({args.version}): {len(lidar)} LIDAR_TOP sweeps, "
          f"{n_radar} radar sweeps (5 channels), {len(tg)} target frames (k={K}, stride={STRIDE}); "
          f"grid {grid.shape[0]}x{grid.shape[1]} @ {grid.res} m")
    print(f"single thread: NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']} OMP/MKL/OPENBLAS=1; "
          f"machine has {os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.2f} at start)")

    # warm-up: numba (load or compile; excluded) and page cache
    t0 = time.perf_counter()
    label_scene(scene, params, grid, [tg[0][2]])
    print(f"warm-up (numba load/compile + first read, excluded): {time.perf_counter() - t0:.2f} s")

    # I/O floor
    paths = [str(s.path) for s in lidar]
    io_floor(paths)
    runs = [io_floor(paths) for _ in range(args.repeat)]
    t_io, n_pts, c_io = min(r[0] for r in runs), runs[0][1], min(r[2] for r in runs)
    size_mb = sum(os.path.getsize(p) for p in paths) / 2 ** 20
    print(f"\nI/O floor (np.fromfile of {len(paths)} LIDAR_TOP files, {n_pts / len(paths):.0f} points/sweep avg, "
          f"{size_mb:.0f} MiB, warm page cache, best of {args.repeat}): {fmt_ms(t_io)} wall, {c_io * 1e3:.1f} ms CPU")

    # ours, builder's targets
    sweeps = [sw for _, _, sw in tg]
    runs = [label_scene(scene, params, grid, sweeps) for _ in range(args.repeat)]
    t_agg, t_frames, _, c_agg, c_frames = min(runs, key=lambda r: r[0] + r[1])
    c_ours = min(r[3] + r[4] for r in runs)
    t_ours = t_agg + t_frames
    per_frame = t_frames / len(sweeps)
    print(f"\nours (best of {args.repeat}, wall; CPU time of that run: aggregate {c_agg * 1e3:.1f} ms, "
          f"frames {c_frames * 1e3:.1f} ms):")
    print(f"  aggregate_scene (read + bin {len(lidar)} sweeps, hull) {fmt_ms(t_agg)}")
    print(f"  label_frame x {len(sweeps)} builder targets          {fmt_ms(t_frames)}  ({per_frame * 1e3:.2f} ms/frame)")
    print(f"  per scene                                    {fmt_ms(t_ours)}  "
          f"({t_ours / len(sweeps) * 1e3:.2f} ms/frame amortised)")

    # ours, every radar sweep a target
    every = [sw for ch in RADAR_CHANNELS for sw in scene.sweeps.get(ch, [])]
    fov = fov_mask(grid, params)
    agg = aggregate_scene(scene, params)
    t0 = time.perf_counter()
    for sw in every:
        label_frame(agg, sw.sensor_to_global, params, grid, fov)
    t_every = time.perf_counter() - t0
    print(f"  if every radar sweep were a target ({len(every)} frames): per-frame {per_frame * 1e3:.2f} ms x {len(every)} "
          f"+ aggregate = {fmt_ms(t_agg + per_frame * len(every))}; measured label_frame x {len(every)} "
          f"{fmt_ms(t_every)} ({t_every / len(every) * 1e3:.2f} ms/frame) + aggregate = {fmt_ms(t_agg + t_every)} "
          f"= {(t_agg + t_every) / t_io:.2f}x io floor")

    # naive reference
    moving = moving_instances(scene, params.moving_min_displacement) if params.remove_moving else set()
    picks = [tg[i * len(tg) // args.naive_frames] for i in range(min(args.naive_frames, len(tg)))]
    used = len(lidar[::args.naive_every])
    scale = len(lidar) / used
    which = (f"all {used}" if args.naive_every == 1 else
             f"{used} of {len(lidar)} (every {args.naive_every}-th; per-sweep stages scaled x{scale:.2f})")
    print(f"\nnaive reference on {len(picks)} frames, LidarPointCloud.from_file on {which} sweeps per frame:")
    naive_times, stages = [], {}
    for ch, t, sw in picks:
        t0 = time.perf_counter()
        lab_n, obs_n, st = naive_label(scene, sw, params, grid, moving, args.naive_every)
        el = time.perf_counter() - t0
        per_sweep = st["read"] + st["transform+filter+histogram"]
        el += per_sweep * (scale - 1)
        naive_times.append(el)
        for k, v in st.items():
            stages[k] = stages.get(k, 0.0) + v * (scale if k in ("read", "transform+filter+histogram") else 1)
        same_rt = np.array_equal(raytrace(obs_n, grid.origin_cell()), py_raytrace(obs_n, grid.origin_cell()))
        ours_lab = label_frame(agg, sw.sensor_to_global, params, grid, fov)
        valid = (ours_lab != IGNORE) & (lab_n != IGNORE)
        agree = float((ours_lab[valid] == lab_n[valid]).mean()) if valid.any() else float("nan")
        print(f"  {ch}[{t}]: {el:8.2f} s   (pure-Python ray trace == numba raytrace on its obstacles: {same_rt}; "
              f"label agreement with ours on cells both label: {agree:.3f})")
    t_naive = float(np.mean(naive_times))
    print("  stages, mean per frame: " + ", ".join(f"{k} {v / len(picks):.2f} s" for k, v in stages.items()))
    print(f"  naive per frame {t_naive:.2f} s")
    print(f"speed-up over naive, per frame (both read and aggregate the scene's lidar): "
          f"{t_naive / (t_ours / len(sweeps)):.0f}x amortised "
          f"(ours per scene / {len(sweeps)} targets = {t_ours / len(sweeps) * 1e3:.2f} ms), "
          f"{t_naive / ((t_agg + t_every) / len(every)):.0f}x amortised over every radar sweep")

    # peak memory of one scene's labelling, fresh child
    # -m from this tree's root: the child measures this tree's labelgen, not an installed copy's
    cmd = [sys.executable, "-m", "bench.labels", "--child", "--dataroot", str(Path(args.dataroot).resolve()),
           "--version", args.version, "--scene", args.scene]
    parent_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.split()
    ru_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
    hwm_import, hwm_end = float(out[0]), float(out[1])
    print(f"\npeak memory of one scene's labelling (fresh child process, aggregate + {len(sweeps)} frames): "
          f"{hwm_end:.0f} MB (child VmHWM; python + imports alone {hwm_import:.0f} MB, so labelling adds "
          f"{hwm_end - hwm_import:.0f} MB)")
    print(f"  ru_maxrss(RUSAGE_CHILDREN) = {ru_child:.0f} MB: an upper bound, since Linux folds the RSS the child "
          f"inherited at fork/vfork (this parent's high-water mark {parent_rss:.0f} MB) into the child's maxrss")

    print(f"\nper-frame cost: {per_frame * 1e3:.2f} ms label_frame, {t_ours / len(sweeps) * 1e3:.2f} ms amortised "
          f"with aggregation; naive {t_naive * 1e3:.0f} ms; speed-up {t_naive / (t_ours / len(sweeps)):.0f}x")
    print(f"CPU-time ratio (best of {args.repeat} each, robust to other load on the machine): "
          f"ours {c_ours * 1e3:.1f} ms / io floor {c_io * 1e3:.1f} ms = {c_ours / c_io:.2f}")
    cold = cold_cache_ratio(paths, scene, params, grid, sweeps) if args.cold else None
    if not args.cold:
        print("cold page cache: not measured (--cold, as root, drops the machine's page cache)")
    elif cold:
        print(f"cold page cache (caches dropped before each, best of 2): io floor {fmt_ms(cold[0])}, "
              f"ours {fmt_ms(cold[1])}: ours / io floor = {cold[1] / cold[0]:.2f}")
    else:
        print("cold page cache: not measured (needs root to write /proc/sys/vm/drop_caches)")
    print(f"labelgen per-scene time / io-floor time: {t_ours / t_io:.2f}")


def drop_page_cache() -> bool:
    """Drop the Linux page cache (root only); False where that is not allowed."""
    try:
        os.sync()
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
        return True
    except OSError:
        return False


def cold_cache_ratio(paths, scene, params, grid, sweeps, repeat=2):
    """(io floor, ours) wall seconds with the lidar files read from disk, not from memory:
    what a first pass over a real dataset on disk costs."""
    floors, ours = [], []
    for _ in range(repeat):
        if not drop_page_cache():
            return None
        floors.append(io_floor(paths)[0])
        drop_page_cache()
        t_agg, t_frames, *_ = label_scene(scene, params, grid, sweeps)
        ours.append(t_agg + t_frames)
    return min(floors), min(ours)


if __name__ == "__main__":
    main()
