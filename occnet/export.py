"""`occ export`: a checkpoint -> ONNX (opset 17, dynamic batch axis), verified with onnxruntime.

The exported graph takes the binary input grid as float32 (B, 1, H, W) and returns the class
probabilities (B, 3, H, W) (softmax inside the graph), so a deployment needs no post-processing
beyond argmax. The net's configuration (K, grid, the training store's input build record, the
calibration) rides in the model's metadata_props, which is all `occ predict --onnx` reads; a
calibrated checkpoint's temperature T (`occ calibrate`) is inside the graph (softmax(logits / T))
and in metadata `occ_temperature`.

Verification: torch eager vs onnxruntime on the test split of a store (the training store by
default), max abs probability difference; a model over the tolerance is not written.
"""
from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np

from labelgen.common.atomic import temp_path, write_bytes
from labelgen.common.errors import ConfigError, StoreError
from labelgen.grid import GridSpec
from occnet.predict import ONNX_FORMAT, OnnxBackend, TorchBackend

OPSET = 17
TOLERANCE = 1e-4  # max abs probability difference torch vs onnxruntime


def verification_inputs(store, frames: int, grid: GridSpec, split: str = "test", max_frames: int = 512) -> np.ndarray:
    """Up to max_frames input grids inputs/k{frames} of a store's split (all frames if it has no such split)."""
    from labelgen.store import open_store
    g = open_store(store)
    a = g.attrs.asdict()
    if GridSpec.from_dict(a["grid"]) != grid:
        raise ConfigError(f"store {store}: grid {a['grid']} differs from the checkpoint's {grid.to_dict()}",
                          param="store", value=str(store))
    if frames not in a.get("frames", []):
        raise ConfigError(f"store {store}: no inputs/k{frames} for the checkpoint's K={frames} "
                          f"(the store has K in {a.get('frames')})", param="store", value=str(store))
    sp = g["frames/split"][:]
    idx = np.flatnonzero(sp == 2)
    if idx.size == 0:
        idx = np.arange(len(sp))
    idx = idx[:max_frames]
    from occnet.data import read_frames
    return read_frames(g, f"inputs/k{frames}", idx)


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
        torch.onnx.export(Probs(tb.model).eval(), (torch.zeros(2, 1, *tb.grid.shape),), buf, dynamo=False,
                          opset_version=OPSET, input_names=["input"], output_names=["probs"],
                          dynamic_axes={"input": {0: "batch"}, "probs": {0: "batch"}})
    m = onnx.load_from_string(buf.getvalue())
    cfg = {k: tb.net_cfg.get(k) for k in ("frames", "grid", "model", "in_channels", "class_names", "store",
                                          "store_identity", "build", "calibration")}
    meta = {"occ_format": ONNX_FORMAT, "occ_config": json.dumps(cfg, default=str),
            "occ_checkpoint_sha256": tb.identity["sha256"], "occ_temperature": repr(float(tb.temperature))}
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    return m.SerializeToString()


def export_onnx(checkpoint, out, store=None, overwrite: bool = False, max_frames: int = 512, batch_size: int = 32) -> dict:
    """Export `checkpoint` to `out` and verify it; returns {path, max_abs_diff, n_frames, opset}."""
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
    try:
        tmp.write_bytes(blob)
        ob = OnnxBackend(tmp)
        diff = 0.0
        for s in range(0, len(x), batch_size):
            diff = max(diff, float(np.abs(ob.probs(x[s:s + batch_size]) - tb.probs(x[s:s + batch_size])).max()))
        if diff > TOLERANCE:
            raise StoreError(f"{out}: onnxruntime differs from torch by {diff:.3g} in probability on {len(x)} frames "
                             f"of {store}, over the tolerance {TOLERANCE}; not written")
        write_bytes(out, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return {"path": str(out), "max_abs_diff": diff, "n_frames": int(len(x)), "store": str(store), "opset": OPSET,
            "tolerance": TOLERANCE}
