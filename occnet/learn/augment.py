"""Transfer augmentations of training frames (synthetic -> real radar): pure array functions.

Each works on a pool of frames: inputs uint8 (n, H, W) binary radar grids (1 = a cluster in the
cell) and labels uint8 (n, H, W) class codes, in the target radar's sensor frame (x forward,
y left, metres; the grid of labelgen.grid.GridSpec, sensor origin x = y = 0). Random numbers
come from the generator passed in; occnet.learn.data.FrameStream gives each augmentation its own,
seeded from (seed, epoch, worker, tag), so turning one on changes no other draw.

- dropout: ARS408 detection probability varies per scene and target, so a real scan misses
  returns the synthetic radar model would have made.
- clutter: real scans carry spurious clusters (multipath, ground and sidelobe returns) at rates
  that differ from the synthetic model's.
- pose jitter: a rigid rotation and shift of the whole frame, input and label together: street
  layouts at headings and offsets the synthetic drives rarely take. It does not model a radar-label
  disagreement (both move alike), and a shift moves the scene, not the sensor, off the grid origin.
"""
from __future__ import annotations

import numpy as np

from labelgen.common.errors import ConfigError
from labelgen.grid import IGNORE, GridSpec

# config.json `augment` keys, in the order they are written; each is present only when its augmentation is on
AUG_KEYS = ("dropout_p", "clutter_rate", "rotate_deg", "shift_m")
# FrameStream's generator tags (the 4th seed word), one per augmentation: fixed, never reused
RNG_TAGS = {"dropout_p": 1, "clutter_rate": 2, "pose": 3}
_BLOCK = 16


def augment_config(dropout: float = 0.0, clutter: float = 0.0, rotate: float = 0.0, shift: float = 0.0) -> dict:
    """Checked augmentation values -> the keys config.json's `augment` gains (only those that are on).

    dropout: probability in [0, 1] that an occupied input cell is cleared; clutter: expected
    spurious clusters per frame (>= 0); rotate: degrees, the jitter angle is uniform in
    [-rotate, rotate] (0 <= rotate <= 180); shift: metres, uniform in [-shift, shift] in x and y (>= 0).
    """
    vals = {"aug_dropout": dropout, "aug_clutter": clutter, "aug_rotate": rotate, "aug_shift": shift}
    for p, v in vals.items():
        if not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ConfigError(f"{p} {v}: expected a finite number", param=p, value=v)
    if not 0.0 <= dropout <= 1.0:
        raise ConfigError(f"aug_dropout {dropout}: expected a probability in [0, 1]", param="aug_dropout", value=dropout)
    if clutter < 0:
        raise ConfigError(f"aug_clutter {clutter}: expected clusters per frame >= 0", param="aug_clutter", value=clutter)
    if not 0.0 <= rotate <= 180.0:
        raise ConfigError(f"aug_rotate {rotate}: expected degrees in [0, 180]", param="aug_rotate", value=rotate)
    if shift < 0:
        raise ConfigError(f"aug_shift {shift}: expected metres >= 0", param="aug_shift", value=shift)
    out = dict(zip(AUG_KEYS, (float(dropout), float(clutter), float(rotate), float(shift))))
    return {k: v for k, v in out.items() if v > 0}


