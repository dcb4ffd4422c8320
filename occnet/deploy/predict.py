"""`occ predict`: the trained net applied to radar-only logs -> a prediction store (occnet/deploy/PRED_SCHEMA.md).

For every target sweep of each radar the K-sweep input is built by labelgen.window.scene_windows
(the streaming window), the very function build-dataset uses (same window, dynamic filter and
grid), so the inputs are byte-equal to the store's for the same frames. Lidar is never read.

The backends (torch, onnxruntime) are occnet.deploy.backends; the store's schema is occnet.deploy.pred_store.

Scenes stream one at a time: each is staged atomically as the folder `<out>.partial/scenes/NNNNN.chunks`
(occnet.deploy.pred_store.stage_scene: its frames' grids already encoded as the store's chunks, so each
frame is written once); a killed run keeps its staged scenes and the same command resumes. When every
scene is staged one writer assembles the Zarr store (the scenes' chunks linked in, the rest written) and
moves it into place (`complete` set last). The partial folder, its manifest, resume, lock and assembly
are labelgen.common.staged, as build-dataset's.
"""
from __future__ import annotations

import dataclasses

import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from labelgen import __version__
from labelgen.config import BuildConfig
from labelgen.scenes import check_store_scenes, resolve_scenes
from labelgen.window import check_sweep_files, scene_targets, scene_window_arrays, window_scene
from labelgen.common.errors import ConfigError, DataError, StoreError, check_int
from labelgen.grid import CLASS_NAMES, RADAR_CHANNELS
from labelgen.nuscenes_io import NuScenesIndex
from labelgen.common.staged import Staging, lock
from occnet.deploy.backends import Backend, load_backend, with_sweeps
from occnet.deploy.pred_store import PRED_POINT_FIELDS, open_pred, quantize, stage_scene, write_pred_store
from occnet.learn.window_span import check_span, median_period_s, training_period_s


KEEP_SWEEPS = 200_000  # radar sweeps of the checked scenes kept in memory for the loop (~1 kB each: ~200 MB)


def radar_tracks(scene) -> list:
    """Each radar's sweep timestamps (µs) of a scene (already in the input's sweeps mode), for check_window."""
    return [[s.timestamp for s in scene.sweeps.get(ch, [])] for ch in RADAR_CHANNELS]


def check_window(backend: Backend, tracks: list, where: str) -> dict:
    """The window durations (s) of the net's training and of this input: K x the median sweep period of
    the selected scenes' radar_tracks (in the input's sweeps mode). ConfigError (one line) when they
    differ by more than WINDOW_FACTOR."""
    return check_span(backend.frames, training_period_s(backend.net_cfg), median_period_s(tracks),
                      f"({backend.input_cfg.sweeps}) of {where}")


# ---------------------------------------------------------------- per scene

def check_radars(scene, where: str = "") -> None:
    """Every radar channel must have sweeps: the map fuses all five. where: the dataroot, for the message."""
    missing = [ch for ch in RADAR_CHANNELS if not scene.sweeps.get(ch)]
    if missing:
        raise DataError(f"{where + ': ' if where else ''}scene {scene.name}: no sample_data of radar channel {', '.join(missing)}; "
                        f"expected all of {', '.join(RADAR_CHANNELS)}")


def scene_frames(scene, cfg: BuildConfig, stride: int = 1) -> int:
    """How many frames scene_inputs makes of a scene: from its index alone (no file read)."""
    return len(scene_targets(scene, dataclasses.replace(cfg.window, stride=stride)))


def scene_inputs(scene, cfg: BuildConfig, stride: int = 1) -> dict:
    """Every target sweep (windows every `stride` sweeps) of every radar of a scene -> input grids,
    window points, channel, token, timestamp, pose (target sensor -> global). Reads radar files only."""
    wcfg = dataclasses.replace(cfg.window, stride=stride)
    scene = window_scene(scene, wcfg)
    check_radars(scene)
    check_sweep_files(scene, RADAR_CHANNELS)
    res = scene_window_arrays(scene, wcfg, PRED_POINT_FIELDS)
    res["inputs"] = res["inputs"][cfg.k_max]
    return res


def predict_scene(scene, backend: Backend, stride: int = 1, batch_size: int = 32) -> dict:
    """scene_inputs + the net's quantised probabilities (n, 3, H, W) uint8."""
    res = scene_inputs(scene, backend.input_cfg, stride)
    x = res["inputs"]
    H, W = backend.grid.shape
    q = np.empty((len(x), len(CLASS_NAMES), H, W), np.uint8)
    for s in range(0, len(x), batch_size):
        quantize(backend.probs(x[s:s + batch_size]), q[s:s + batch_size], overwrite=True)  # its own probs array
    res["probs"] = q
    return res


# ---------------------------------------------------------------- driver

_WORKER: dict = {}


def _worker_init(spec):
    checkpoint, onnx, device, sweeps, calibration = spec
    _WORKER["backend"] = with_sweeps(load_backend(checkpoint, onnx, device, threads=1, calibration=calibration), sweeps)


def _stage(args):
    """Predict scene i, rows [a, b) of a store of n frames, and stage it as `dest`."""
    i, scene, dest, (a, b, n), stride, batch_size, backend = args
    backend = backend or _WORKER["backend"]
    res = predict_scene(scene, backend, stride, batch_size)
    if res["channel"].shape[0] != b - a:  # the rows were laid out from the index: a window lost is a bug
        raise RuntimeError(f"scene {scene.name}: {res['channel'].shape[0]} frames, its index gives {b - a}")
    stage_scene(dest, res, a, n)
    return i, b - a


