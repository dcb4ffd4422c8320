"""Line-of-sight visibility of one frame: which cells a ray of the target radar reaches before a blocker.

The rule is the free-space rule of the classic mappers: a scan gives free evidence only along each
ray from the sensor up to its first return, never behind it.
  - OctoMap (Hornung et al. 2013), `OccupancyOcTreeBase::computeUpdate`
    (octomap/include/octomap/OccupancyOcTreeBase.hxx): the free keys of a scan are the cells of
    `computeRayKeys(origin, p)` from the sensor origin to each end point p (the end point excluded),
    the end point is occupied, and "prefer occupied cells over free ones": a cell that is an end
    point of the scan gets no free update from it.
  - ROS costmap_2d / nav2_costmap_2d, `ObstacleLayer::raytraceFreespace`
    (plugins/obstacle_layer.cpp): each clearing observation clears the cells of the line from the
    sensor origin to each point of its cloud (`raytraceLine`), up to the raytrace range; nothing
    beyond a point is cleared.

Here a frame is one target radar's sensor grid (labelgen.grid.GridSpec, rows x, cols y, the radar at
`grid.origin_cell()`, the grid's x = 0 edge). Rays leave the radar in every direction with
labelgen.raytrace's ray set (angular step 0.25 cell / farthest-corner distance, so every cell is
crossed) and walk the cells they cross in order (Amanatides & Woo, `segment_cells`). Along a ray a
cell's transmittance is what the cells strictly in front of it let through:

  - blocker "hard": 1 up to the first blocker, 0 for every cell behind it; the blockers are the
    frame's own radar clusters (the K-sweep input grid) and the cells whose p_occ exceeds
    `threshold`;
  - blocker "soft": T_m = prod_{m' < m} (1 - p_occ[m']) over the cells in front of cell m on the
    ray, the clusters still hard (0 behind the first cluster cell);
  - blocker "max": T_m = 1 - max_{m' < m} p_occ[m'], the clusters still hard. The product of
    "soft" treats the cells of a ray as independent blockers, so the net's residual p_occ of free
    cells (0.058 on the lidar's free cells of the K = 20 net) multiplies up to a mean visibility of
    0.52 there; but neighbouring cells share the net's receptive field and the same returns, so
    their errors are far from independent. 1 - max is the Frechet-Hoeffding upper bound of the
    chance that no cell in front blocks (P(no blocker) <= min(1 - p_m'), whatever their dependence),
    the visibility of fully dependent cells; it is also the hard gate averaged over a threshold
    drawn uniformly in [0, 1]. A ray of free cells keeps 1 - its largest p_occ.
  - blocker "return": OctoMap's end-point rule itself: 1 on the cells of a ray in front of its first
    cluster cell, 0 on a ray that meets no cluster (p_occ ignored). A radar ray without a return
    says nothing here, where "hard" lets it see to the grid's edge.

A cell's visibility is the largest transmittance of the rays that cross it (OctoMap's free keys are
the union over the rays of a scan), and 0 on a cluster cell (OctoMap's occupied end point).
Visibility weighs the net's free evidence (the mapper multiplies p_free by it); its occupied
evidence is gated only where the gate says so (occnet.deploy.fusion, gated_evidence "all"). Units: cells; p_occ a probability in [0, 1]; output float32 in [0, 1].

The rays depend only on the grid, so their cells are listed once per grid (`ray_table`: 5448 rays,
206k steps on the 215 x 50 grid) and merged into a tree (`ray_tree`): near the radar neighbouring rays
cross the same cells, and a cell's transmittance depends only on the cells in front of it on its ray,
so rays that share their first cells share those nodes (91.8k nodes on that grid). Every frame walks
the tree once, parents before children; no trigonometry.
"""
from __future__ import annotations

import functools
import math

import numba as nb
import numpy as np

from .grid import GridSpec
from .raytrace import ray_set, segment_cells

BLOCKERS = ("soft", "hard", "return", "max")


@nb.njit(cache=True)
def _ray_table(rows, cols, r0, c0, count_only, starts, cells):
    """raytrace's rays from (r0, c0): per ray the flat cell indices i * cols + j in order from the origin.
    count_only: return the total count; else fill starts (n_rays + 1) and cells."""
    n_rays, far = ray_set(rows, cols, r0, c0)
    buf_r = np.empty(rows + cols + 2, np.int64)
    buf_c = np.empty(rows + cols + 2, np.int64)
    total = 0
    for k in range(n_rays):
        a = 2.0 * math.pi * k / n_rays
        n = segment_cells(r0, c0, math.cos(a), math.sin(a), 2.0 * far + 2.0, rows, cols, buf_r, buf_c)
        if not count_only:
            starts[k] = total
            for m in range(n):
                cells[total + m] = buf_r[m] * cols + buf_c[m]
        total += n
    if not count_only:
        starts[n_rays] = total
    return total, n_rays


