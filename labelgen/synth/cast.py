"""Numba ray casting of the synthetic sensors: 3-D rays against oriented boxes and the ground plane.

Geometry lives in the global frame (metres). A box is one row of a float64 (N, 8) array:
    cx, cy, z0, z1, hl, hw, cos(yaw), sin(yaw)
centre (cx, cy), vertical extent z0..z1, half-length hl along the heading, half-width hw across
it. The ground is the plane z = 0. Rays start at one origin and have unit directions.

`cast_rays` bins the boxes by the azimuth interval they cover as seen from the origin, so each
ray tests only the few boxes of its azimuth bin: occlusion is exact, cost is near-linear. Each
bin lists its boxes nearest first, so a ray stops at the first box that cannot be nearer than
its hit so far (a ground hit at a few metres ends most downward lidar rays after one or two).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

BOX_COLS = 8
MISS = -2     # hit code: the ray reached its maximum range
GROUND = -1   # hit code: the ray hit the plane z = 0
FACE_X, FACE_Y, FACE_Z, FACE_GROUND = 0, 1, 2, 3  # which surface was hit (box-local axis)

INF = 1e30  # the distance of a miss: beyond any range


@nb.njit(cache=True, inline="always")
def _slab(o, d, lo, hi, tmin, tmax, face, axis):
    """Clip the ray interval [tmin, tmax] to one slab lo <= o + t d <= hi; ok False on a miss."""
    if abs(d) < 1e-12:
        return not (o < lo or o > hi), tmin, tmax, face
    t1 = (lo - o) / d
    t2 = (hi - o) / d
    if t1 > t2:
        t1, t2 = t2, t1
    if t1 > tmin:
        tmin, face = t1, axis
    if t2 < tmax:
        tmax = t2
    return True, tmin, tmax, face


@nb.njit(cache=True, inline="always")
def _box_interval(ox, oy, oz, dx, dy, dz, cx, cy, z0, z1, hl, hw, c, s):
    """The ray's distance interval [tmin, tmax] (m) inside one box and the slab it entered through
    (0 x, 1 y, 2 z); ok False when the ray's line misses the box."""
    rx, ry = ox - cx, oy - cy
    tmin, tmax, face = -INF, INF, -1
    ok, tmin, tmax, face = _slab(c * rx + s * ry, c * dx + s * dy, -hl, hl, tmin, tmax, face, 0)  # along the heading
    if not ok:
        return False, tmin, tmax, face
    ok, tmin, tmax, face = _slab(-s * rx + c * ry, -s * dx + c * dy, -hw, hw, tmin, tmax, face, 1)  # across it
    if not ok:
        return False, tmin, tmax, face
    ok, tmin, tmax, face = _slab(oz, dz, z0, z1, tmin, tmax, face, 2)     # vertical
    return ok and tmax >= tmin, tmin, tmax, face


@nb.njit(cache=True, inline="always")
def ray_box(ox, oy, oz, dx, dy, dz, cx, cy, z0, z1, hl, hw, c, s):
    """Entry distance of a ray into one box and the slab (0 x, 1 y, 2 z) it entered through.

    Returns (inf, -1) on a miss or when the origin is inside the box (a sensor never is).
    """
    ok, tmin, _, face = _box_interval(ox, oy, oz, dx, dy, dz, cx, cy, z0, z1, hl, hw, c, s)
    if not ok or tmin <= 0.0:
        return INF, -1
    return tmin, face


@nb.njit(cache=True)
def box_exit(ox, oy, oz, dx, dy, dz, box):
    """Distance (m) at which a ray that entered box (one row of the (N, 8) array) leaves it again."""
    return _box_interval(ox, oy, oz, dx, dy, dz, box[0], box[1], box[2], box[3], box[4], box[5], box[6], box[7])[2]


@nb.njit(cache=True, inline="always")
def _azimuth(dy, dx):
    """atan2(dy, dx) (rad) to within 2.1e-4 rad, faster: a ray only needs its azimuth bin, and the
    one-bin margin of every box's bin range absorbs an error below a bin (nbins < 30000)."""
    ax, ay = abs(dx), abs(dy)
    hi = max(ax, ay)
    if hi == 0.0:
        return 0.0
    a = min(ax, ay) / hi
    s = a * a
    r = ((-0.0464964749 * s + 0.15931422) * s - 0.327622764) * s * a + a  # atan on [0, 1]
    if ay > ax:
        r = 0.5 * math.pi - r
    if dx < 0.0:
        r = math.pi - r
    return -r if dy < 0.0 else r


