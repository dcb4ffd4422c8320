"""`occ export`: a checkpoint -> ONNX (opset 17, dynamic batch axis), verified with onnxruntime.

The exported graph takes the net's input channels as float32 (B, C, H, W) (C = 1, the binary input
grid, or 2 for a net of inputs "radar+visibility": the grid and its ray-traced free corridor, which
the caller makes with occnet.learn.inputs.stack_inputs, as OnnxBackend.probs does; occ_config's
`inputs` says which) and returns the class probabilities (B, 3, H, W) (softmax inside the graph), so a deployment needs no post-processing
beyond argmax. The net's configuration (K, grid, the training store's input build record, the
calibration) rides in the model's metadata_props, which is all `occ predict --onnx` reads; a
calibrated checkpoint's temperature T (`occ calibrate`) is inside the graph (softmax(logits / T))
and in metadata `occ_temperature`.

Verification: torch eager vs onnxruntime on the test split of a store (the training store by
default), max abs probability difference; a model over the tolerance is not written.

`quantize="int8"`: static int8 quantisation by onnxruntime.quantization (QDQ, per-channel int8
weights, uint8 activations, MinMax ranges calibrated on up to CALIB_FRAMES frames of the store's
train split, never its test split). An int8 model is not torch-exact, so instead of the tolerance
the export reports the test-split mIoU of the float32 and the int8 model (`onnx_miou`) and their
difference; the model is written either way and carries metadata occ_quantize = int8.
"""
from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np

from labelgen.common.atomic import temp_path, write_bytes
from labelgen.common.errors import ConfigError, StoreError, check_int
from labelgen.grid import GridSpec
from occnet.deploy.backends import ONNX_FORMAT, ORT_BATCH, OnnxBackend, TorchBackend
from occnet.learn.inputs import channel_count, net_inputs, stack_inputs

OPSET = 17
TOLERANCE = 1e-4  # max abs probability difference torch vs onnxruntime
QUANTIZE = ("none", "int8")
CALIB_FRAMES = 256  # train frames for the int8 activation ranges


def verification_inputs(store, frames: int, grid: GridSpec, split: str = "test", max_frames: int | None = 512,
                        labels: bool = False, fallback: bool = True):
    """Up to max_frames (None: all) input grids inputs/k{frames} of a store's split (all frames if it has no
    such split and `fallback`, else none); with labels, (inputs, labels)."""
    from labelgen.store import open_store
    g = open_store(store)
    a = g.attrs.asdict()
    if GridSpec.from_dict(a["grid"]) != grid:
        raise ConfigError(f"store {store}: grid {a['grid']} differs from the checkpoint's {grid.to_dict()}",
                          param="store", value=str(store))
    if frames not in a.get("frames", []):
        raise ConfigError(f"store {store}: no inputs/k{frames} for the checkpoint's K={frames} "
                          f"(the store has K in {a.get('frames')})", param="store", value=str(store))
    from occnet.learn.data import split_indices
    idx = split_indices(g, split)
    if idx.size == 0 and fallback:
        idx = np.arange(g["frames/split"].shape[0])
    idx = idx[:max_frames]
    from occnet.learn.data import read_frames
    x = read_frames(g, f"inputs/k{frames}", idx)
    return (x, read_frames(g, "labels", idx)) if labels else x


