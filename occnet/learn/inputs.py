"""The net's input channels: which a net takes (`inputs`) and how they are made from the store's binary
radar grid, the same way in train, eval, calibrate, export and predict.

`inputs` (occ train --inputs, TrainConfig / config.json / checkpoint `inputs`, ONNX occ_config):
  - "radar": the binary K-sweep radar grid inputs/k{K} alone (1 channel). A checkpoint without the
    key was trained on it.
  - "radar+visibility": that grid, then its ray-traced free corridor (2 channels): 1 on the cells a ray
    from the radar crosses before its first cluster cell, 0 elsewhere (labelgen.raytrace.free_corridor:
    the FREE cells of the ray-trace baseline's own call, raytrace_inputs).
The corridor is a function of the radar grid alone, so it is computed on the fly from `inputs/k{K}` (or
from the streaming window's grid in occ predict), never stored: it is cheap beside a training step
(`python -m bench.train --inputs radar+visibility` prints the loader's rate against training's), any
store has it, and an augmented training frame (flip, dropout, clutter, rotation, shift) gets the
corridor of its augmented clusters.
Arrays: (B, H, W) uint8 grids in, (B, C, H, W) uint8 out, channel 0 the radar grid. No torch here:
`occ predict --onnx` runs without it.
"""
from __future__ import annotations

import numpy as np

from labelgen.common.errors import ConfigError, StoreError
from labelgen.grid import GridSpec
from labelgen.raytrace import free_corridor

INPUTS = {"radar": ("radar",), "radar+visibility": ("radar", "visibility")}  # name -> its channels, in order
DEFAULT_INPUTS = "radar"


def check_inputs(inputs) -> str:
    """The `inputs` option, checked: ConfigError (one line) when it is not a name of INPUTS."""
    if inputs not in INPUTS:
        raise ConfigError(f"inputs {inputs!r}: expected {' or '.join(INPUTS)}", param="inputs", value=inputs)
    return inputs


def channel_count(inputs: str) -> int:
    """Input channels of the net that takes `inputs` (the UNet's in_channels)."""
    return len(INPUTS[check_inputs(inputs)])


def net_inputs(cfg: dict, where) -> str:
    """The inputs a net config (checkpoint, config.json, ONNX occ_config) takes: its `inputs`, "radar" when it
    has none (written before the key). StoreError (one line naming `where`) when the name is not one this
    code makes, or the net's input channels are not that name's."""
    inputs = cfg.get("inputs", DEFAULT_INPUTS)
    if inputs not in INPUTS:
        raise StoreError(f"{where}: the net takes inputs {inputs!r}, which this occ cannot make (it makes "
                         f"{' or '.join(INPUTS)}); use a checkpoint of those inputs")
    want = len(INPUTS[inputs])
    have = (cfg.get("model") or {}).get("in_channels", cfg.get("in_channels", 1))
    if have != want:
        raise StoreError(f"{where}: the net has {have} input channels but says it takes inputs {inputs!r} "
                         f"({want} channels); not a net occ train wrote")
    return inputs


def stack_inputs(x: np.ndarray, inputs: str, grid: GridSpec | None) -> np.ndarray:
    """(B, H, W) binary radar grids -> (B, C, H, W) uint8 net input of `inputs` (see the module doc); grid
    (the grids' GridSpec: where the radar sits) is read only for channels beyond the radar grid."""
    x = np.ascontiguousarray(x, np.uint8)
    names = INPUTS[check_inputs(inputs)]
    if names == ("radar",):
        return x[:, None]
    out = np.empty((x.shape[0], len(names)) + x.shape[1:], np.uint8)
    out[:, 0] = x
    if len(x):
        out[:, 1] = free_corridor(x, grid)
    return out
