"""Radar network input: filter the clusters of a window of sweeps, warp them into the target
frame by ego motion, and rasterise them to binary grids.

Warp of a point seen by sweep s into target sweep t (all 4x4, metres):
sensor_s -> ego_s -> global -> ego_t -> sensor_t, i.e. inv(sensor_to_global_t) @ sensor_to_global_s.
Velocities are rotated by the rotation part only (the devkit's multisweep helper does not).

Two implementations of one window, byte-equal on any machine (tests/test_stream_window.py):
- `window_points` + `input_grids`: the per-window reference; each window filters and warps all its
  sweeps again, so a sweep in 20 windows is filtered 20 times.
- the streaming window (labelgen.window's `SweepBuffer` + `stream_window_points` + `rasterize_window`):
  per radar a ring buffer of its last sweeps, each filtered once (float64 points and its pose cached), then
  one numba pass rasterising all K.
Both warp with one kernel, `_warp_window`: a 4x4 composed per (target, sweep) pair and applied to the
sweep's points, each product a fused multiply-add chain with a fixed order, so the two paths agree
bit for bit whatever BLAS numpy uses. `warp_sweep` states the same arithmetic in numpy; it agrees to
1 float32 ulp (bit for bit where numpy's BLAS forms the products in that order, as OpenBLAS's dgemm on
an FMA core does).
  The points are not stored in the global frame: float32(inv(T_t) @ T_s @ p) through a global
  intermediate would round differently from the composed matrix, so the float64 4x4 product
  inv(sensor_to_global_t) @ sensor_to_global_s is formed per (target, sweep) pair.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .grid import DEFAULT_GRID, GridSpec
from .common.errors import ConfigError
from .geometry import invert_transform
from .nuscenes_io import RADAR_COL, Sweep

if TYPE_CHECKING:  # the streaming window's filtered sweep (labelgen.window)
    from .window import FilteredSweep

DYNAMIC_FILTERS = ("velocity", "dynprop", "both", "none")
# ARS408 dyn_prop codes that describe a stationary target: 1 stationary, 3 stationary candidate,
# 5 crossing stationary, 7 stopped.
STATIC_DYNPROP = (1, 3, 5, 7)


@dataclass(frozen=True)
class RadarParams:
    """Cluster filters. Speeds in m/s (ego-motion compensated, sensor frame)."""

    dynamic_filter: str = "velocity"
    # ARS408 velocity accuracy is ~0.1 m/s, so 1 m/s keeps the clutter of static objects
    # (compensation errors at yaw are a few tenths of m/s) while dropping walking pedestrians (~1.4 m/s).
    max_speed: float = 1.0
    invalid_states: tuple = (0,)   # devkit default: only valid clusters
    ambig_states: tuple = (3,)     # devkit default: unambiguous clusters

    def __post_init__(self):
        if self.dynamic_filter not in DYNAMIC_FILTERS:
            raise ConfigError(f"dynamic_filter {self.dynamic_filter!r}: expected one of {', '.join(DYNAMIC_FILTERS)}",
                              param="dynamic_filter", value=self.dynamic_filter)
        if isinstance(self.max_speed, bool) or not isinstance(self.max_speed, (int, float)) or \
                not math.isfinite(self.max_speed) or self.max_speed < 0:
            raise ConfigError(f"max_speed {self.max_speed!r}: expected a speed >= 0 in m/s", param="max_speed",
                              value=self.max_speed)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["invalid_states"] = list(self.invalid_states)
        d["ambig_states"] = list(self.ambig_states)
        return d


def keep_mask(points: np.ndarray, params: RadarParams) -> np.ndarray:
    """(N, 18) radar clusters -> True where a cluster passes quality and dynamic filters."""
    c = RADAR_COL
    speed = np.hypot(points[:, c["vx_comp"]], points[:, c["vy_comp"]])
    f = params.dynamic_filter
    # the comparisons numpy makes (np.isin: the column against the states as float64; speed against the
    # limit in the points' dtype), in one numba pass
    return _keep(points, np.asarray(params.invalid_states, np.float64), np.asarray(params.ambig_states, np.float64),
                 speed, speed.dtype.type(params.max_speed), f in ("velocity", "both"), f in ("dynprop", "both"),
                 _STATIC_DYNPROP, c["invalid_state"], c["ambig_state"], c["dyn_prop"])


_STATIC_DYNPROP = np.asarray(STATIC_DYNPROP, np.float64)


@nb.njit(cache=True)
def _isin(v, states):
    for s in states:
        if v == s:
            return True
    return False


@nb.njit(cache=True)
def _keep(points, invalid, ambig, speed, max_speed, by_speed, by_dynprop, static_dynprop, c_inv, c_amb, c_dyn):
    out = np.empty(points.shape[0], np.bool_)
    for i in range(points.shape[0]):
        k = _isin(np.float64(points[i, c_inv]), invalid) and _isin(np.float64(points[i, c_amb]), ambig)
        if by_speed:
            k = k and speed[i] <= max_speed
        if by_dynprop:
            k = k and _isin(np.float64(points[i, c_dyn]), static_dynprop)
        out[i] = k
    return out


@dataclass
class WindowPoints:
    """Filtered clusters of one target frame's window, in the target sensor frame."""

    xy: np.ndarray         # (M, 2) float32, m
    sensor_xy: np.ndarray  # (M, 2) float32, m: the radar that saw each point
    rcs: np.ndarray        # (M,) float32, dBsm
    v: np.ndarray          # (M, 2) float32, m/s, compensated, rotated into the target frame
    age: np.ndarray        # (M,) uint8 window slot, 0 = target sweep
    radar: np.ndarray      # (M,) uint8 channel index


