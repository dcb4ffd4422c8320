"""Radar-only inference on one CPU core, each stage as frames/s and as a ratio to real time (five
radars at 13 Hz are 65 frames/s), all measured in one run:

  raw read   : the radar .pcd files of the scenes read from disk (bytes only), and parsed + checked
               (labelgen.nuscenes_io.read_radar): the floor under any window.
  window     : today's per-window path (labelgen.window.window_input: every window filters and warps
               its sweeps again) vs the streaming window (labelgen.window.scene_windows), K = --frames.
  net only   : torch eager, onnxruntime float32 and int8 (static QDQ, calibrated on the scene's own
               inputs: speed only, the mIoU change comes from `occ export --quantize int8`).
  end to end : occnet.deploy.predict.predict: radar files on disk -> streaming window -> net -> the
               prediction store (Zarr: each scene's own chunks encoded by its worker, linked in at assembly),
               per backend; beside it, for onnxruntime, the two-pass writer it replaced (each scene staged as
               an .npz, read back and encoded into the store: `two_pass_predict`, the naive reference), and
               the time a frame spends outside the net (1 / end to end - 1 / net alone, ms).
  map        : occnet.deploy.mapping fusion of the prediction store just written (every frame of every scene,
               time order, sensor model 'net'): read + argmax + fuse, the classes fuse alone, and
               occnet.deploy.mapping.fusion_benchmark (the probabilistic update, first scene), visibility-gated
               (the default) and ungated (--visibility none).
  build      : labelgen.build.process_scene (lidar labels + radar inputs of one synthetic scene, K
               --build-ks) with the streaming window vs with today's per-window path.

Beside them, end to end with onnxruntime float32 and int8 by stage (StageClock: each function predict
calls, own CPU time, ms a frame): the index, the net's load, the checks, radar parse + check, the streaming
window, quantisation, the store's chunks and assembly, the net (Backend.probs) and what lies outside it,
and end to end as x real time on a core of its own.

--quick keeps only those (no torch end to end, store writers, map or build rows).
--profile adds a cProfile of end to end with int8 (top functions by own time).
--options adds the onnxruntime session sweep that chose occnet.deploy.backends.session_options / ORT_BATCH:
graph optimisation level x frames per session.run, float32 and int8, net alone; and end to end CPU time per
`occ predict --batch-size` (which chose its default).

One core: torch.set_num_threads(1), onnxruntime intra-op 1 thread, numba / OpenMP / MKL 1 thread;
pin the process too (taskset -c 0). Default net: the default preset (occnet.learn.model.DEFAULT_PRESET) with
random weights at K = --frames (speed does not depend on the weights), another --preset, or --checkpoint.
The net's FLOPs per frame (torch.utils.flop_counter) times its frames/s is its achieved GFLOP/s,
printed beside one core's fp32 FMA peak (FMA units x SIMD width x 2 x clock, from /proc/cpuinfo).
"""
from __future__ import annotations

import os

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numba / numpy are imported: one core for everything

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

REAL_TIME = 5 * 13.0  # frames/s: five radars at ~13 Hz


def make_checkpoint(path: Path, frames: int, **hparams) -> Path:
    """A random-weight checkpoint of UNet(**hparams) at K = frames on the default grid."""
    import torch
    from labelgen.build import BuildConfig
    from labelgen.grid import DEFAULT_GRID
    from occnet.learn.model import UNet
    torch.manual_seed(0)
    net = UNet(1, 3, **hparams)
    cfg = {"frames": frames, "grid": DEFAULT_GRID.to_dict(), "model": net.hparams(), "in_channels": 1,
           "build": BuildConfig(frames=(frames,)).to_dict()}
    from occnet.learn.checkpoint import save_checkpoint
    return save_checkpoint({"model": net.state_dict(), "config": cfg}, path)


def reference_scene_windows(scene, cfg, raw, buffer=None):
    """scene_windows through today's per-window path (window_input), same frames in the same order."""
    from labelgen.window import window_input
    from labelgen.grid import RADAR_CHANNELS
    from labelgen.radar_input import target_indices
    return [(ch, t) + window_input(scene, ch, t, cfg, raw) for ch, name in enumerate(RADAR_CHANNELS)
            for t in target_indices(len(scene.sweeps.get(name, [])), cfg.k_max, cfg.stride)]


