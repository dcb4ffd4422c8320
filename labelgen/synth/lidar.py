"""LIDAR_TOP model: a 32-beam spinning lidar at 20 Hz, ray cast against the world (labelgen.synth.cast).

Points are in the LIDAR_TOP sensor frame (metres), as nuScenes stores them: x y z intensity ring.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .cast import FACE_Z, GROUND, MISS, box_exit, cast_rays
from .world import K_CAR

# HDL-32E (nuScenes LIDAR_TOP): 32 beams from -30.67 to +10.67 deg, 20 Hz, range up to 100 m (datasheet
# 80-100 m; scene-0916's keyframe sweeps hold 296 returns per sweep beyond 70 m, the farthest at 104.8 m).
LIDAR_HZ = 20.0
LIDAR_ELEV_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZ_STEPS = 1080           # azimuth columns per revolution (0.33 deg, HDL-32E at 20 Hz)
LIDAR_MAX_RANGE = 100.0
DROPOUT_RANGE = 70.0            # m: weak returns drop out 0.015 + 0.25 (t / DROPOUT_RANGE)^2 of the time
# Reflectivity (0-255) per world kind (labelgen.synth.world K_*), in the range of nuScenes intensities.
LIDAR_REFLECTIVITY = np.array([
    60.0,   # building façade
    50.0,   # wall
    35.0,   # fence
    90.0,   # guard rail
    30.0,   # kerb
    80.0,   # pole
    25.0,   # tree trunk
    15.0,   # tree canopy
    70.0,   # car
    70.0,   # truck / bus
    40.0,   # pedestrian
    60.0,   # barrier
    20.0,   # hedge / shrub
    20.0,   # terrain (grass, soil)
])
GROUND_REFLECTIVITY = 8.0       # asphalt returns weakly
# Car cabins are glass above the beltline (0.6 of the height; every face but the roof: side windows,
# windscreen, rear window): a share of the beams on it pass and return
# from the interior (seats, the far pillar), at a depth uniform along the chord through the box. The share
# from a real statistic: scene-0916's parked cars within 15 m of the ego have a median 34 % of their 0.4 m
# footprint cells over the labels' hit threshold (lidar sees into them); in the synthetic lots (5 of a
# 30-scene world) opaque boxes gave 16-24 %, a pass share of 0.1 gave 25 % and 0.2 gave 34 % (30 % in
# make all's world, where no box stands within 1.3 m of the ego's lane).
GLASS_PASS = 0.2
BELTLINE = 0.6


def _lidar_dirs() -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the LIDAR_TOP frame, ordered by azimuth column then ring; ring ids."""
    el = np.radians(LIDAR_ELEV_DEG)
    az = np.arange(LIDAR_AZ_STEPS) * (2.0 * np.pi / LIDAR_AZ_STEPS)
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.broadcast_to(np.arange(len(el), dtype=np.float32), A.shape).reshape(-1)
    return np.ascontiguousarray(d), ring.copy()


_LIDAR_DIRS, _LIDAR_RING = _lidar_dirs()
_LIDAR_RANGE = np.full(len(_LIDAR_DIRS), LIDAR_MAX_RANGE)  # every ray's maximum range (m), read-only
_LIDAR_RANGE.flags.writeable = False


@nb.njit(cache=True)
def _kept(t, hit, u):
    """Indices of the returns that survive dropout: weak returns fail more often far away."""
    keep = np.empty(len(t), np.int64)
    n = 0
    for j in range(len(t)):
        if hit[j] != MISS and u[j] > 0.015 + 0.25 * (t[j] / DROPOUT_RANGE) ** 2:
            keep[n] = j
            n += 1
    return keep[:n]


@nb.njit(cache=True)
def _through_glass(t, hit, face, origin, dirs, boxes, kinds, u, v, glass_kind, glass_pass, beltline):
    """Move the returns of rays that pass a car's cabin glass (non-roof faces above the beltline, share
    glass_pass, drawn by u) to a depth along the box's chord drawn by v; in place on t (m)."""
    for j in range(len(t)):
        i = hit[j]
        if i < 0 or kinds[i] != glass_kind or face[j] == FACE_Z or u[j] >= glass_pass:
            continue
        z = origin[2] + t[j] * dirs[j, 2]
        if z < boxes[i, 2] + beltline * (boxes[i, 3] - boxes[i, 2]):
            continue
        t_out = box_exit(origin[0], origin[1], origin[2], dirs[j, 0], dirs[j, 1], dirs[j, 2], boxes[i])
        t[j] += v[j] * max(t_out - t[j], 0.0)


@nb.njit(cache=True)
def _points(idx, t, hit, face, dirs_g, dirs_s, ring, boxes, kinds, refl_kind, gain, noise):
    """(N, 5) float32 x y z (sensor frame, m) intensity ring of the kept returns idx: intensity from
    the surface's reflectivity and incidence (times the per-point gain), range t plus noise (m)."""
    out = np.empty((len(idx), 5), np.float32)
    for q in range(len(idx)):
        j = idx[q]
        i = hit[j]
        dx, dy, dz = dirs_g[j, 0], dirs_g[j, 1], dirs_g[j, 2]
        if i == GROUND:
            nx, ny, nz = 0.0, 0.0, 1.0
            refl = GROUND_REFLECTIVITY
        else:
            c, s = boxes[i, 6], boxes[i, 7]
            if face[j] == 0:
                nx, ny, nz = c, s, 0.0
            elif face[j] == 1:
                nx, ny, nz = -s, c, 0.0
            else:
                nx, ny, nz = 0.0, 0.0, 1.0
            if nx * dx + ny * dy + nz * dz > 0.0:
                nx, ny, nz = -nx, -ny, -nz
            refl = refl_kind[max(kinds[i], 0)]
        cos_inc = abs(nx * dx + ny * dy + nz * dz)
        out[q, 3] = min(max(np.rint(refl * (0.3 + 0.7 * cos_inc) * gain[q]), 0.0), 255.0)
        r = t[j] + noise[q]
        out[q, 0] = dirs_s[j, 0] * r
        out[q, 1] = dirs_s[j, 1] * r
        out[q, 2] = dirs_s[j, 2] * r
        out[q, 4] = ring[j]
    return out


def simulate_lidar(boxes, kinds, sensor_to_global, rng):
    """One LIDAR_TOP sweep: (N, 5) float32 x y z (sensor frame, m) intensity ring, and hit box ids (N,)."""
    R = sensor_to_global[:3, :3]
    origin = sensor_to_global[:3, 3].copy()
    dirs_g = np.ascontiguousarray(_LIDAR_DIRS @ R.T)
    m = len(dirs_g)
    t, hit, face = cast_rays(origin, dirs_g, _LIDAR_RANGE, boxes, True, LIDAR_AZ_STEPS)
    kinds = np.asarray(kinds, np.int64)
    _through_glass(t, hit, face, origin, dirs_g, boxes, kinds, rng.random(m), rng.random(m), K_CAR, GLASS_PASS,
                   BELTLINE)
    idx = _kept(t, hit, rng.random(m))
    gain = rng.uniform(0.7, 1.3, len(idx))
    noise = rng.normal(0.0, 0.02, len(idx))   # HDL-32E range accuracy 2 cm
    pts = _points(idx, t, hit, face, dirs_g, _LIDAR_DIRS, _LIDAR_RING, boxes, kinds, LIDAR_REFLECTIVITY, gain, noise)
    return pts, hit[idx]
