"""The one ray tracer: exact cell traversal (Amanatides & Woo) and obstacle-grid ray tracing.

Contract of `raytrace(obstacles, origin)`:
  - input: a binary obstacle grid (rows, cols) uint8 and the ray origin in continuous cell
    coordinates (row, col); cell (i, j) spans [i, i+1) x [j, j+1).
  - rays leave the origin in all directions, dense enough that every cell is crossed
    (angular step 0.25 / farthest-corner distance in cells).
  - along a ray: cells before the first obstacle are FREE, the run of consecutive obstacle
    cells that forms the first obstacle is OCCUPIED, everything after is UNOBSERVED.
  - where rays disagree on a cell: OCCUPIED > FREE > UNOBSERVED.
  - an obstacle in the origin cell makes that run the first obstacle of every ray.
`raytrace_inputs(inputs, grid)` runs it on binary K-sweep input grids from the radar (GridSpec.origin_cell):
the ray-trace baseline (occnet.eval.baselines.raytrace_baseline) and, its FREE cells, the net's
visibility input channel (`free_corridor`, occnet.learn.inputs) are that one call.
Every other module that walks cells along a line (ISM baselines) uses `segment_cells`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .grid import FREE, OCCUPIED, UNOBSERVED, GridSpec

_BIG = 1e30


@nb.njit(cache=True, inline="always")
def _clip(r0, c0, dr, dc, t1, rows, cols):
    """Liang-Barsky clip of p(t) = p0 + t*d, t in [0, t1], to the box [0,rows]x[0,cols]."""
    t_lo, t_hi = 0.0, t1
    for p, q in ((-dr, r0), (dr, rows - r0), (-dc, c0), (dc, cols - c0)):
        if p == 0.0:
            if q < 0.0:
                return 1.0, 0.0
        else:
            t = q / p
            if p < 0.0:
                if t > t_lo:
                    t_lo = t
            elif t < t_hi:
                t_hi = t
    return t_lo, t_hi


@nb.njit(cache=True)
def segment_cells(r0, c0, dr, dc, t1, rows, cols, out_r, out_c):
    """Cells crossed by p(t) = (r0, c0) + t * (dr, dc) for t in [0, t1], in order from p(0).

    Coordinates are continuous cells; the part outside the grid is skipped. Writes into
    out_r / out_c (int64, long enough: rows + cols + 2) and returns the count.
    """
    t_lo, t_hi = _clip(r0, c0, dr, dc, t1, rows, cols)
    if t_lo > t_hi:
        return 0
    # Start a hair inside the clipped segment so floor() picks the entered cell.
    ts = t_lo + 1e-9 * (1.0 + t_hi - t_lo) if t_lo > 0.0 else 0.0
    pr, pc = r0 + ts * dr, c0 + ts * dc
    i, j = int(math.floor(pr)), int(math.floor(pc))
    i = min(max(i, 0), rows - 1)
    j = min(max(j, 0), cols - 1)
    step_i = 1 if dr > 0 else -1
    step_j = 1 if dc > 0 else -1
    if dr != 0.0:
        t_max_i = ((i + (1 if dr > 0 else 0)) - r0) / dr
        t_delta_i = abs(1.0 / dr)
    else:
        t_max_i, t_delta_i = _BIG, _BIG
    if dc != 0.0:
        t_max_j = ((j + (1 if dc > 0 else 0)) - c0) / dc
        t_delta_j = abs(1.0 / dc)
    else:
        t_max_j, t_delta_j = _BIG, _BIG
    n = 0
    while 0 <= i < rows and 0 <= j < cols and n < out_r.shape[0]:
        out_r[n] = i
        out_c[n] = j
        n += 1
        if t_max_i < t_max_j:
            if t_max_i > t_hi:
                break
            i += step_i
            t_max_i += t_delta_i
        else:
            if t_max_j > t_hi:
                break
            j += step_j
            t_max_j += t_delta_j
    return n


@nb.njit(cache=True)
def ray_set(rows, cols, r0, c0):
    """(n_rays, far) of the rays from (r0, c0) over a rows x cols grid (cells): far the distance to the
    farthest corner, n_rays evenly spaced directions 0.25 cell apart there, so every cell is crossed."""
    far = 0.0
    for cr in (0.0, float(rows)):
        for cc in (0.0, float(cols)):
            far = max(far, math.hypot(cr - r0, cc - c0))
    return int(math.ceil(2.0 * math.pi * far / 0.25)) + 8, far


@nb.njit(cache=True)
def _raytrace(obstacles, r0, c0):
    rows, cols = obstacles.shape
    # priority codes: 0 unobserved < 1 free < 2 occupied
    prio = np.zeros((rows, cols), np.uint8)
    n_rays, far = ray_set(rows, cols, r0, c0)
    buf_r = np.empty(rows + cols + 2, np.int64)
    buf_c = np.empty(rows + cols + 2, np.int64)
    for k in range(n_rays):
        a = 2.0 * math.pi * k / n_rays
        n = segment_cells(r0, c0, math.cos(a), math.sin(a), 2.0 * far + 2.0, rows, cols, buf_r, buf_c)
        state = 0  # 0 before the first obstacle, 1 inside it
        for m in range(n):
            i, j = buf_r[m], buf_c[m]
            if obstacles[i, j] != 0:
                state = 1
                prio[i, j] = 2
            elif state == 1:
                break
            elif prio[i, j] < 1:
                prio[i, j] = 1
    out = np.empty((rows, cols), np.uint8)
    for i in range(rows):
        for j in range(cols):
            p = prio[i, j]
            out[i, j] = OCCUPIED if p == 2 else (FREE if p == 1 else UNOBSERVED)
    return out


def raytrace(obstacles: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """Obstacle grid (rows, cols) -> FREE / OCCUPIED / UNOBSERVED labels (uint8), see module doc."""
    obs = np.ascontiguousarray(obstacles, dtype=np.uint8)
    return _raytrace(obs, float(origin[0]), float(origin[1]))


@nb.njit(cache=True, parallel=True)
def _raytrace_batch(obstacles, r0, c0, out):
    for f in nb.prange(obstacles.shape[0]):
        out[f] = _raytrace(obstacles[f], r0, c0)


def raytrace_batch(obstacles: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """`raytrace` over a stack (N, rows, cols) of obstacle grids, frames in parallel."""
    obs = np.ascontiguousarray(obstacles, dtype=np.uint8)
    out = np.empty(obs.shape, np.uint8)
    _raytrace_batch(obs, float(origin[0]), float(origin[1]), out)
    return out


def raytrace_inputs(inputs: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Binary input grids (n, rows, cols) or one (rows, cols) -> class codes of the same shape (uint8) by
    `raytrace` from the radar origin (GridSpec.origin_cell): free before the first occupied input cell
    along a ray, that run occupied, unobserved after. A stack is traced frames in parallel (raytrace_batch)."""
    inputs = np.ascontiguousarray(inputs, np.uint8)
    if inputs.ndim == 2:
        return raytrace(inputs, grid.origin_cell())
    return raytrace_batch(inputs, grid.origin_cell())


def free_corridor(inputs: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Binary input grids (n, rows, cols) -> uint8 0/1 of the same shape: 1 on the cells `raytrace_inputs`
    calls FREE (a ray from the radar crosses them before its first cluster cell), 0 elsewhere."""
    return (raytrace_inputs(inputs, grid) == FREE).astype(np.uint8)