def reference_write_pred_store(path: Path, staged: list, attrs: dict, grid) -> None:
    """occ predict's assembly before each frame was written once: every staged scene .npz read back and
    written into the store's chunks (the same arrays, chunks and codecs)."""
    import zarr
    from labelgen.grid import CLASS_NAMES, RADAR_CHANNELS
    from labelgen.store import create_array, finish_store, open_npz
    from occnet.deploy.pred_store import CHUNK_FRAMES, PRED_KIND, PRED_POINT_FIELDS, PRED_SCHEMA_VERSION, QUANT, REWRITE
    sizes = []
    for p in staged:
        with open_npz(p, REWRITE) as z:
            sizes.append((z["channel"].shape[0], int(z["offsets"][-1])))
    n, m = sum(s[0] for s in sizes), sum(s[1] for s in sizes)
    H, W = grid.shape
    g = zarr.open_group(str(path), mode="w-", zarr_format=3)
    arrs = {"probs": create_array(g, "probs", (n, len(CLASS_NAMES), H, W), "uint8", CHUNK_FRAMES),
            "inputs": create_array(g, "inputs", (n, H, W), "uint8", CHUNK_FRAMES),
            "frames/scene": create_array(g, "frames/scene", (n,), "int32", 4096),
            "frames/channel": create_array(g, "frames/channel", (n,), "uint8", 4096),
            "frames/token": create_array(g, "frames/token", (n, 32), "uint8", 4096),
            "frames/timestamp": create_array(g, "frames/timestamp", (n,), "int64", 4096),
            "frames/pose": create_array(g, "frames/pose", (n, 4, 4), "float64", 4096),
            "points/offsets": create_array(g, "points/offsets", (n + 1,), "int64", 4096)}
    for f, (dt, width) in PRED_POINT_FIELDS.items():
        arrs[f"points/{f}"] = create_array(g, f"points/{f}", (m,) if width is None else (m, width), np.dtype(dt).name, 1 << 18)
    f0, p0 = 0, 0
    for si, p in enumerate(staged):
        with open_npz(p, REWRITE) as z:
            nf, npt = z["channel"].shape[0], int(z["offsets"][-1])
            arrs["probs"][f0:f0 + nf] = z["probs"]
            arrs["inputs"][f0:f0 + nf] = z["inputs"]
            arrs["frames/scene"][f0:f0 + nf] = np.full(nf, si, np.int32)
            for f in ("channel", "token", "timestamp", "pose"):
                arrs[f"frames/{f}"][f0:f0 + nf] = z[f]
            arrs["points/offsets"][f0 + 1:f0 + nf + 1] = z["offsets"][1:] + p0
            for f in PRED_POINT_FIELDS:
                arrs[f"points/{f}"][p0:p0 + npt] = z[f"pt_{f}"]
        f0, p0 = f0 + nf, p0 + npt
    attrs = dict(attrs, kind=PRED_KIND, pred_schema_version=PRED_SCHEMA_VERSION, grid=grid.to_dict(),
                 class_names=list(CLASS_NAMES), channels=list(RADAR_CHANNELS), n_frames=n, n_points=m,
                 quantization=f"uint8 round(p * {QUANT})")
    finish_store(g, path, arrs, attrs)


def two_pass_predict(root, version: str, out: Path, onnx: Path, batch_size: int) -> int:
    """The naive reference of end to end: predict's scene loop (same window, net, quantisation) with the
    two-pass store writer it replaced (each scene staged as an .npz, then reference_write_pred_store);
    returns the frames written. The window check, lock and resume bookkeeping of predict are left out."""
    from labelgen.common.staged import stage_npz
    from labelgen.nuscenes_io import NuScenesIndex
    from occnet.deploy.backends import load_backend
    from occnet.deploy.predict import predict_scene
    be = load_backend(None, onnx, "cpu", threads=1)
    index = NuScenesIndex(root, version)
    staging = out.with_name(out.name + ".staged")
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(staging, ignore_errors=True)
    staged = []
    for i, name in enumerate(index.scene_names):
        staged.append(staging / f"{i:05d}.npz")
        stage_npz(staged[-1], predict_scene(index.scene(name), be, 1, batch_size))
    reference_write_pred_store(out, staged, {"scenes": list(index.scene_names)}, be.grid)
    shutil.rmtree(staging)
    import zarr
    return int(zarr.open_group(str(out), mode="r").attrs["n_frames"])


class StageClock:
    """CPU time (time.process_time, s) of named stages of one run, each exclusive of the stages it calls."""

    def __init__(self):
        self.own: dict[str, float] = {}
        self.stack: list[float] = []

    def wrap(self, name: str, fn):
        def run(*args, **kwargs):
            t = time.process_time()
            self.stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.process_time() - t
                inner = self.stack.pop()
                self.own[name] = self.own.get(name, 0.0) + dt - inner
                if self.stack:
                    self.stack[-1] += dt
        return run


