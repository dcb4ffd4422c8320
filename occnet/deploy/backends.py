"""Inference backends of `occ predict`: one interface (`Backend.probs`, binary input grids -> class
probabilities) over a torch checkpoint and an ONNX model run by onnxruntime. torch is imported only
inside TorchBackend, so `predict --onnx` runs without torch. A backend also says which input its
net was trained on (`input_cfg`: K, grid, the training store's radar input) and which input channels
it takes (`inputs`, occnet.learn.inputs): `probs` makes them from the binary grids it is given, so
every caller hands it the streaming window's radar grid alone.
"""
from __future__ import annotations

import abc
import json
from pathlib import Path

import numpy as np

from labelgen.config import SWEEP_MODES, BuildConfig
from labelgen.common.hashing import sha256_file
from labelgen.common.errors import ConfigError, StoreError
from labelgen.grid import CLASS_NAMES, GridSpec
from labelgen.radar_input import RadarParams
from occnet.learn.inputs import channel_count, net_inputs, stack_inputs

ONNX_FORMAT = "occ-onnx-1"      # metadata_props key occ_format of an exported model


def input_config(net_cfg: dict) -> BuildConfig:
    """The BuildConfig that makes a net's input: its K and grid, and the training store's radar input
    (dynamic filter, input radars, sweeps). A net config without the store's build record gets the
    build defaults, which is what `occ build-dataset` without input flags uses."""
    b = net_cfg.get("build") or (net_cfg.get("store_identity") or {}).get("build") or {}
    try:
        k = int(net_cfg["frames"])
        grid = GridSpec.from_dict(net_cfg["grid"])
    except (KeyError, TypeError, ValueError) as e:
        raise StoreError(f"checkpoint config has no usable frames/grid ({type(e).__name__}: {e})") from None
    r = b.get("radar") or {}
    radar = RadarParams(**{**RadarParams().to_dict(), **r,
                           "invalid_states": tuple(r.get("invalid_states", RadarParams().invalid_states)),
                           "ambig_states": tuple(r.get("ambig_states", RadarParams().ambig_states))})
    return BuildConfig(frames=(k,), input_radars=b.get("input_radars", "self"), sweeps=b.get("sweeps", "all"),
                       radar=radar, grid=grid)


def _training_store_build(store) -> dict | None:
    """The build record of the store a checkpoint was trained on, if that store is still there
    (checkpoints written before train recorded it)."""
    try:
        from labelgen.store import open_store
        return open_store(store).attrs.asdict().get("build") if store else None
    except Exception:
        return None


class Backend(abc.ABC):
    """A net that maps binary input grids (B, H, W) uint8 to class probabilities (B, 3, H, W) float32."""

    name = "?"
    frames: int
    grid: GridSpec
    inputs: str       # occnet.learn.inputs: the channels the net takes, made by probs from the radar grids
    net_cfg: dict
    identity: dict

    @property
    def input_cfg(self) -> BuildConfig:
        return input_config(self.net_cfg)

    @abc.abstractmethod
    def probs(self, x: np.ndarray) -> np.ndarray:
        """(B, H, W) uint8 binary radar grids -> (B, 3, H, W) float32 class probabilities (the net's other
        input channels, if it takes any, made from them: occnet.learn.inputs.stack_inputs)."""