def warp_sweep(points: np.ndarray, source: Sweep, target_global_to_sensor: np.ndarray):
    """Clusters (N, 18) in source sensor frame -> (xy, v, sensor_xy) in the target sensor frame."""
    m = target_global_to_sensor @ source.sensor_to_global
    xyz = points[:, :3].astype(np.float64)
    xy = (xyz @ m[:3, :3].T + m[:3, 3])[:, :2]
    vel = np.zeros((points.shape[0], 3))
    vel[:, 0] = points[:, RADAR_COL["vx_comp"]]
    vel[:, 1] = points[:, RADAR_COL["vy_comp"]]
    v = (vel @ m[:3, :3].T)[:, :2]
    return xy, v, m[:2, 3]


def filtered_block(points: np.ndarray, params: RadarParams) -> np.ndarray:
    """Raw (N, 18) clusters -> the (n, 7) float64 block of those that pass `keep_mask`, as the warp reads
    them: x y z (m, sensor frame), vx vy 0 (m/s, compensated), rcs (dBsm)."""
    p = points[keep_mask(points, params)]
    block = np.zeros((p.shape[0], 7))
    block[:, :3] = p[:, :3]
    block[:, 3] = p[:, RADAR_COL["vx_comp"]]
    block[:, 4] = p[:, RADAR_COL["vy_comp"]]
    block[:, 6] = p[:, RADAR_COL["rcs"]]
    return block


def window_points(window: list[tuple[int, int, Sweep, np.ndarray]], target: Sweep, params: RadarParams) -> WindowPoints:
    """window: (age, channel index, sweep, raw (N, 18) points) oldest first -> WindowPoints: each sweep
    filtered again, then warped by `_warp_window` as the streaming window does."""
    return warp_blocks([(age, ch, sw.sensor_to_global, filtered_block(pts, params)) for age, ch, sw, pts in window],
                       target)


def warp_blocks(window: list[tuple[int, int, np.ndarray, np.ndarray]], target: Sweep) -> WindowPoints:
    """window: (age, channel index, sensor_to_global (4, 4), filtered_block (n, 7)) oldest first ->
    WindowPoints in the target sensor frame, in one `_warp_window` pass."""
    if not window:
        z2 = np.zeros((0, 2), np.float32)
        return WindowPoints(z2, z2, np.zeros(0, np.float32), z2, np.zeros(0, np.uint8), np.zeros(0, np.uint8))
    g2s = invert_transform(target.sensor_to_global)
    xy, sensor, v, rcs, age, radar = _warp_window(
        np.concatenate([b for *_, b in window]), np.array([b.shape[0] for *_, b in window], np.int64),
        np.concatenate([t for _, _, t, _ in window]), g2s,
        np.array([a for a, _, _, _ in window], np.uint8), np.array([ch for _, ch, _, _ in window], np.uint8))
    return WindowPoints(xy, sensor, rcs, v, age, radar)


def rasterize(xy: np.ndarray, grid: GridSpec = DEFAULT_GRID) -> np.ndarray:
    """Points (M, 2) in the target sensor frame (m) -> binary grid (rows, cols) uint8."""
    out = np.zeros(grid.shape, np.uint8)
    if xy.shape[0]:
        r, c, inside = grid.to_cells(xy)
        out[r[inside], c[inside]] = 1
    return out