# stage name -> the (module[:class], attribute) that occnet.deploy.predict.predict calls it through
_P = "occnet.deploy.predict"
STAGES = {"index: tables (NuScenesIndex)": [(_P, "NuScenesIndex")],
          "index: scene records (NuScenesIndex.scene)": [("labelgen.nuscenes_io:NuScenesIndex", "scene")],
          "net load (load_backend)": [(_P, "load_backend")],
          "checks (window, radars, sweep files)": [(_P, f) for f in ("check_window", "check_radars", "check_sweep_files",
                                                                    "scene_frames")],
          "radar parse + check (read_radar_scene)": [("labelgen.window", "read_radar_scene")],
          "streaming window (scene_windows)": [("labelgen.window", "scene_windows")],
          "inputs gathered (scene_inputs' own)": [(_P, "scene_inputs")],
          "quantise (quantize)": [(_P, "quantize")],
          "store: scene chunks (stage_scene)": [(_P, "stage_scene")],
          "store: assembly (write_pred_store)": [(_P, "write_pred_store")]}
NET = "net (Backend.probs)"


def staged_predict(run) -> tuple[dict, float, int]:
    """run() (an occnet.deploy.predict.predict call returning its frames) with every STAGES function and the
    backend's `probs` (NET) wrapped by a StageClock -> (stage -> CPU s, total CPU s of the run, frames)."""
    import importlib
    clock, keep = StageClock(), []
    for name, where in STAGES.items():
        for mod, attr in where:
            mod, _, cls = mod.partition(":")
            owner = importlib.import_module(mod)
            owner = getattr(owner, cls) if cls else owner
            keep.append((owner, attr, getattr(owner, attr)))
            setattr(owner, attr, clock.wrap(name, getattr(owner, attr)))
    pm = importlib.import_module("occnet.deploy.predict")
    load = pm.load_backend

    def load_wrapped(*a, **k):
        be = load(*a, **k)
        be.probs = clock.wrap(NET, be.probs)
        return be
    pm.load_backend = load_wrapped
    try:
        t = time.process_time()
        frames = run()
        total = time.process_time() - t
    finally:
        pm.load_backend = load
        for owner, attr, fn in reversed(keep):
            setattr(owner, attr, fn)
    return clock.own, total, frames


def print_stages(rounds: dict) -> None:
    """rounds: label -> [staged_predict's (stage -> CPU s, total, frames) of each round]: ms a frame by stage,
    side by side, each row the least over the rounds (a busy machine's noise only adds time)."""
    results = {}
    for lb, rs in rounds.items():
        stages = {n: min(r[0].get(n, 0.0) for r in rs) for n in set().union(*(r[0] for r in rs))}
        results[lb] = (stages, min(r[1] for r in rs), rs[0][2], min(r[1] - r[0].get(NET, 0.0) for r in rs))
    labels = list(results)
    names = [n for n in list(STAGES) + [NET] if any(n in r[0] for r in results.values())]
    print(f"\nend to end by stage, CPU ms a frame (the stages' own time; each row the least of {len(rs)} rounds)")
    print(f"  {'stage':<48}" + "".join(f"{lb:>22}" for lb in labels))
    for n in names:
        print(f"  {n:<48}" + "".join(f"{1e3 * r[0].get(n, 0.0) / r[2]:22.3f}" for r in results.values()))
    other = {lb: min(r[1] - sum(r[0].values()) for r in rounds[lb]) for lb in labels}
    print(f"  {'other (lock, staging, manifest, open_pred)':<48}" + "".join(
        f"{1e3 * other[lb] / results[lb][2]:22.3f}" for lb in labels))
    print(f"  {'outside the net (total - net, least of a round)':<48}" + "".join(
        f"{1e3 * r[3] / r[2]:22.3f}" for r in results.values()))
    print(f"  {'end to end (total)':<48}" + "".join(f"{1e3 * r[1] / r[2]:22.3f}" for r in results.values()))
    print(f"  {'end to end, x real time on a core of its own':<48}" + "".join(
        f"{r[2] / r[1] / REAL_TIME:22.2f}" for r in results.values()))