@nb.njit(cache=True)
def box_bin_spans(ox, oy, boxes, rmax, nbins):
    """Per box the azimuth bins it covers from the origin (lo..hi, unwrapped: bin k % nbins; hi < lo for
    none; bin width 2*pi/nbins, global azimuth) and a lower bound (m) on the distance of any of its points.

    Boxes farther than rmax are culled; a box whose bounding circle holds the origin goes to every bin.
    """
    n = boxes.shape[0]
    bw = 2.0 * math.pi / nbins
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    near = np.empty(n, np.float64)
    for i in range(n):
        cx, cy, hl, hw, c, s = boxes[i, 0], boxes[i, 1], boxes[i, 4], boxes[i, 5], boxes[i, 6], boxes[i, 7]
        rad = math.sqrt(hl * hl + hw * hw)
        d = math.hypot(cx - ox, cy - oy)
        # horizontal distance to the bounding circle, less a margin for rounding: every entry distance
        # of a ray into the box (3-D, so no shorter than its horizontal part) is at least this
        near[i] = d - rad * (1.0 + 1e-9) - 1e-6
        if d - rad > rmax:
            lo[i], hi[i] = 0, -1
            continue
        if d <= rad * 1.01:
            lo[i], hi[i] = 0, nbins - 1
            continue
        a0 = math.atan2(cy - oy, cx - ox)
        dmin, dmax = INF, -INF
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                px = cx + sx * hl * c - sy * hw * s
                py = cy + sx * hl * s + sy * hw * c
                da = math.atan2(py - oy, px - ox) - a0
                if da > math.pi:
                    da -= 2.0 * math.pi
                elif da < -math.pi:
                    da += 2.0 * math.pi
                dmin = min(dmin, da)
                dmax = max(dmax, da)
        # one bin of margin either side absorbs rounding at bin edges
        lo[i] = int(math.floor((a0 + dmin) / bw)) - 1
        hi[i] = int(math.floor((a0 + dmax) / bw)) + 1
        if hi[i] - lo[i] >= nbins:
            lo[i], hi[i] = 0, nbins - 1
    return lo, hi, near


@nb.njit(cache=True)
def fill_bins(lo, hi, order, nbins):
    """CSR lists (start (nbins + 1,), idx) of the boxes of each azimuth bin (box_bin_spans' lo, hi), each
    list in the order of `order` (box indices)."""
    count = np.zeros(nbins + 1, np.int64)
    for i in range(lo.shape[0]):
        for k in range(lo[i], hi[i] + 1):
            count[(k % nbins) + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    idx = np.empty(start[-1], np.int64)
    for i in order:
        for k in range(lo[i], hi[i] + 1):
            b = k % nbins
            idx[fill[b]] = i
            fill[b] += 1
    return start, idx


@nb.njit(cache=True)
def _bin_boxes(ox, oy, boxes, rmax, nbins):
    """CSR lists of box indices per azimuth bin (box_bin_spans), each list nearest first, and per box a
    lower bound (m) on the distance of any of its points."""
    lo, hi, near = box_bin_spans(ox, oy, boxes, rmax, nbins)
    start, idx = fill_bins(lo, hi, np.argsort(near), nbins)  # nearest first: every bin's list sorted by near
    return start, idx, near


@nb.njit(cache=True)
def _bins_to(ox, oy, boxes, ranges, nbins):
    """_bin_boxes out to the longest of the rays' ranges (m), plus the bin width (rad)."""
    rmax = 0.0
    for j in range(ranges.shape[0]):
        rmax = max(rmax, ranges[j])
    start, idx, near = _bin_boxes(ox, oy, boxes, rmax, nbins)
    return start, idx, near, 2.0 * math.pi / nbins


@nb.njit(cache=True)
def cast_rays(origin, dirs, max_range, boxes, ground, nbins):
    """First hit of each ray from one origin (global frame, metres).

    origin (3,), dirs (M, 3) unit vectors, max_range (M,) metres, boxes (N, 8), ground: test z = 0.
    Returns t (M,) float64 distance (max_range where missed), hit (M,) int64 box index or
    GROUND / MISS, face (M,) int64 FACE_* of the hit surface.
    """
    ox, oy, oz = origin[0], origin[1], origin[2]
    m = dirs.shape[0]
    start, idx, near, bw = _bins_to(ox, oy, boxes, max_range, nbins)
    t_out = np.empty(m, np.float64)
    hit = np.empty(m, np.int64)
    face = np.empty(m, np.int64)
    for j in range(m):
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        best, bi, bf = max_range[j], MISS, -1
        if ground and dz < -1e-9:
            tg = -oz / dz
            if tg < best:
                best, bi, bf = tg, GROUND, FACE_GROUND
        b = int(math.floor(_azimuth(dy, dx) / bw)) % nbins
        for q in range(start[b], start[b + 1]):
            i = idx[q]
            if near[i] > best:  # this box and all after it in the bin are farther than the hit so far
                break
            t, f = ray_box(ox, oy, oz, dx, dy, dz, boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3],
                            boxes[i, 4], boxes[i, 5], boxes[i, 6], boxes[i, 7])
            # the nearest hit, and of equal ones the lowest box index (the order-free rule)
            if t < best or (t == best and bi >= 0 and i < bi):
                best, bi, bf = t, i, f
        t_out[j], hit[j], face[j] = best, bi, bf
    return t_out, hit, face