def input_grids(wp: WindowPoints, ks: list[int], grid: GridSpec = DEFAULT_GRID) -> dict[int, np.ndarray]:
    """Binary input grid for each K from the points of age < K."""
    return {k: rasterize(wp.xy[wp.age < k], grid) for k in ks}


def target_indices(n_sweeps: int, k_max: int, stride: int) -> list[int]:
    """Indices of target sweeps: the last sweep of each window of k_max, windows every `stride`."""
    return list(range(k_max - 1, n_sweeps, stride))


# ---------------------------------------------------------------- streaming window

def stream_window_points(window: list[tuple[int, int, FilteredSweep]], target: Sweep) -> WindowPoints:
    """window: (age, channel index, FilteredSweep) oldest first -> WindowPoints in the target sensor frame
    (`warp_blocks` of the sweeps' cached blocks)."""
    return warp_blocks([(a, ch, f.sensor_to_global, f.block) for a, ch, f in window], target)


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (llvm.fma: the FMA instruction, or libm's exact fma where there is none)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        return builder.call(builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d])), args)
    return sig, codegen


@nb.njit(cache=True)
def _warp_window(block, counts, sensor_to_global, g2s, ages, chans):
    """Sweep s's points (rows counts[:s].sum() onwards of block: FilteredSweep.block, float64, its sensor
    frame) warped by m_s = g2s @ sensor_to_global[4 s: 4 s + 4] -> xy, sensor_xy, v float32 (M, 2), rcs
    float32 (M,), age, radar uint8 (M,).

    warp_sweep's float64 arithmetic, product for product: each element of a matrix product is the fused
    multiply-add chain over k (k = 0 first; OpenBLAS's dgemm forms the same on an FMA core), the translation
    added after (`xyz @ r + t`); llvm.fma rounds once on any CPU (libm's fma where there is no instruction)."""
    m_total = block.shape[0]
    xy = np.empty((m_total, 2), np.float32)
    sensor = np.empty((m_total, 2), np.float32)
    v = np.empty((m_total, 2), np.float32)
    rcs = np.empty(m_total, np.float32)
    age = np.empty(m_total, np.uint8)
    radar = np.empty(m_total, np.uint8)
    m = np.empty((4, 4))
    i0 = 0
    for s in range(counts.shape[0]):
        a = sensor_to_global[4 * s:4 * s + 4]
        for r in range(4):
            for c in range(4):
                acc = g2s[r, 0] * a[0, c]
                for k in range(1, 4):
                    acc = _fma(g2s[r, k], a[k, c], acc)
                m[r, c] = acc
        for i in range(i0, i0 + counts[s]):
            for j in range(2):
                p = _fma(block[i, 2], m[j, 2], _fma(block[i, 1], m[j, 1], block[i, 0] * m[j, 0]))
                xy[i, j] = np.float32(p + m[j, 3])
                q = _fma(block[i, 5], m[j, 2], _fma(block[i, 4], m[j, 1], block[i, 3] * m[j, 0]))
                v[i, j] = np.float32(q)
                sensor[i, j] = np.float32(m[j, 3])
            rcs[i] = np.float32(block[i, 6])
            age[i] = ages[s]
            radar[i] = chans[s]
        i0 += counts[s]
    return xy, sensor, v, rcs, age, radar


@nb.njit(cache=True)
def _rasterize_ks(xy, age, ks, x_min, y_min, res, rows, cols):
    out = np.zeros((ks.shape[0], rows, cols), np.uint8)
    for i in range(xy.shape[0]):
        # float32 arithmetic, as GridSpec.to_cells on float32 points (numpy keeps float32 with a float scalar)
        fr = np.floor((xy[i, 0] - x_min) / res)
        fc = np.floor((xy[i, 1] - y_min) / res)
        if fr >= 0 and fr < rows and fc >= 0 and fc < cols:  # NaN fails every comparison: outside
            for j in range(ks.shape[0]):
                if age[i] < ks[j]:
                    out[j, int(fr), int(fc)] = 1
    return out


def rasterize_window(wp: WindowPoints, ks: list[int], grid: GridSpec = DEFAULT_GRID) -> dict[int, np.ndarray]:
    """`input_grids` in one numba pass over the points for all K: {K: (rows, cols) uint8}."""
    x_min, y_min, res, rows, cols = grid.params()
    g = _rasterize_ks(np.ascontiguousarray(wp.xy, np.float32), wp.age, np.asarray(ks, np.int64),
                      np.float32(x_min), np.float32(y_min), np.float32(res), rows, cols)
    return {k: g[j] for j, k in enumerate(ks)}