class TorchBackend(Backend):
    """A checkpoint written by occnet.learn.train (best.pt / last.pt), evaluated in torch eager mode."""

    name = "torch"

    def __init__(self, checkpoint, device: str = "auto", threads: int | None = None, calibration=None):
        import torch  # only here: the onnx path must not import torch
        from occnet.learn.model import load_model
        from occnet.learn.objective import resolve_device
        device = resolve_device(device)  # a bad --device in one line, before anything is read
        from occnet.learn.checkpoint import folder_given
        path = Path(checkpoint)
        if line := folder_given(path):
            raise StoreError(line)
        if not path.is_file():
            raise StoreError(f"{path}: checkpoint not found (train one with occ train)")
        if threads:
            torch.set_num_threads(int(threads))
        try:
            model, cfg = load_model(path)
        except StoreError:  # not loadable, or weights that do not match their digest: its own line
            raise
        except Exception as e:  # a truncated file, another pickle, a state dict of another net
            raise StoreError(f"{path}: not an occ checkpoint ({type(e).__name__}: {str(e)[:120]})") from None
        n_in = channel_count(cfg["inputs"])  # load_model checked the name against the net's depth
        if model.in_channels != int(cfg.get("in_channels", 1)) or model.n_classes != len(CLASS_NAMES):
            raise StoreError(f"{path}: net has {model.in_channels} input / {model.n_classes} output channels, "
                             f"expected {n_in} / {len(CLASS_NAMES)}")
        if not (cfg.get("store_identity") or {}).get("build") and cfg.get("build") is None:
            cfg = dict(cfg, build=_training_store_build(cfg.get("store")))
        if calibration is not None:  # an explicit calibration.json, fit for exactly these weights
            from occnet.learn.checkpoint import load_calibration_file
            from occnet.learn.checkpoint import load_checkpoint
            cfg = dict(cfg, calibration=load_calibration_file(calibration, load_checkpoint(path).get("digest")))
        # softmax(logits / T): occ calibrate's temperature (1: an uncalibrated net)
        self.temperature = float((cfg.get("calibration") or {}).get("temperature", 1.0))
        self.torch = torch
        self.device = device
        self.model = model.to(self.device).eval()
        self.net_cfg = cfg
        self.frames = int(cfg["frames"])
        self.grid = GridSpec.from_dict(cfg["grid"])
        self.inputs = cfg["inputs"]
        self.identity = {"backend": "torch", "path": str(path.resolve()), "sha256": sha256_file(path),
                         "frames": self.frames, "grid": self.grid.to_dict(), "inputs": self.inputs, "model": cfg["model"],
                         "store_identity": cfg.get("store_identity"), "calibration": calibration_identity(cfg)}

    def probs(self, x: np.ndarray) -> np.ndarray:
        t = self.torch
        with t.no_grad():
            xb = t.from_numpy(stack_inputs(x, self.inputs, self.grid)).to(self.device).float()
            z = self.model(xb)
            if self.temperature != 1.0:
                z = z / self.temperature
            return t.softmax(z, 1).cpu().numpy().astype(np.float32, copy=False)


# Chosen by measurement on one core (bench/predict.py --options, best of 3 interleaved rounds): ORT_ENABLE_ALL
# ~2-3x BASIC / EXTENDED for float32; 4 frames per session.run the fastest for float32 and int8 (1..64 within 15 %).
ORT_BATCH = 4