def onnx_bytes(tb: TorchBackend) -> bytes:
    """The serialised ONNX model of a loaded checkpoint: probabilities out, occ metadata in metadata_props."""
    import onnx
    import torch

    class Probs(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            z = self.net(x)
            if tb.temperature != 1.0:  # occ calibrate's temperature scaling, inside the graph
                z = z / tb.temperature
            return torch.softmax(z, 1)

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(Probs(tb.model).eval(), (torch.zeros(2, channel_count(tb.inputs), *tb.grid.shape),), buf, dynamo=False,
                          opset_version=OPSET, input_names=["input"], output_names=["probs"],
                          dynamic_axes={"input": {0: "batch"}, "probs": {0: "batch"}})
    m = onnx.load_from_string(buf.getvalue())
    cfg = {k: tb.net_cfg.get(k) for k in ("frames", "grid", "model", "in_channels", "inputs", "class_names", "store",
                                          "store_identity", "build", "calibration")}
    meta = {"occ_format": ONNX_FORMAT, "occ_config": json.dumps(cfg, default=str),
            "occ_checkpoint_sha256": tb.identity["sha256"], "occ_temperature": repr(float(tb.temperature))}
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    return m.SerializeToString()


QUANT_FORMATS = ("qdq", "qoperator")
CALIBRATION_METHODS = ("minmax", "entropy", "percentile")


def quantize_int8(blob: bytes, calibration: np.ndarray, batch_size: int = 8, quant_format: str = "qdq",
                  per_channel: bool = False, calibration_method: str = "minmax") -> bytes:
    """A float32 occ ONNX model -> its static int8 model, activation ranges from `calibration`
    (B, H, W) uint8 input grids (the net's other channels made from them, as its occ_config's inputs
    say); the occ metadata is kept, occ_quantize = int8 added.
    quant_format: qdq (QuantizeLinear/DequantizeLinear pairs around float ops, fused by onnxruntime) |
    qoperator (QLinearConv etc.); per_channel: one weight scale per output channel (else per tensor, the
    default: nearer float32 on each net measured, bench/int8.py: make all's K = 20 net +0.0035 vs +0.0036 test
    mIoU and scene-0916 -0.0013 vs -0.0039, a 10-scene world's +0.0007 vs +0.0051);
    calibration_method: minmax | entropy | percentile (99.999 %, onnxruntime's default) activation ranges."""
    import tempfile
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process
    if quant_format not in QUANT_FORMATS:
        raise ConfigError(f"quant_format {quant_format!r}: expected one of {', '.join(QUANT_FORMATS)}",
                          param="quant_format", value=quant_format)
    if calibration_method not in CALIBRATION_METHODS:
        raise ConfigError(f"calibration_method {calibration_method!r}: expected one of {', '.join(CALIBRATION_METHODS)}",
                          param="calibration_method", value=calibration_method)
    fmt = QuantFormat.QDQ if quant_format == "qdq" else QuantFormat.QOperator
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[calibration_method]

    # a graph without occ metadata takes the radar grid alone, as every model before `inputs`
    occ_cfg = json.loads({p.key: p.value for p in onnx.load_from_string(blob).metadata_props}.get("occ_config", "{}"))
    inputs = net_inputs(occ_cfg, "the model to quantize")
    net_in = stack_inputs(calibration, inputs, GridSpec.from_dict(occ_cfg["grid"]) if inputs != "radar" else None)

    class Reader(CalibrationDataReader):
        def __init__(self):
            x = net_in.astype(np.float32)
            self.it = iter({"input": x[s:s + batch_size]} for s in range(0, len(x), batch_size))

        def get_next(self):
            return next(self.it, None)

    with tempfile.TemporaryDirectory(prefix="occ-quant-") as d:
        src, pre, dst = Path(d) / "f32.onnx", Path(d) / "pre.onnx", Path(d) / "int8.onnx"
        src.write_bytes(blob)
        # symbolic shape inference cannot follow the U-Net's pad/crop; ONNX shape inference suffices
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), Reader(), quant_format=fmt, per_channel=per_channel,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=method)
        m = onnx.load(str(dst))
    meta = {p.key: p.value for p in onnx.load_from_string(blob).metadata_props}
    del m.metadata_props[:]
    for k, v in {**meta, "occ_quantize": "int8"}.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    return m.SerializeToString()


def onnx_miou(model, x: np.ndarray, labels: np.ndarray, batch_size: int = ORT_BATCH) -> float:
    """Test mIoU (occnet.learn.metrics, IGNORE never counted) of an OnnxBackend (or its path) on input grids
    x (B, H, W) against labels (B, H, W): argmax of the probabilities, summed confusion."""
    from occnet.learn import metrics
    ob = model if isinstance(model, OnnxBackend) else OnnxBackend(model)
    cm = np.zeros((3, 3), np.int64)
    for s in range(0, len(x), batch_size):
        cm += metrics.confusion(ob.probs(x[s:s + batch_size]).argmax(1).astype(np.uint8), labels[s:s + batch_size])
    return metrics.miou(cm)