@functools.lru_cache(maxsize=16)
def ray_table(rows: int, cols: int, r0: float, c0: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts int64 (n_rays + 1,), cells int32 (total,)): ray k crosses the flat cells
    cells[starts[k]:starts[k + 1]] in order from the origin (r0, c0), continuous cell coordinates."""
    dummy_s, dummy_c = np.zeros(1, np.int64), np.zeros(1, np.int32)
    total, n_rays = _ray_table(rows, cols, r0, c0, True, dummy_s, dummy_c)
    starts, cells = np.empty(n_rays + 1, np.int64), np.empty(total, np.int32)
    _ray_table(rows, cols, r0, c0, False, starts, cells)
    starts.setflags(write=False)
    cells.setflags(write=False)
    return starts, cells


@nb.njit(cache=True)
def _ray_tree(starts, cells, node_cell, node_parent):
    """Merge the rays of a ray table into a tree: a ray shares the nodes of the previous ray as long as
    both cross the same cells from the origin. Fills node_cell (flat cell) and node_parent (-1: a first
    cell; a parent's index is below its child's); returns the node count."""
    n = 0
    prev = np.empty(0, np.int64)  # the previous ray's nodes, by depth
    for k in range(starts.shape[0] - 1):
        a, b = starts[k], starts[k + 1]
        path = np.empty(b - a, np.int64)
        shared = True
        for m in range(b - a):
            c = cells[a + m]
            if shared and m < prev.shape[0] and node_cell[prev[m]] == c:
                path[m] = prev[m]
                continue
            shared = False
            node_cell[n] = c
            node_parent[n] = -1 if m == 0 else path[m - 1]
            path[m] = n
            n += 1
        prev = path
    return n


@functools.lru_cache(maxsize=16)
def ray_tree(rows: int, cols: int, r0: float, c0: float) -> tuple[np.ndarray, np.ndarray]:
    """(node_cell int32, node_parent int32) of ray_table's rays merged into a tree (module doc): every
    ray is the path from a first cell (parent -1) to a node, parents indexed before their children."""
    starts, cells = ray_table(rows, cols, r0, c0)
    node_cell, node_parent = np.empty(cells.shape[0], np.int32), np.empty(cells.shape[0], np.int32)
    n = _ray_tree(starts, cells, node_cell, node_parent)
    node_cell, node_parent = node_cell[:n].copy(), node_parent[:n].copy()
    node_cell.setflags(write=False)
    node_parent.setflags(write=False)
    return node_cell, node_parent


@nb.njit(cache=True)
def _visibility(clusters, p_occ, node_cell, node_parent, mode, threshold, out):
    """Fill out (flat, float32) with each cell's visibility: module doc. clusters, p_occ flat;
    mode 0 soft, 1 hard, 2 return, 3 max."""
    out[:] = 0.0
    thr = np.float32(threshold)  # compared in p_occ's precision: a p_occ of 0.6 does not exceed 0.6
    n = node_cell.shape[0]
    through = np.empty(n, np.float64)  # what a node lets through to the cells behind it
    for k in range(n):
        c = node_cell[k]
        t = 1.0 if node_parent[k] < 0 else through[node_parent[k]]
        p = p_occ[c]
        if clusters[c] != 0 or t <= 0.0:
            through[k] = 0.0  # a return: nothing behind it on this ray
        elif mode == 1:
            through[k] = 0.0 if p > thr else t
        elif mode == 0:
            through[k] = t * (1.0 - p)
        elif mode == 3:
            through[k] = min(t, 1.0 - p)  # 1 - the largest p_occ so far on the ray
        else:
            through[k] = t
        if mode != 2 and t > out[c]:
            out[c] = t
    if mode == 2:  # only the cells in front of a return on their ray: children after parents, so walk back
        ends = np.zeros(n, np.uint8)
        for k in range(n - 1, -1, -1):
            c = node_cell[k]
            reached = 1.0 if node_parent[k] < 0 else through[node_parent[k]]
            if reached > 0.0 and clusters[c] != 0:
                ends[k] = 1  # the ray's first return
            if ends[k] != 0:
                if reached > out[c]:
                    out[c] = reached
                if node_parent[k] >= 0:
                    ends[node_parent[k]] = 1
    for c in range(out.shape[0]):
        if clusters[c] != 0:
            out[c] = 0.0  # the return's own cell: occupied evidence only


def visibility(clusters: np.ndarray, p_occ: np.ndarray, grid: GridSpec, blocker: str = "soft",
               threshold: float = 0.5) -> np.ndarray:
    """One frame's visibility (rows, cols) float32 in [0, 1] (module doc). clusters: the frame's
    radar input grid (rows, cols), nonzero = a cluster cell; p_occ: the occupancy probability per
    cell (rows, cols; zeros: clusters alone block); blocker "soft" (transmittance), "hard"
    (p_occ > threshold blocks), "return" (only in front of a ray's first cluster) or "max"
    (1 - the largest p_occ in front)."""
    if blocker not in BLOCKERS:
        raise ValueError(f"blocker {blocker!r}: expected {' or '.join(BLOCKERS)}")
    if clusters.shape != grid.shape or p_occ.shape != grid.shape:
        raise ValueError(f"clusters {clusters.shape} / p_occ {p_occ.shape}: expected the grid's {grid.shape}")
    r0, c0 = grid.origin_cell()
    node_cell, node_parent = ray_tree(grid.rows, grid.cols, float(r0), float(c0))
    out = np.empty(grid.rows * grid.cols, np.float32)
    _visibility(np.ascontiguousarray(clusters, np.uint8).ravel(), np.ascontiguousarray(p_occ, np.float32).ravel(),
                node_cell, node_parent, BLOCKERS.index(blocker), float(threshold), out)
    return out.reshape(grid.shape)