def core_peak_gflops(fma_units: int = 2) -> tuple[float | None, str]:
    """One core's float32 FMA peak, GFLOP/s = FMA units x SIMD lanes (AVX-512: 16, AVX2 / FMA: 8, SSE: 4)
    x 2 (a multiply and an add) x clock (GHz, /proc/cpuinfo's 'cpu MHz'), and how it was derived.
    FMA units per core are not in /proc/cpuinfo: fma_units is taken as given (2 on current x86 server cores)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None, "no /proc/cpuinfo"
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    mhz = next((float(ln.split(":", 1)[1]) for ln in info.splitlines() if ln.startswith("cpu MHz")), None)
    lanes, isa = (16, "avx512f") if "avx512f" in flags else (8, "avx2+fma") if {"avx2", "fma"} <= flags else (4, "sse")
    if mhz is None:
        return None, f"{isa}, no clock in /proc/cpuinfo"
    vnni = ", avx512_vnni" if "avx512_vnni" in flags else ", avx_vnni" if "avx_vnni" in flags else ""
    return fma_units * lanes * 2 * mhz / 1e3, f"{fma_units} FMA units x {lanes} fp32 lanes ({isa}{vnni}) x 2 x {mhz / 1e3:.2f} GHz"


def rate(fn, n: int, repeat: int = 1, clock=time.perf_counter) -> float:
    """n items / best time of `repeat` calls of fn (s): wall time, or with clock=time.process_time the
    process's CPU time (all its threads), which a busy machine's other processes do not inflate."""
    best = float("inf")
    for _ in range(repeat):
        t = clock()
        fn()
        best = min(best, clock() - t)
    return n / best


def same_windows(a: list, b: list) -> bool:
    """Two scene_windows results hold the same frames: channel, target, every K's grid and the window's points."""
    return len(a) == len(b) and all(
        p[:2] == q[:2] and p[3].keys() == q[3].keys() and all(np.array_equal(p[3][k], q[3][k]) for k in p[3])
        and all(np.array_equal(getattr(p[2], f.name), getattr(q[2], f.name)) for f in dataclasses.fields(p[2]))
        for p, q in zip(a, b))


def window_rates(scenes, raws, wcfg, n_frames: int, repeat: int = 3) -> tuple[float, float]:
    """Frames/s of the per-window reference and of the streaming window, each the best of `repeat` calls taken
    in turn (a change of load hits both alike), after checking they make the same windows (a fast wrong
    answer does not win)."""
    from labelgen.window import scene_windows
    ref_fn = lambda: [reference_scene_windows(sc, wcfg, r) for sc, r in zip(scenes, raws)]  # noqa: E731
    stream_fn = lambda: [scene_windows(sc, wcfg, r) for sc, r in zip(scenes, raws)]  # noqa: E731
    if not all(same_windows(a, b) for a, b in zip(ref_fn(), stream_fn())):  # also the warm-up of both
        raise SystemExit("bench: the streaming window differs from the per-window reference")
    best = [float("inf"), float("inf")]
    for _ in range(repeat):
        for i, fn in enumerate((ref_fn, stream_fn)):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return n_frames / best[0], n_frames / best[1]


def net_rate(be, x: np.ndarray, batch: int, clock=time.perf_counter) -> float:
    be.probs(x[:batch])  # warm-up: onnxruntime allocates its arena on the first run
    return rate(lambda: [be.probs(x[s:s + batch]) for s in range(0, len(x), batch)], len(x), 2, clock)


def writer_rates(res: dict, grid, tmp: Path, repeat: int = 3) -> dict:
    """The store writers alone on one scene's prediction (predict_scene's dict), frames per CPU second:
    written once (stage_scene + write_pred_store) under the pred store's codecs and under the dataset
    store's (zstd 5, bit shuffle: the two-pass writer's), and the two-pass writer (stage_npz + reference_write_pred_store)."""
    from labelgen.common.staged import stage_npz
    from labelgen.store import COMPRESSORS
    from occnet.deploy import pred_store
    n, attrs = int(res["channel"].shape[0]), {"scenes": ["scene-0000"]}

    def once():
        pred_store.stage_scene(tmp / "w" / "00000.chunks", res, 0, n)
        pred_store.write_pred_store(tmp / "w" / "store.zarr", [tmp / "w" / "00000.chunks"], attrs, grid)

    def two_pass():
        stage_npz(tmp / "w" / "00000.npz", res)
        reference_write_pred_store(tmp / "w" / "store.zarr", [tmp / "w" / "00000.npz"], attrs, grid)
    out = {}
    for name, fn, codecs in (("written once", once, None), ("written once, zstd 5 bitshuffle", once, COMPRESSORS),
                             ("two-pass", two_pass, None)):
        keep = pred_store.PRED_COMPRESSORS, pred_store.PRED_ROW_COMPRESSORS
        if codecs:
            pred_store.PRED_COMPRESSORS = pred_store.PRED_ROW_COMPRESSORS = codecs
        try:
            best = float("inf")
            for _ in range(repeat):
                shutil.rmtree(tmp / "w", ignore_errors=True)
                t = time.process_time()
                fn()
                best = min(best, time.process_time() - t)
            out[name] = n / best
        finally:
            pred_store.PRED_COMPRESSORS, pred_store.PRED_ROW_COMPRESSORS = keep
    shutil.rmtree(tmp / "w", ignore_errors=True)
    return out


def options_sweep(paths: dict, x: np.ndarray, rounds: int = 3) -> None:
    """Net alone, frames per CPU second per (model, graph level, frames per run): the best of `rounds` interleaved rounds
    (every setting once per round, so a change of machine load hits all settings alike)."""
    import onnxruntime as ort
    from occnet.deploy.backends import session_options
    batches = (1, 4, 8, 16, 32, 64)
    xb = x.astype(np.float32)[:, None]
    sessions = {(name, level): ort.InferenceSession(str(path), session_options(1, level), providers=["CPUExecutionProvider"])
                for name, path in paths.items() for level in ("basic", "extended", "all")}
    best = {}
    for _ in range(rounds):
        for key, s in sessions.items():
            for b in batches:
                s.run(None, {"input": xb[:b]})
                r = rate(lambda: [s.run(None, {"input": xb[i:i + b]}) for i in range(0, len(xb), b)], len(xb),
                         clock=time.process_time)  # CPU time: the other processes of a busy machine do not count
                best[key + (b,)] = max(best.get(key + (b,), 0.0), r)
    print(f"\nonnxruntime session options, net alone, frames per CPU second, best of {rounds} interleaved rounds "
          f"(1 intra-op thread, 1 inter-op, sequential)")
    print(f"{'model':<8} {'graph level':<12}" + "".join(f"{'batch ' + str(b):>10}" for b in batches))
    for name, level in sessions:
        print(f"{name:<8} {level:<12}" + "".join(f"{best[(name, level, b)]:10.1f}" for b in batches))


def batch_sweep(run, paths: dict, rounds: int = 3, batches=(4, 8, 16, 32, 64, 128)) -> None:
    """End to end (run(onnx path, batch size) -> frames: occnet.deploy.predict.predict), CPU ms a frame per
    model and predict --batch-size: the best of `rounds` interleaved rounds."""
    best = {}
    for _ in range(rounds):
        for name, path in paths.items():
            for b in batches:
                t = time.process_time()
                n = run(path, b)
                best[(name, b)] = min(best.get((name, b), float("inf")), (time.process_time() - t) / n)
    print(f"\nocc predict --batch-size, end to end CPU ms a frame, best of {rounds} interleaved rounds")
    print(f"{'model':<8}" + "".join(f"{'batch ' + str(b):>11}" for b in batches))
    for name in paths:
        print(f"{name:<8}" + "".join(f"{1e3 * best[(name, b)]:11.3f}" for b in batches))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None, help="a trained checkpoint (default: random default U-Net)")
    ap.add_argument("--frames", dest="frames", metavar="K", type=int, default=20, help="K of the random net")
    ap.add_argument("--preset", default=None, help="preset of the random net (occnet.learn.model.PRESETS; default DEFAULT_PRESET)")
    ap.add_argument("--fma-units", type=int, default=2, help="FMA units per core, for the peak (not in /proc/cpuinfo)")
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--duration", type=float, default=8.0, help="s per synthetic scene")
    ap.add_argument("--batch-size", type=int, default=32, help="frames per Backend.probs call (predict's --batch-size)")
    ap.add_argument("--build-ks", dest="build_frames", metavar="KS", default="1,5,10,20", help="K of the build row (make all's)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of end to end (best of)")
    ap.add_argument("--options", action="store_true", help="also the onnxruntime session options sweep")
    ap.add_argument("--profile", action="store_true", help="also cProfile of end to end with onnxruntime int8 (top by own time)")
    ap.add_argument("--quick", action="store_true", help="only the reads, the window, the net alone and end to end with "
                    "onnxruntime (and its stages); no torch end to end, writers, map or build")
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    import labelgen.window as window_module
    from labelgen.build import BuildConfig, process_scene
    from labelgen.window import read_radar_scene, scene_windows
    from labelgen.grid import RADAR_CHANNELS
    from labelgen.nuscenes_io import NuScenesIndex, read_radar
    from labelgen.synth import write_synth
    from occnet.deploy import fusion, mapping
    from occnet.deploy.export import onnx_bytes, quantize_int8
    from occnet.deploy.backends import ORT_BATCH, OnnxBackend, TorchBackend
    from occnet.deploy.pred_store import open_pred, scene_slices
    from occnet.deploy.predict import predict
    from occnet.learn.model import DEFAULT_PRESET, PRESETS, flops_per_frame
    tmp = Path(tempfile.mkdtemp(prefix="occ-bench-predict-"))
    try:
        root = write_synth(tmp / "root", scenes=a.scenes, seed=0, duration=a.duration)
        ck = a.checkpoint or make_checkpoint(tmp / "net.pt", a.frames, **PRESETS[a.preset or DEFAULT_PRESET])
        tb = TorchBackend(ck, device="cpu", threads=1)
        flops = flops_per_frame(tb.model, tb.grid.shape)
        cfg = tb.input_cfg
        wcfg = dataclasses.replace(cfg.window, stride=1)  # every sweep a target
        index = NuScenesIndex(root, "v1.0-synth")
        scenes = [index.scene(n) for n in index.scene_names]
        # numba kernels compiled / loaded before any timing
        raw0 = read_radar_scene(scenes[0])
        win = scene_windows(scenes[0], wcfg, raw0)
        x = np.array([g[cfg.k_max] for *_, g in win], np.uint8)
        onnx_path = tmp / "net.onnx"
        onnx_path.write_bytes(onnx_bytes(tb))
        int8_path = tmp / "net-int8.onnx"
        int8_path.write_bytes(quantize_int8(onnx_path.read_bytes(), x[:256]))
        ob, qb = OnnxBackend(onnx_path, threads=1), OnnxBackend(int8_path, threads=1)
        diff = max(float(np.abs(ob.probs(x[s:s + 32]) - tb.probs(x[s:s + 32])).max()) for s in range(0, len(x), 32))
        n_frames = sum(len(scene_windows(sc, wcfg, read_radar_scene(sc))) for sc in scenes)
        print(f"net {tb.net_cfg['model']}, K={tb.frames}, grid {tb.grid.shape}, input radars {cfg.input_radars}; "
              f"{n_frames} target frames of {a.scenes} x {a.duration:.0f} s synthetic scenes; 1 thread; "
              f"onnxruntime vs torch max abs prob diff {diff:.2e}; onnxruntime {ORT_BATCH} frames per run")
        rows = []
        paths = [sw.path for sc in scenes for ch in RADAR_CHANNELS for sw in sc.sweeps.get(ch, [])]
        rows.append(("raw read: radar file bytes", rate(lambda: [Path(p).read_bytes() for p in paths], n_frames, 3)))
        rows.append(("raw read: parse + check (read_radar)", rate(lambda: [read_radar(p) for p in paths], n_frames, 3)))
        raws = [read_radar_scene(sc) for sc in scenes]
        ref, stream = window_rates(scenes, raws, wcfg, n_frames)
        rows += [("window: today's per-window path", ref), ("window: streaming", stream)]
        nets, nets_cpu = {}, {}
        for name, be in (("torch eager", tb), ("onnxruntime float32", ob), ("onnxruntime int8", qb)):
            nets[name] = net_rate(be, x, a.batch_size)
            nets_cpu[name] = net_rate(be, x, a.batch_size, time.process_time)
            rows.append((f"net only, {name}", nets[name]))
        # end to end: each variant once per round, interleaved, best of --rounds (a change of machine load hits all alike)
        runs = {"torch eager": lambda: predict(root, "v1.0-synth", tmp / "pred.zarr", overwrite=True, threads=1, device="cpu",
                                               batch_size=a.batch_size, checkpoint=ck)["frames"]}
        for name, path in (("onnxruntime float32", onnx_path), ("onnxruntime int8", int8_path)):
            runs[name] = lambda path=path: predict(root, "v1.0-synth", tmp / "pred.zarr", overwrite=True, threads=1,
                                                   device="cpu", batch_size=a.batch_size, onnx=path)["frames"]
            runs[f"{name}, two-pass"] = lambda path=path: two_pass_predict(root, "v1.0-synth", tmp / "two-pass.zarr",
                                                                           path, a.batch_size)
        from labelgen.store import COMPRESSORS
        from occnet.deploy import pred_store

        def with_codecs(fn, codecs):  # the grids under other codecs: the store's codec choice, measured in this run
            def run():
                keep = pred_store.PRED_COMPRESSORS, pred_store.PRED_ROW_COMPRESSORS
                pred_store.PRED_COMPRESSORS = pred_store.PRED_ROW_COMPRESSORS = codecs
                try:
                    return fn()
                finally:
                    pred_store.PRED_COMPRESSORS, pred_store.PRED_ROW_COMPRESSORS = keep
            return run
        runs["onnxruntime int8, once, zstd 5 bitshuffle"] = with_codecs(lambda: predict(
            root, "v1.0-synth", tmp / "pred-zstd5.zarr", overwrite=True, threads=1, device="cpu", batch_size=a.batch_size,
            onnx=int8_path)["frames"], COMPRESSORS)
        if a.quick:
            runs = {name: runs[name] for name in ("onnxruntime float32", "onnxruntime int8")}
        e2e = {}
        e2e_cpu = {}
        staged = {}  # the same end to end with its stages clocked (StageClock), every round's, per backend
        for _ in range(a.rounds):
            for name, fn in runs.items():
                t, c = time.perf_counter(), time.process_time()
                nf = fn()
                e2e[name] = max(e2e.get(name, 0.0), nf / (time.perf_counter() - t))
                e2e_cpu[name] = max(e2e_cpu.get(name, 0.0), nf / (time.process_time() - c))
            for name in ("onnxruntime float32", "onnxruntime int8"):
                staged.setdefault(name, []).append(staged_predict(runs[name]))
        if a.quick:
            print(f"\n{'stage':<44} {'frames/s':>9} {'x real time (65 frames/s)':>26}")
            for name, fps in rows + [(f"end to end, {n}", f) for n, f in e2e.items()]:
                print(f"{name:<44} {fps:9.1f} {fps / REAL_TIME:26.2f}")
            print("\nCPU time, ms a frame: net alone " + ", ".join(f"{n} {1e3 / f:.3f}" for n, f in nets_cpu.items()))
            print_stages(staged)
            if a.options:
                options_sweep({"float32": onnx_path, "int8": int8_path}, x[:128])
                batch_sweep(lambda path, b: predict(root, "v1.0-synth", tmp / "pred.zarr", overwrite=True, threads=1,
                                                    device="cpu", batch_size=b, onnx=path)["frames"],
                            {"float32": onnx_path, "int8": int8_path}, a.rounds)
            return
        from occnet.deploy.predict import predict_scene
        res0 = predict_scene(scenes[0], qb, 1, a.batch_size)
        g0n = res0["channel"].shape[0]
        writers = writer_rates(res0, tb.grid, tmp)
        rows += [(f"end to end, {name}" + (" writer" if name.endswith("two-pass") else ""), fps) for name, fps in e2e.items()]
        size = {k: sum(f.stat().st_size for f in (tmp / k).rglob("*") if f.is_file()) for k in ("pred.zarr", "pred-zstd5.zarr", "two-pass.zarr")}
        import zarr
        two, once = zarr.open_group(str(tmp / "two-pass.zarr"), mode="r"), open_pred(tmp / "pred.zarr")
        same = all(np.array_equal(two[k][:], once[k][:]) for k in ("probs", "inputs", "frames/pose", "points/xy"))
        g = open_pred(tmp / "pred.zarr")
        sgrid = tb.grid

        def fuse_all(cls_of):
            for name, sl in scene_slices(g).items():
                poses = g["frames/pose"][sl]
                order = fusion.time_order(g["frames/timestamp"][sl], g["frames/channel"][sl])
                cls = cls_of(sl)
                m = fusion.Mapper(fusion.map_grid(poses, sgrid, fusion.MapParams().res), sgrid, fusion.MapParams())
                for i in order:
                    m.add(cls[i], poses[i])
        cls_cache = {sl.start: mapping.scene_classes(g, sl, "net") for sl in scene_slices(g).values()}
        fuse_all(lambda sl: cls_cache[sl.start])  # numba warm-up
        rows.append(("map: read + argmax + fuse", rate(lambda: fuse_all(lambda sl: mapping.scene_classes(g, sl, "net")),
                                                      int(g.attrs["n_frames"]))))
        rows.append(("map: fuse alone", rate(lambda: fuse_all(lambda sl: cls_cache[sl.start]), int(g.attrs["n_frames"]), 3)))
        fb = mapping.fusion_benchmark(tmp / "pred.zarr", "net", "probabilistic",
                                      params=fusion.MapParams(visibility="gated"), repeat=3)
        fbn = mapping.fusion_benchmark(tmp / "pred.zarr", "net", "probabilistic", repeat=3)  # the default, ungated
        rows.append(("map: fuse alone, probabilistic gated (1st scene)", fb["frames_per_s"]))
        rows.append(("map: fuse alone, probabilistic ungated", fbn["frames_per_s"]))
        bcfg = BuildConfig(frames=tuple(int(k) for k in a.build_frames.split(",")))
        nb_frames = int(process_scene(scenes[0], bcfg)["labels"].shape[0])
        b_stream = rate(lambda: process_scene(scenes[0], bcfg), nb_frames)
        window_module.scene_windows = reference_scene_windows
        try:
            b_ref = rate(lambda: process_scene(scenes[0], bcfg), nb_frames)
        finally:
            window_module.scene_windows = scene_windows
        rows += [(f"build scene (K {a.build_frames}): per-window", b_ref), (f"build scene (K {a.build_frames}): streaming", b_stream)]
        print(f"\n{'stage':<44} {'frames/s':>9} {'x real time (65 frames/s)':>26}")
        for name, fps in rows:
            print(f"{name:<44} {fps:9.1f} {fps / REAL_TIME:26.2f}")
        print("\nratios (same run)")
        print(f"  streaming window / today's per-window path   {stream / ref:6.2f}")
        for name in e2e:
            net = nets[name.split(",")[0]]
            print(f"  end to end {name:<30} / real time   {e2e[name] / REAL_TIME:6.2f}   net alone / end to end "
                  f"{net / e2e[name]:5.2f}   outside the net {1e3 / e2e[name] - 1e3 / net:6.3f} ms a frame")
        print("\nCPU time (the process's, all threads; what a core of its own would take), ms a frame")
        print(f"  {'end to end':<52} {'end to end':>10} {'net alone':>10} {'outside the net':>16}")
        for name in e2e_cpu:
            net = nets_cpu[name.split(",")[0]]
            print(f"  {name:<52} {1e3 / e2e_cpu[name]:10.3f} {1e3 / net:10.3f} {1e3 / e2e_cpu[name] - 1e3 / net:16.3f}")
        for name, fps in writers.items():
            print(f"  store writer alone (1st scene, {int(g0n)} frames), {name:<38} {1e3 / fps:8.3f}")
        print(f"  store writer alone, two-pass / written once   {writers['written once'] / writers['two-pass']:6.2f}")
        for name in ("onnxruntime float32", "onnxruntime int8"):
            print(f"  end to end {name}, written once / two-pass writer   {e2e[name] / e2e[name + ', two-pass']:6.2f}")
        print(f"  end to end onnxruntime int8, written once, zstd 1 / zstd 5 bitshuffle (the two-pass writer's) "
              f"{e2e['onnxruntime int8'] / e2e['onnxruntime int8, once, zstd 5 bitshuffle']:6.2f}")
        print(f"  the two writers' stores hold equal probs, inputs, poses, points: {same}; store bytes a frame, "
              f"written once {size['pred.zarr'] / int(once.attrs['n_frames']):.0f} (zstd 5 bitshuffle "
              f"{size['pred-zstd5.zarr'] / int(once.attrs['n_frames']):.0f}), two-pass {size['two-pass.zarr'] / int(once.attrs['n_frames']):.0f}")
        print(f"  int8 / float32 onnxruntime, net alone        {nets['onnxruntime int8'] / nets['onnxruntime float32']:6.2f}")
        print(f"  build scene, streaming / per-window          {b_stream / b_ref:6.2f}")
        print(f"  map fusion, visibility gated / none          {fb['frames_per_s'] / fbn['frames_per_s']:6.2f}")
        print_stages(staged)
        peak, how = core_peak_gflops(a.fma_units)
        print(f"\nthe net: {flops / 1e9:.4f} GFLOP a frame (torch.utils.flop_counter); one core's fp32 FMA peak "
              + (f"{peak:.1f} GFLOP/s ({how})" if peak else f"unknown ({how})"))
        for name, fps in nets.items():  # int8 runs integer ops: its GFLOP/s is the float net's work per second
            print(f"  net alone, {name:<20} {fps * flops / 1e9:7.1f} GFLOP/s" + (f"  {fps * flops / 1e9 / peak:6.1%} of peak" if peak else ""))
        if a.profile:
            import cProfile
            import pstats
            pr = cProfile.Profile()
            pr.enable()
            predict(root, "v1.0-synth", tmp / "prof.zarr", overwrite=True, threads=1, device="cpu",
                    batch_size=a.batch_size, onnx=int8_path)
            pr.disable()
            st = pstats.Stats(pr)
            total = sum(v[2] for v in st.stats.values())
            print(f"\nprofile, end to end onnxruntime int8 ({total:.2f} s own time in all functions), top 10 by own time")
            for (f, line, fn), v in sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:10]:
                print(f"  {v[2]:7.3f} s {100 * v[2] / total:5.1f} %  {Path(f).name}:{line}({fn})")
        if a.options:
            options_sweep({"float32": onnx_path, "int8": int8_path}, x[:128])
            batch_sweep(lambda path, b: predict(root, "v1.0-synth", tmp / "pred.zarr", overwrite=True, threads=1,
                                                device="cpu", batch_size=b, onnx=path)["frames"],
                        {"float32": onnx_path, "int8": int8_path}, a.rounds)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