def check_backend(backend, batches: list, ref: list, xt=None, lt=None) -> tuple[float, float | None]:
    """One pass of an OnnxBackend -> (the largest |probability - torch's ref| over the verification frames
    `batches`, its test mIoU on input grids xt against labels lt, or None without them). The verification
    frames are the test split's first ones (verification_inputs), so with xt one pass over the test split
    scores both: its batches are those of `batches` (of the same size, from frame 0), then the rest."""
    from occnet.learn import metrics
    diff = 0.0
    if xt is None:
        for b, r in zip(batches, ref):
            diff = max(diff, float(np.abs(backend.probs(b) - r).max()))
        return diff, None
    size = len(batches[0]) if batches else ORT_BATCH
    cm = np.zeros((3, 3), np.int64)
    for k, s in enumerate(range(0, len(xt), size)):
        p = backend.probs(xt[s:s + size])
        if k < len(ref):
            n = len(ref[k])
            if not np.array_equal(xt[s:s + n], batches[k]):
                raise RuntimeError("the verification frames are not the test split's first frames")
            diff = max(diff, float(np.abs(p[:n] - ref[k]).max()))
        cm += metrics.confusion(p.argmax(1).astype(np.uint8), lt[s:s + size])
    return diff, metrics.miou(cm)


def export_onnx(checkpoint, out, store=None, overwrite: bool = False, max_frames: int = 512, batch_size: int = 32,
                quantize: str = "none") -> dict:
    """Export `checkpoint` to `out` and verify it; returns {path, max_abs_diff, n_frames, opset}, and with
    quantize int8 also {miou_float32, miou_int8, miou_change, miou_frames} on the store's whole test split."""
    if quantize not in QUANTIZE:
        raise ConfigError(f"quantize {quantize!r}: expected one of {', '.join(QUANTIZE)}", param="quantize",
                          value=quantize)
    check_int("max_frames", max_frames, note=" (the frames the export is verified on)")
    out = Path(out)
    if out.exists() and not overwrite:
        raise StoreError(f"{out}: already exists; pass --overwrite to replace it")
    tb = TorchBackend(checkpoint, device="cpu")
    store = Path(store) if store else (Path(tb.net_cfg["store"]) if tb.net_cfg.get("store") else None)
    if store is None or not store.exists():
        raise ConfigError(f"store {store}: the store to verify on does not exist (pass the store)", param="store",
                          value=str(store))
    x = verification_inputs(store, tb.frames, tb.grid, max_frames=max_frames)

    blob = onnx_bytes(tb)
    out.parent.mkdir(parents=True, exist_ok=True)  # a writer's --out may name folders not made yet
    tmp = temp_path(out)
    extra = {}
    try:
        tmp.write_bytes(blob)
        ob = OnnxBackend(tmp)
        batches = [x[s:s + batch_size] for s in range(0, len(x), batch_size)]
        ref = [tb.probs(b) for b in batches]  # torch's, kept for the int8 check
        xt = lt = None
        if quantize == "int8":
            xt, lt = verification_inputs(store, tb.frames, tb.grid, max_frames=None, labels=True, fallback=False)
            if len(xt) == 0:  # the mIoU change is a test-split score, never one of the frames it calibrated on
                raise ConfigError(f"store {store}: no test frames to score the int8 net on (pass a store with a test "
                                  f"split, or --quantize none for float32)", param="store",
                                  value=str(store))
        diff, m32 = check_backend(ob, batches, ref, xt, lt)
        if diff > TOLERANCE:
            raise StoreError(f"{out}: onnxruntime differs from torch by {diff:.3g} in probability on {len(x)} frames "
                             f"of {store}, over the tolerance {TOLERANCE}; not written")
        if quantize == "int8":
            calib = verification_inputs(store, tb.frames, tb.grid, split="train", max_frames=CALIB_FRAMES, fallback=False)
            if len(calib) == 0:  # never the test split: the mIoU it reports would be calibrated on itself
                calib = verification_inputs(store, tb.frames, tb.grid, split="val", max_frames=CALIB_FRAMES, fallback=False)
            if len(calib) == 0:
                raise ConfigError(f"store {store}: no train or val frames to calibrate int8 on (pass the training store, "
                                  f"or --quantize none for float32)",
                                  param="store", value=str(store))
            tmp.write_bytes(quantize_int8(blob, calib))
            diff, m8 = check_backend(OnnxBackend(tmp), batches, ref, xt, lt)
            extra = {"quantize": "int8", "calibration_frames": int(len(calib)), "miou_float32": m32, "miou_int8": m8,
                     "miou_change": m8 - m32, "miou_frames": int(len(xt))}
        write_bytes(out, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return {"path": str(out), "max_abs_diff": diff, "n_frames": int(len(x)), "store": str(store), "opset": OPSET,
            "tolerance": TOLERANCE, "quantize": quantize, **extra}