def predict(dataroot, version: str, out, checkpoint=None, onnx=None, scenes=None, sweeps: str | None = None,
            stride: int = 1, workers: int = 1, device: str = "auto", batch_size: int = 32, overwrite: bool = False,
            on_start: Callable | None = None, on_scene: Callable | None = None, threads: int | None = None,
            allow_window_mismatch: bool = False, calibration=None, store=None) -> dict:
    """Predict every target sweep of the selected scenes into the prediction store `out`; resumable.

    store: the dataset store the scenes were taken from (labelgen.scenes.parse_scenes), checked to be of
    this dataroot (labelgen.scenes.check_store_scenes).
    sweeps: None keeps the training store's mode (all | keyframes). stride: sweeps between target
    frames of one radar (1: every sweep from the K-th on). A window whose duration differs from the
    net's training windows by more than WINDOW_FACTOR is refused unless allow_window_mismatch.
    calibration: a calibration.json for the checkpoint (default: the one it carries). Returns a summary dict.
    """
    out = Path(out)
    if stride < 1:
        raise ConfigError(f"stride {stride}: expected a positive number of sweeps", param="stride", value=stride)
    if workers < 1:
        raise ConfigError(f"workers {workers}: expected at least 1", param="workers", value=workers)
    check_int("batch_size", batch_size)
    with lock(out, "the prediction store"):  # one predict at a time into `out` (and its .partial)
        return _predict(dataroot, version, out, checkpoint, onnx, scenes, sweeps, stride, workers, device, batch_size,
                        overwrite, on_start, on_scene, threads, allow_window_mismatch, calibration, store)


def _predict(dataroot, version, out: Path, checkpoint, onnx, scenes, sweeps, stride, workers, device, batch_size,
             overwrite, on_start, on_scene, threads, allow_window_mismatch=False, calibration=None, store=None) -> dict:
    if out.exists() and not overwrite:
        raise StoreError(f"{out}: prediction store already exists; pass --overwrite to replace it")
    backend = with_sweeps(load_backend(checkpoint, onnx, device, threads, calibration), sweeps)
    cfg = backend.input_cfg
    index = NuScenesIndex(dataroot, version)
    names = resolve_scenes(index, scenes)
    if store is not None:
        check_store_scenes(store, names, index)
    counts, tracks = [], []  # every scene's frames (its rows in the store, whose chunks its worker writes)
    kept, n_kept = {}, 0  # the scenes read here, kept for the loop (not read twice) up to KEEP_SWEEPS
    for i, name in enumerate(names):  # every scene checked before anything is written
        sc = index.scene(name, RADAR_CHANNELS, boxes=False)
        n_kept += sum(len(v) for v in sc.sweeps.values())
        if n_kept <= KEEP_SWEEPS:
            kept[i] = sc
        sc_in = window_scene(sc, cfg.window)
        check_radars(sc_in, f"{index.dataroot / version}")
        counts.append(scene_frames(sc, cfg, stride))
        tracks += radar_tracks(sc_in)
    window = None if allow_window_mismatch else check_window(backend, tracks, f"{index.dataroot / version}")
    manifest = {"net": backend.identity, "input": cfg.to_dict(), "stride": int(stride), "scenes": names,
                "dataroot": str(Path(dataroot).resolve()), "version": version, "package_version": __version__}
    st = Staging(out, manifest, "predict.json")
    st.open(overwrite, lambda partial, what: StoreError(
        f"{partial}: an unfinished prediction with another net or other parameters ({what}) is here; "
        "rerun it with the same flags, or pass --overwrite to start over"))
    todo = st.todo(len(names), ("chunks",))
    rows = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    span = {i: (int(rows[i]), int(rows[i + 1]), int(rows[-1])) for i in range(len(names))}
    if on_start:
        on_start(len(names), len(names) - len(todo))
    t0 = time.time()

    def scene_of(i):
        return kept.pop(i, None) or index.scene(names[i], RADAR_CHANNELS, boxes=False)
    if workers > 1 and len(todo) > 1:
        spec = (checkpoint, onnx, device, sweeps, calibration)
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(spec,)) as pool:
            jobs = ((i, scene_of(i), st.item(i, "chunks"), span[i], stride, batch_size, None) for i in todo)
            for i, n in pool.map(_stage, jobs):
                on_scene and on_scene(names[i], n)
    else:
        for i in todo:
            _, n = _stage((i, scene_of(i), st.item(i, "chunks"), span[i], stride, batch_size, backend))
            on_scene and on_scene(names[i], n)
    attrs = {"scenes": names, "net": backend.identity, "input": cfg.to_dict(), "frames": backend.frames,
             "stride": int(stride), "dataroot": manifest["dataroot"], "version": version,
             "package_version": __version__, "window": window}
    st.assemble(lambda tmp: write_pred_store(tmp, [st.item(i, "chunks") for i in range(len(names))], attrs, backend.grid))
    g = open_pred(out)
    return {"path": str(out), "frames": int(g.attrs["n_frames"]), "scenes": len(names), "K": backend.frames,
            "backend": backend.name, "seconds": time.time() - t0}