def drop_clusters(x: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """Clear each occupied input cell of x (n, H, W) uint8 with probability p -> a new array.

    A cluster rasterises to one cell, so for K = 1 this drops clusters one by one. For K > 1 a
    cell may hold clusters of several sweeps of one object (inputs/k{K} is the union of K
    sweeps): it is dropped as one, i.e. as if the object went undetected in all of them there.
    Draws one uniform number per cell of the pool (occupied or not), so the draws do not depend
    on the inputs.
    """
    keep = rng.random(x.shape) >= p
    return (x.astype(bool) & keep).astype(x.dtype)


def add_clutter(x: np.ndarray, y: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Set a Poisson(rate) number of uniformly drawn cells per frame of x (n, H, W) to 1 -> a new array.

    The cells are drawn with replacement among the frame's cells whose label in y is not IGNORE:
    the label's IGNORE already is the radar's field of view (labelgen.lidar_gt.fov_mask) and the
    lidar coverage, so clutter lands where the radar sees and the net is scored. A draw on an
    already occupied cell (or twice on one cell) adds nothing, as a second cluster there would.
    """
    out = x.copy()
    n = len(x)
    counts = rng.poisson(rate, n)
    allowed = (y != IGNORE).reshape(n, -1)
    for f in np.flatnonzero(counts):
        cells = np.flatnonzero(allowed[f])
        if cells.size:
            out.reshape(n, -1)[f, cells[rng.integers(0, cells.size, counts[f])]] = 1
    return out


def jitter_pose(x: np.ndarray, y: np.ndarray, grid: GridSpec, angle_deg: np.ndarray, shift_xy: np.ndarray):
    """Rotate frames about the sensor origin by angle_deg (n,) (counter-clockwise, x towards y) and
    then shift them by shift_xy (n, 2) metres (x, y): a point p of a frame moves to R p + t.

    Inputs x and labels y (n, H, W) uint8 move together. Nearest-neighbour resampling: each output
    cell takes the cell holding the back-transformed position R^-1 (c - t) of its centre c (sensor
    frame, metres; GridSpec.cell_centers / to_cells). Cells whose source lies outside the grid
    become 0 in x (no return) and IGNORE in y (not scored). Returns (x, y), new arrays.
    """
    xc, yc = grid.cell_centers()
    c = np.stack([xc.ravel(), yc.ravel()], 1)                       # (H*W, 2) metres
    angle = np.radians(np.asarray(angle_deg, np.float64))
    shift_xy = np.asarray(shift_xy, np.float64)
    xo, yo = np.empty_like(x), np.empty_like(y)
    for s in range(0, len(x), _BLOCK):  # a block of frames at a time: the float temporaries stay ~10 MB
        a = angle[s:s + _BLOCK, None]
        d = c[None] - shift_xy[s:s + _BLOCK, None, :]                # (b, H*W, 2): c - t
        cos, sin = np.cos(a), np.sin(a)
        src = np.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], -1)  # R^-1 (c - t)
        r, col, inside = grid.to_cells(src.reshape(-1, 2))
        b = len(a)
        flat = (np.repeat(np.arange(b), c.shape[0]) * grid.rows + np.where(inside, r, 0)) * grid.cols + np.where(inside, col, 0)
        xo[s:s + b] = np.where(inside, x[s:s + b].reshape(-1)[flat], 0).reshape((b,) + x.shape[1:])
        yo[s:s + b] = np.where(inside, y[s:s + b].reshape(-1)[flat], IGNORE).reshape((b,) + y.shape[1:])
    return xo, yo


def draw_pose(n: int, rotate_deg: float, shift_m: float, rng: np.random.Generator):
    """(angle_deg (n,), shift_xy (n, 2)): uniform in [-rotate_deg, rotate_deg] and [-shift_m, shift_m]
    (an off part is exactly 0, drawn all the same so the other part's draws do not depend on it)."""
    angle = rng.uniform(-1.0, 1.0, n) * rotate_deg
    shift = rng.uniform(-1.0, 1.0, (n, 2)) * shift_m
    return angle, shift


def apply(x: np.ndarray, y: np.ndarray, aug: dict, grid: GridSpec, rngs: dict):
    """The augmentations that `aug` (config.json's `augment`) turns on, in the order pose jitter,
    dropout, clutter (clutter after dropout so its rate is what lands; after the pose so it lands in
    the moved field of view) -> (x, y). rngs: RNG_TAGS key -> generator."""
    if aug.get("rotate_deg", 0) > 0 or aug.get("shift_m", 0) > 0:
        x, y = jitter_pose(x, y, grid, *draw_pose(len(x), aug.get("rotate_deg", 0.0), aug.get("shift_m", 0.0), rngs["pose"]))
    if aug.get("dropout_p", 0) > 0:
        x = drop_clusters(x, aug["dropout_p"], rngs["dropout_p"])
    if aug.get("clutter_rate", 0) > 0:
        x = add_clutter(x, y, aug["clutter_rate"], rngs["clutter_rate"])
    return x, y