def session_options(threads: int | None = None, level: str = "all"):
    """onnxruntime SessionOptions of occ's CPU inference: graph optimisation `level` (basic | extended |
    all), `threads` intra-op threads (None: onnxruntime's default, one per core), one inter-op thread
    and sequential execution (a U-Net is a chain: parallel branches gain nothing)."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.graph_optimization_level = {"basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                                   "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                                   "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[level]
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.inter_op_num_threads = 1
    if threads:
        so.intra_op_num_threads = int(threads)
    so.log_severity_level = 3
    return so


class OnnxBackend(Backend):
    """A model written by `occ export`, run by onnxruntime (CPU)."""

    name = "onnx"

    def __init__(self, path, threads: int | None = None, batch: int | None = None):
        import onnxruntime as ort
        path = Path(path)
        if not path.is_file():
            raise StoreError(f"{path}: ONNX model not found (write one with occ export)")
        so = session_options(threads)
        self.batch = int(batch or ORT_BATCH)
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own types for a file that is not a model
            raise StoreError(f"{path}: not an ONNX model ({type(e).__name__}: {str(e).splitlines()[0][:120]})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("occ_format") != ONNX_FORMAT:
            raise StoreError(f"{path}: ONNX model without occ metadata (occ_format {meta.get('occ_format')!r}, "
                             f"expected {ONNX_FORMAT!r}); export it with occ export")
        try:  # metadata is JSON text: data, whatever it holds
            self.net_cfg = json.loads(meta["occ_config"])
            self.frames = int(self.net_cfg["frames"])
            self.grid = GridSpec.from_dict(self.net_cfg["grid"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise StoreError(f"{path}: ONNX metadata occ_config is not an occ net config ({type(e).__name__}: "
                             f"{str(e)[:120]}); export it with occ export") from None
        self.inputs = net_inputs(self.net_cfg, path)  # an unknown name or another depth: one line
        graph_in = self.session.get_inputs()[0]
        self.input_name = graph_in.name
        if len(graph_in.shape) != 4 or graph_in.shape[1] != channel_count(self.inputs):
            raise StoreError(f"{path}: the graph takes input {graph_in.shape}, but its occ_config says inputs "
                             f"{self.inputs!r} ({channel_count(self.inputs)} channels); export it again with occ export")
        self.identity = {"backend": "onnx", "path": str(path.resolve()), "sha256": sha256_file(path),
                         "frames": self.frames, "grid": self.grid.to_dict(), "inputs": self.inputs,
                         "model": self.net_cfg.get("model"),
                         "checkpoint_sha256": meta.get("occ_checkpoint_sha256"),
                         "quantize": meta.get("occ_quantize", "none"),
                         "store_identity": self.net_cfg.get("store_identity"),
                         "calibration": calibration_identity(self.net_cfg)}
        # the temperature is inside the graph (occ export); the metadata must say the same one
        t_meta = meta.get("occ_temperature")
        self.temperature = float(t_meta) if t_meta is not None else 1.0
        t_cfg = float((self.net_cfg.get("calibration") or {}).get("temperature", 1.0))
        if abs(t_cfg - self.temperature) > 1e-9:
            raise StoreError(f"{path}: calibration does not match its model (metadata occ_temperature "
                             f"{self.temperature} but occ_config's {t_cfg}); export it again with occ export")

    def probs(self, x: np.ndarray) -> np.ndarray:
        xb = stack_inputs(x, self.inputs, self.grid).astype(np.float32)
        if len(xb) <= self.batch:
            return self.session.run(None, {self.input_name: xb})[0]
        # the session's own batch, whatever the caller's: small batches keep activations in cache
        return np.concatenate([self.session.run(None, {self.input_name: xb[s:s + self.batch]})[0]
                               for s in range(0, len(xb), self.batch)])


def calibration_identity(cfg: dict) -> dict | None:
    """What a prediction store records of the net's calibration: its temperature and where it was fit."""
    c = cfg.get("calibration")
    return None if not c else {k: c[k] for k in ("temperature", "fit_split", "store", "checkpoint_digest") if k in c}


def load_backend(checkpoint=None, onnx=None, device: str = "auto", threads: int | None = None,
                 calibration=None) -> Backend:
    if (checkpoint is None) == (onnx is None):
        raise ConfigError("--checkpoint or --onnx: expected exactly one of a checkpoint or an ONNX model", param="checkpoint")
    if calibration is not None and onnx is not None:
        raise ConfigError("--calibration: an ONNX model carries its own temperature (occ export); pass a checkpoint",
                          param="calibration", value=str(calibration))
    return OnnxBackend(onnx, threads) if onnx is not None else TorchBackend(checkpoint, device, threads, calibration)


# A window whose duration (K x the sweep period) differs from the training windows' by more than this
# factor is a regime the net never saw (make real's keyframes: 20 keyframes = 10 s vs 20 sweeps = 1.5 s).


def with_sweeps(backend: Backend, sweeps: str | None) -> Backend:
    """The backend with its input made from all sweeps or keyframes only (None: as its training store)."""
    if sweeps is None:
        return backend
    if sweeps not in SWEEP_MODES:
        raise ConfigError(f"sweeps {sweeps!r}: expected {' or '.join(SWEEP_MODES)}", param="sweeps", value=sweeps)
    b = backend.net_cfg.get("build") or (backend.net_cfg.get("store_identity") or {}).get("build") or {}
    # the sweeps mode the net was trained on stays known: check_window compares against it
    backend.net_cfg = {**backend.net_cfg, "build": {**b, "sweeps": sweeps},
                       "trained_sweeps": backend.net_cfg.get("trained_sweeps", b.get("sweeps", "all"))}
    return backend