@nb.njit(cache=True)
def surface_normals(dirs, hit, face, boxes):
    """Unit normal (global frame) of the hit surface, facing the ray; zeros for misses. (M, 3)."""
    m = dirs.shape[0]
    out = np.zeros((m, 3), np.float64)
    for j in range(m):
        i, f = hit[j], face[j]
        if i == GROUND:
            out[j, 2] = 1.0
            continue
        if i < 0:
            continue
        c, s = boxes[i, 6], boxes[i, 7]
        if f == 0:
            nx, ny, nz = c, s, 0.0
        elif f == 1:
            nx, ny, nz = -s, c, 0.0
        else:
            nx, ny, nz = 0.0, 0.0, 1.0
        if nx * dirs[j, 0] + ny * dirs[j, 1] + nz * dirs[j, 2] > 0.0:
            nx, ny, nz = -nx, -ny, -nz
        out[j, 0], out[j, 1], out[j, 2] = nx, ny, nz
    return out


@nb.njit(cache=True)
def path_through(origin, dirs, t_stop, boxes, nbins):
    """Per ray from one origin (global frame, metres): the length (m) of its path inside the boxes before
    t_stop (M,) (overlapping boxes count twice), the distance at which it enters the first of them, that
    box's index, the FACE_* it enters through and the distance at which it leaves that box again (-1, t_stop,
    -1 and t_stop where it meets none; a ray starting inside a box enters it at 0). Boxes are binned by
    azimuth as in cast_rays."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    m = dirs.shape[0]
    start, idx, near, bw = _bins_to(ox, oy, boxes, t_stop, nbins)
    depth = np.zeros(m, np.float64)
    first = t_stop.copy()
    which = np.full(m, -1, np.int64)
    wface = np.full(m, -1, np.int64)
    wexit = t_stop.copy()
    for j in range(m):
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        b = int(math.floor(_azimuth(dy, dx) / bw)) % nbins
        for q in range(start[b], start[b + 1]):
            i = idx[q]
            if near[i] > t_stop[j]:      # this box and all after it in the bin begin beyond the stop
                break
            ok, t0, t1, f = _box_interval(ox, oy, oz, dx, dy, dz, boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3],
                                          boxes[i, 4], boxes[i, 5], boxes[i, 6], boxes[i, 7])
            if not ok:
                continue
            t_out = t1
            t0, t1 = max(t0, 0.0), min(t1, t_stop[j])
            if t1 > t0:
                depth[j] += t1 - t0
                if t0 < first[j] or (t0 == first[j] and which[j] >= 0 and i < which[j]):
                    first[j], which[j], wface[j], wexit[j] = t0, i, f, t_out
    return depth, first, which, wface, wexit
