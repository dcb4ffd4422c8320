"""LIDAR_TOP model: a 32-beam spinning lidar at 20 Hz, ray cast against the world (labelgen.synth.cast).

Points are in the LIDAR_TOP sensor frame (metres), as nuScenes stores them: x y z intensity ring.
"""
from __future__ import annotations

import numpy as np

from .cast import GROUND, MISS, cast_rays, surface_normals

# HDL-32E (nuScenes LIDAR_TOP): 32 beams from -30.67 to +10.67 deg, 20 Hz, ~70 m usable range.
LIDAR_HZ = 20.0
LIDAR_ELEV_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZ_STEPS = 1080           # azimuth columns per revolution (0.33 deg, HDL-32E at 20 Hz)
LIDAR_MAX_RANGE = 70.0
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
])
GROUND_REFLECTIVITY = 8.0       # asphalt returns weakly


def _lidar_dirs() -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the LIDAR_TOP frame, ordered by azimuth column then ring; ring ids."""
    el = np.radians(LIDAR_ELEV_DEG)
    az = np.arange(LIDAR_AZ_STEPS) * (2.0 * np.pi / LIDAR_AZ_STEPS)
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.broadcast_to(np.arange(len(el), dtype=np.float32), A.shape).reshape(-1)
    return np.ascontiguousarray(d), ring.copy()


_LIDAR_DIRS, _LIDAR_RING = _lidar_dirs()


def simulate_lidar(boxes, kinds, sensor_to_global, rng):
    """One LIDAR_TOP sweep: (N, 5) float32 x y z (sensor frame, m) intensity ring, and hit box ids (N,)."""
    R = sensor_to_global[:3, :3]
    origin = sensor_to_global[:3, 3].copy()
    dirs_g = np.ascontiguousarray(_LIDAR_DIRS @ R.T)
    m = len(dirs_g)
    t, hit, face = cast_rays(origin, dirs_g, np.full(m, LIDAR_MAX_RANGE), boxes, True, LIDAR_AZ_STEPS)
    # dropouts: weak returns fail more often far away
    keep = (hit != MISS) & (rng.random(m) > 0.015 + 0.25 * (t / LIDAR_MAX_RANGE) ** 2)
    idx = np.nonzero(keep)[0]
    t, hit, face = t[idx], hit[idx], face[idx]
    nrm = surface_normals(dirs_g[idx], hit, face, boxes)
    cos_inc = np.abs(np.einsum("ij,ij->i", nrm, dirs_g[idx]))
    refl = np.where(hit == GROUND, GROUND_REFLECTIVITY, LIDAR_REFLECTIVITY[np.maximum(kinds[np.maximum(hit, 0)], 0)])
    inten = np.clip(np.round(refl * (0.3 + 0.7 * cos_inc) * rng.uniform(0.7, 1.3, len(idx))), 0, 255)
    r = t + rng.normal(0.0, 0.02, len(idx))   # HDL-32E range accuracy 2 cm
    pts = np.empty((len(idx), 5), np.float32)
    pts[:, :3] = _LIDAR_DIRS[idx] * r[:, None]
    pts[:, 3] = inten
    pts[:, 4] = _LIDAR_RING[idx]
    return pts, hit
