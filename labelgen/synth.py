"""Synthetic nuScenes-format dataroot: procedural street worlds seen by LIDAR_TOP and five radars.

Each scene is a curved street (lanes, kerbs, parking strips with parked cars, façades, walls,
fences, hedges, guard rails, poles, trees, intersections) with moving vehicles and pedestrians,
and an ego vehicle driving along it. The lidar (32 beams, 20 Hz) and the ARS408-like radars
(~13 Hz) are ray cast against the same geometry (labelgen.raycast), so occlusion is consistent;
only foliage (RADAR_TRANSPARENT) stops the lidar but not the radar. Radar clusters come from
fixed scattering centres on each surface, so they recur from sweep to sweep as real ones do.

Frames: world geometry, ego poses and annotations are global (metres, z up, ground z = 0);
sensor files hold points in their sensor frame, as nuScenes does. Timestamps: integer µs.

Determinism: scene i draws everything from SeedSequence([seed, i]); tokens are hashes of
(seed, scene, kind, index); JSON keys are sorted. Same arguments -> same bytes.
Stationary ego: scene i has a standing ego iff i % 10 == stationary_offset(seed) (one in ten).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from .grid import RADAR_CHANNELS
from .nuscenes_io import RADAR_COL, DataError, NuScenesIndex, read_lidar, read_radar
from .raycast import FACE_X, GROUND, MISS, cast_rays, surface_normals

# ---------------------------------------------------------------- constants copied from real nuScenes

# sensor.json of nuScenes v1.0 (global tokens).
SENSORS = {
    "LIDAR_TOP": "dc8b396651c05aedbb9cdaae573bb567",
    "RADAR_FRONT": "47fcd48f71d75e0da5c8c1704a9bfe0a",
    "RADAR_FRONT_RIGHT": "232a6c4dc628532e81de1c57120876e9",
    "RADAR_FRONT_LEFT": "1f69f87a4e175e5ba1d03e2e6d9bcd27",
    "RADAR_BACK_LEFT": "df2d5b8be7be55cca33c8c92384f2266",
    "RADAR_BACK_RIGHT": "5c29dee2f70b528a817110173c2e71b9",
}
# Extrinsics (sensor -> ego) of log n015-2018-10-08-15-36-50+0800: translation m, rotation wxyz.
CALIB = {
    "LIDAR_TOP": ([0.943713, 0.0, 1.84023],
                  [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817]),
    "RADAR_FRONT": ([3.412, 0.0, 0.5], [0.9999984769132877, 0.0, 0.0, 0.0017453283658983088]),
    "RADAR_FRONT_LEFT": ([2.422, 0.8, 0.78], [0.7171539204983457, 0.0, 0.0, 0.6969148113750004]),
    "RADAR_FRONT_RIGHT": ([2.422, -0.8, 0.77], [0.7010337393110511, 0.0, 0.0, -0.7131281065471795]),
    "RADAR_BACK_LEFT": ([-0.562, 0.628, 0.53], [0.04876260733128922, 0.0, 0.0, 0.9988103964848657]),
    "RADAR_BACK_RIGHT": ([-0.562, -0.618, 0.53], [0.0339401344459428, 0.0, 0.0, -0.9994238676726663]),
}
ATTRIBUTES = {
    "vehicle.moving": "cb5118da1ab342aa947717dc53544259",
    "vehicle.stopped": "c3246a1e22a14fcb878aa61e69ae3329",
    "vehicle.parked": "58aa28b1c2a54dc88e169808c07331e3",
    "cycle.with_rider": "a14936d865eb4216b396adae8cb3939c",
    "cycle.without_rider": "5a655f9751944309a277276b8f473452",
    "pedestrian.sitting_lying_down": "03aa62109bf043afafdea7d875dd4f43",
    "pedestrian.standing": "4d8821270b4a47e3a8a300cbec48188e",
    "pedestrian.moving": "ab83627ff28b465b85c427162dec722f",
}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
# (token, name, index) of the nuScenes categories the synthetic world uses.
CATEGORIES = {
    "human.pedestrian.adult": ("1fa93b757fc74fb197cdd60001ad8abf", 2, "Adult subcategory."),
    "movable_object.barrier": ("653f7efbb9514ce7b81d44070d6208c1", 9, "Temporary road barrier."),
    "vehicle.bus.rigid": ("fedb11688db84088883945752e480c2c", 16, "Rigid bus subcategory."),
    "vehicle.car": ("fd69059b62a3469fbaef25340c0eab7f", 17, "Vehicle designed primarily for personal use."),
    "vehicle.truck": ("6021b5187b924d64be64a702e5570edf", 23, "Vehicles primarily designed to haul cargo."),
}
_PNG_1x1 = bytes.fromhex("89504e470d0a1a0a0000000d49484452000000010000000108000000003a7e9b55"
                         "0000000a49444154789c63600000000200014 8afa4710000000049454e44ae426082".replace(" ", ""))

# ---------------------------------------------------------------- timing and sensor models

LIDAR_HZ, RADAR_HZ, SAMPLE_HZ = 20.0, 13.0, 2.0
EPOCH_US = 1_600_000_000_000_000      # scene i starts at EPOCH_US + i * SCENE_SPACING_US
SCENE_SPACING_US = 10_000_000_000
LIDAR_ELEV_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZ_STEPS = 1080
LIDAR_MAX_RANGE = 70.0
RADAR_MAX_POINTS = 125
RADAR_FAN_DEG = np.arange(-60.0, 60.0001, 0.25)  # ray fan that finds first surfaces, sensor frame
# Per-channel sensitivity (dB) tuned so points/sweep per channel match the reference scene.
R_REF = 140.0                # range (m) at which a 0 dBsm target has detection probability 1/2
CLUSTER_SPACING = (0.35, 0.7)  # per-box factor on the kinds' cluster spacing
# Real clusters come back sweep after sweep from the same scattering centres (corners, window
# frames, wheel arches): measured on scene-0916, 42 % of the points of a keyframe have one within
# 1 m in the keyframe 0.5 s before. So clusters sit at fixed places on each surface and most of
# their RCS is fixed too; RCS_PERSIST is the correlation of a cluster's RCS between sweeps.
RCS_PERSIST = 0.85
AZ_RESOLUTION_DEG = 0.5      # clusters closer in azimuth than this merge
CLUTTER_PER_SWEEP = 0.75      # mean random false alarms per radar sweep (rain, side lobes)
# Most radar "clutter" over a road is not random: manholes, drains, joints and cat's eyes sit
# below the lidar height band (so the labels call them free) and return again sweep after sweep.
SCATTER_SPACING = 3.0         # m of road per road-surface scatterer (mean)
SCATTER_PD = 0.08             # detection probability per sweep of a visible scatterer in range
SCATTER_RANGE = 60.0          # m
# Share of frontage left open on a side of the street, one value drawn per side and scene.
OPEN_FRONTAGE = (0.2, 0.5, 0.8, 1.0)
# Hedges and shrubs: the lidar sees foliage, the radar sees through it (to the façade behind),
# so no number of aggregated sweeps shows them to ray tracing. Chance per frontage stretch.
HEDGE_P = 0.45                # in front of a building (front garden)
OPEN_HEDGE_P = 0.5            # along an open stretch (park, field, lot edge)
GHOSTS_PER_SWEEP = 18.0       # mean returns per sweep from behind a detected surface
RADAR_GAIN_DB = {"RADAR_FRONT": 4.0, "RADAR_FRONT_LEFT": -4.0, "RADAR_FRONT_RIGHT": 12.0,
                 "RADAR_BACK_LEFT": 1.0, "RADAR_BACK_RIGHT": 1.0}

# Box kinds: world object classes. Columns of _KIND_TABLE: lidar reflectivity (0-255),
# radar RCS mean and sd (dBsm), cluster spacing along the visible surface (m; 0 = compact
# target) and expected clusters of a compact target.
(K_BUILDING, K_WALL, K_FENCE, K_RAIL, K_KERB, K_POLE, K_TRUNK, K_CANOPY, K_CAR, K_TRUCK, K_PED, K_BARRIER,
 K_HEDGE) = range(13)
RADAR_TRANSPARENT = (K_HEDGE,)
_KIND_TABLE = np.array([
    # refl, rcs_mu, rcs_sd, spacing, clusters
    [60.0, 12.0, 5.0, 1.5, 0.0],   # building façade
    [50.0, 9.0, 5.0, 1.5, 0.0],    # wall
    [35.0, 4.0, 5.0, 2.0, 0.0],    # fence
    [90.0, 11.0, 4.0, 2.5, 0.0],   # guard rail
    [30.0, -20.0, 1.0, 0.0, 0.0],  # kerb (below the radar beam anyway)
    [80.0, 3.0, 3.0, 0.0, 1.0],    # pole
    [25.0, 1.0, 3.0, 0.0, 1.0],    # tree trunk
    [15.0, -10.0, 3.0, 0.0, 0.0],  # tree canopy (above the radar beam)
    [70.0, 10.0, 4.0, 3.2, 0.0],   # car
    [70.0, 16.0, 4.0, 1.5, 0.0],   # truck / bus
    [40.0, -6.0, 3.0, 0.0, 1.0],   # pedestrian
    [60.0, 4.0, 3.0, 0.0, 1.0],    # barrier
    [20.0, -15.0, 3.0, 0.0, 0.0],  # hedge / shrub (radar-transparent, see RADAR_TRANSPARENT)
])

PCD_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("dyn_prop", "i1"), ("id", "<i2"), ("rcs", "<f4"),
              ("vx", "<f4"), ("vy", "<f4"), ("vx_comp", "<f4"), ("vy_comp", "<f4"),
              ("is_quality_valid", "i1"), ("ambig_state", "i1"), ("x_rms", "i1"), ("y_rms", "i1"),
              ("invalid_state", "i1"), ("pdh0", "i1"), ("vx_rms", "i1"), ("vy_rms", "i1")]
PCD_DTYPE = np.dtype(PCD_FIELDS)


def _token(seed: int, scene: int, kind: str, index: int) -> str:
    """32-hex token from (seed, scene, kind, index): stable across runs and machines."""
    return hashlib.blake2b(f"{seed}/{scene}/{kind}/{index}".encode(), digest_size=16).hexdigest()


def stationary_offset(seed: int) -> int:
    """Scenes with index % 10 == this value have a standing ego (one in every ten consecutive)."""
    return int(np.random.default_rng([seed, 0x57A7]).integers(10))


def is_stationary_scene(seed: int, index: int) -> bool:
    return index % 10 == stationary_offset(seed)


def _rotz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_z(yaw: float) -> list[float]:
    """Quaternion [w, x, y, z] of a rotation by yaw (rad) about z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def _calib_matrix(channel: str) -> np.ndarray:
    from .nuscenes_io import make_transform
    t, q = CALIB[channel]
    return make_transform(t, q)


# ---------------------------------------------------------------- world

@dataclass
class Road:
    """Centreline sampled every DS metres: arc length s, global x, y, heading h (rad), curvature k (1/m)."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    h: np.ndarray
    k: np.ndarray

    def at(self, s, d=0.0):
        """Global (x, y, heading) of the point at arc length s, lateral offset d (m, left positive)."""
        s = np.asarray(s, float)
        h = np.interp(s, self.s, self.h)
        x = np.interp(s, self.s, self.x) - np.sin(h) * d
        y = np.interp(s, self.s, self.y) + np.cos(h) * d
        return x, y, h

    def curvature(self, s):
        return np.interp(s, self.s, self.k)


def _make_road(rng, s_lo: float, s_hi: float) -> Road:
    """Piecewise-constant-curvature centreline: straights and gentle curves (radius >= 120 m)."""
    ds = 0.5
    s = np.arange(s_lo, s_hi + ds, ds)
    k = np.zeros_like(s)
    pos = s_lo
    while pos < s_hi:
        seg = rng.uniform(60.0, 200.0)
        kk = 0.0 if rng.random() < 0.5 else rng.uniform(-1.0 / 120.0, 1.0 / 120.0)
        k[(s >= pos) & (s < pos + seg)] = kk
        pos += seg
    i0 = int(np.argmin(np.abs(s)))
    h = np.cumsum(k) * ds
    h += rng.uniform(-np.pi, np.pi) - h[i0]
    x = np.cumsum(np.cos(h)) * ds
    y = np.cumsum(np.sin(h)) * ds
    # put s = 0 at a global position in the range of real nuScenes maps
    x += rng.uniform(300.0, 2000.0) - x[i0]
    y += rng.uniform(300.0, 2000.0) - y[i0]
    return Road(s=s, x=x, y=y, h=h, k=k)


@dataclass
class Mover:
    """A dynamic object following the road: s(t) = s0 + v * t along lane offset d (m)."""

    s0: float
    v: float          # signed speed along s (m/s); negative = oncoming w.r.t. the road direction
    d: float
    length: float
    width: float
    height: float
    kind: int
    category: str
    attribute: str
    flip: bool        # heading reversed (oncoming)


@dataclass
class World:
    road: Road
    static: np.ndarray          # (N, 8) boxes, see labelgen.raycast
    static_kind: np.ndarray     # (N,) kind code
    static_ann: list            # (static index, category, attribute) of annotated static objects
    movers: list                # list[Mover]
    ego_t: np.ndarray           # time grid (s)
    ego_s: np.ndarray           # arc length of the ego on that grid (m)
    ego_v: np.ndarray           # speed (m/s)
    ego_d: float                # ego lane offset (m)
    description: str
    scatter: np.ndarray | None = None  # (M, 3) road-surface scatterers: global x, y (m), rcs (dBsm)
    mover_arrays: dict | None = None   # movers as arrays, built on first use


def _box_row(x, y, z0, z1, length, width, yaw) -> list[float]:
    return [x, y, z0, z1, length / 2.0, width / 2.0, math.cos(yaw), math.sin(yaw)]


def _ego_profile(rng, stationary: bool, duration: float):
    """Ego speed on a 10 ms grid from -0.5 s to duration + 0.5 s: smooth, 2-15 m/s, or zero."""
    t = np.arange(-0.5, duration + 0.5 + 1e-9, 0.01)
    v = np.zeros_like(t)
    if not stationary:
        cur = rng.uniform(2.0, 15.0)
        target = rng.uniform(2.0, 15.0)
        next_change = rng.uniform(3.0, 8.0)
        for i, ti in enumerate(t):
            if ti > next_change:
                target, next_change = rng.uniform(2.0, 15.0), ti + rng.uniform(3.0, 8.0)
            # first-order approach to the target, acceleration limited to comfortable values
            cur += float(np.clip((target - cur) / 2.0, -2.0, 1.5)) * 0.01
            v[i] = cur
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.01)])
    s -= np.interp(0.0, t, s)
    return t, s, v


def build_world(rng: np.random.Generator, stationary: bool, duration: float) -> World:
    """One procedural street scene; all geometry in the global frame (metres)."""
    ego_t, ego_s, ego_v = _ego_profile(rng, stationary, duration)
    s_lo, s_hi = -130.0, float(ego_s[-1]) + 270.0   # radar sees 250 m ahead; back radars ~70 m
    road = _make_road(rng, s_lo - 20.0, s_hi + 20.0)
    lw = rng.uniform(3.2, 3.7)
    nf, no = int(rng.integers(1, 3)), int(rng.integers(1, 3))   # lanes forward / oncoming
    park_r, park_l = rng.random() < 0.75, rng.random() < 0.6
    pw = 2.3
    edge_r = -(nf * lw + (pw if park_r else 0.3))   # road edge (kerb line), right side
    edge_l = no * lw + (pw if park_l else 0.3)
    ego_lane = int(rng.integers(nf))
    ego_d = -(ego_lane + 0.5) * lw

    boxes, kinds, ann = [], [], []

    def add(s, d, z0, z1, length, width, kind, yaw_off=0.0):
        x, y, h = road.at(s, d)
        boxes.append(_box_row(float(x), float(y), z0, z1, length, width, float(h) + yaw_off))
        kinds.append(kind)
        return len(boxes) - 1

    # intersections: gaps in kerbs, parking, façades on both sides
    n_int = int(rng.integers(0, 3))
    inters = [(rng.uniform(s_lo + 40, s_hi - 40), rng.uniform(12.0, 22.0)) for _ in range(n_int)]

    def in_gap(s, margin=0.0):
        return any(abs(s - c) < w / 2.0 + margin for c, w in inters)

    for side, edge, park in ((-1.0, edge_r, park_r), (1.0, edge_l, park_l)):
        # kerb: 0.15 m step, 6 m segments
        for s in np.arange(s_lo, s_hi, 6.0):
            if not in_gap(s + 3.0):
                add(s + 3.0, edge + side * 0.15, 0.0, 0.15, 6.0, 0.3, K_KERB)
        # parked cars, with gaps
        if park:
            s = s_lo
            while s < s_hi:
                if rng.random() < 0.18:
                    s += rng.uniform(5.0, 25.0)
                    continue
                big = rng.random() < 0.08
                length = rng.uniform(6.0, 9.0) if big else rng.uniform(3.9, 5.0)
                width = rng.uniform(2.2, 2.5) if big else rng.uniform(1.75, 2.0)
                height = rng.uniform(2.5, 3.2) if big else rng.uniform(1.4, 1.8)
                sc = s + length / 2.0
                if not in_gap(sc, length / 2.0):
                    yaw_off = 0.0 if rng.random() < 0.8 else math.pi
                    d = edge - side * (pw / 2.0 + rng.uniform(-0.15, 0.1))
                    i = add(sc, d, 0.0, height, length, width, K_TRUCK if big else K_CAR, yaw_off)
                    ann.append((i, "vehicle.truck" if big else "vehicle.car", "vehicle.parked"))
                s += length + rng.uniform(0.6, 2.5)
        elif rng.random() < 0.5:
            # guard rail stretch along the kerb instead of parking
            a = rng.uniform(s_lo, s_hi - 60)
            for s in np.arange(a, a + rng.uniform(40, 150), 4.0):
                if not in_gap(s):
                    add(s + 2.0, edge + side * 0.4, 0.3, 0.8, 4.0, 0.12, K_RAIL)
        walk = rng.uniform(2.0, 4.0)
        # poles and trees on the sidewalk
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:
            if not in_gap(s, 1.0):
                d = edge + side * rng.uniform(0.5, 1.0)
                if rng.random() < 0.55:
                    add(s, d, 0.0, rng.uniform(5.0, 9.0), 0.22, 0.22, K_POLE)
                else:
                    add(s, d, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
                    cw = rng.uniform(2.5, 5.0)
                    add(s, d, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
            s += rng.uniform(12.0, 40.0)
        def hedge(s0, length, off):
            """A hedge row along [s0, s0 + length] at `off` m beyond the kerb line, with gaps (gates, paths)."""
            a = s0
            while a < s0 + length - 1.0:
                seg = min(rng.uniform(4.0, 15.0), s0 + length - a)
                w = rng.uniform(0.6, 1.4)
                add(a + seg / 2.0, edge + side * (off + w / 2.0), 0.0, rng.uniform(0.8, 2.0), seg, w, K_HEDGE)
                a += seg + (rng.uniform(1.0, 3.0) if rng.random() < 0.4 else 0.0)

        # frontage: buildings at varying setbacks, some walls/fences with buildings behind, and
        # open stretches (lots, plazas, fields) where neither sensor finds anything to hit
        s = s_lo
        open_p = OPEN_FRONTAGE[int(rng.integers(len(OPEN_FRONTAGE)))]
        while s < s_hi:
            length = rng.uniform(10.0, 45.0)
            setback = walk + rng.uniform(3.0, 14.0)            # 5-18 m from the road edge
            gap = in_gap(s + length / 2.0, length / 2.0)
            if gap or rng.random() < open_p:
                if not gap and rng.random() < OPEN_HEDGE_P:
                    hedge(s, length, walk + rng.uniform(0.3, 3.0))
                s += length + rng.uniform(0.0, 3.0)
                continue
            r = rng.random()
            if r < 0.65:
                if rng.random() < HEDGE_P and setback > walk + 2.5:   # front garden
                    hedge(s, length, walk + rng.uniform(0.3, min(3.0, setback - walk - 1.5)))
                depth = rng.uniform(8.0, 25.0)
                add(s + length / 2.0, edge + side * (setback + depth / 2.0), 0.0, rng.uniform(4.0, 25.0),
                    length, depth, K_BUILDING)
            else:
                kind = K_WALL if r < 0.85 else K_FENCE
                top = rng.uniform(1.2, 3.0) if kind == K_WALL else rng.uniform(1.0, 2.0)
                thick = 0.3 if kind == K_WALL else 0.1
                add(s + length / 2.0, edge + side * setback, 0.0, top, length, thick, kind)
                if rng.random() < 0.7:
                    depth = rng.uniform(8.0, 20.0)
                    back = setback + rng.uniform(4.0, 15.0)
                    add(s + length / 2.0, edge + side * (back + depth / 2.0), 0.0, rng.uniform(4.0, 20.0),
                        length * rng.uniform(0.6, 1.0), depth, K_BUILDING)
            s += length + (rng.uniform(8.0, 20.0) if rng.random() < 0.15 else rng.uniform(0.0, 4.0))
        # barriers: a short row at the kerb
        if rng.random() < 0.3:
            a = rng.uniform(-20.0, float(ego_s[-1]) + 60.0)
            for j in range(int(rng.integers(2, 6))):
                i = add(a + j * 2.2, edge + side * 0.6, 0.0, 1.0, 2.0, 0.5, K_BARRIER)
                ann.append((i, "movable_object.barrier", ""))
        # buildings seen down the cross streets
        for c, w in inters:
            if rng.random() < 0.7:
                add(c, edge + side * rng.uniform(25.0, 45.0), 0.0, rng.uniform(5.0, 20.0), w * 0.8, 10.0, K_BUILDING)

    movers = []
    lanes = [(-(i + 0.5) * lw, 1.0) for i in range(nf)] + [((i + 0.5) * lw, -1.0) for i in range(no)]
    s_end = float(ego_s[-1])
    # oncoming traffic scales with scene length, so long scenes keep meeting vehicles
    n_on = int(rng.integers(3, 8) * max(1.0, duration / 5.0))
    n_veh = n_on + int(rng.integers(1, 4))
    stopped_lane = -1
    if no == 2 and rng.random() < 0.4:
        # a queue standing at a light in the outer oncoming lane (vehicle.stopped)
        stopped_lane = nf + 1
        a = rng.uniform(10.0, s_end + 60.0)
        for j in range(int(rng.integers(1, 3))):
            movers.append(Mover(a + j * 7.0, 0.0, lanes[stopped_lane][0], rng.uniform(4.0, 4.9),
                                rng.uniform(1.8, 2.0), rng.uniform(1.4, 1.7), K_CAR, "vehicle.car",
                                "vehicle.stopped", True))
    lane_speed = {}
    for li, (d, sgn) in enumerate(lanes):
        fast = li == ego_lane      # the ego lane's traffic pulls away ahead, so it never hits the ego
        lane_speed[li] = rng.uniform(15.5, 18.0) if fast else rng.uniform(5.0, 15.0)
    used: dict[int, list] = {}
    placed = 0
    for _ in range(6 * n_veh):
        if placed == n_veh:
            break
        # oncoming vehicles first (what the front radars see approaching), then same-direction ones
        li = nf + int(rng.integers(no)) if placed < n_on else int(rng.integers(nf))
        if li == stopped_lane:
            continue
        d, sgn = lanes[li]
        v = lane_speed[li] * sgn
        if li == ego_lane:
            s0 = rng.uniform(15.0, 80.0)
        elif sgn > 0:
            s0 = rng.uniform(-60.0, 120.0)
        else:
            # meet the ego at some time of the scene, 0-100 m ahead of it then
            tc = rng.uniform(0.0, duration)
            s0 = float(np.interp(tc, ego_t, ego_s)) + abs(v) * tc + rng.uniform(-10.0, 100.0)
        if any(abs(s0 - o) < 14.0 for o in used.get(li, [])):
            continue
        used.setdefault(li, []).append(s0)
        placed += 1
        r = rng.random()
        if r < 0.8:
            dims, kind, cat = (rng.uniform(4.0, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.4, 1.8)), K_CAR, "vehicle.car"
        elif r < 0.92:
            dims, kind, cat = (rng.uniform(6.0, 9.0), rng.uniform(2.3, 2.5), rng.uniform(2.8, 3.5)), K_TRUCK, "vehicle.truck"
        else:
            dims, kind, cat = (rng.uniform(10.5, 12.0), rng.uniform(2.5, 2.6), rng.uniform(3.0, 3.4)), K_TRUCK, "vehicle.bus.rigid"
        movers.append(Mover(s0, v, d, *dims, kind, cat, "vehicle.moving", sgn < 0))
    for _ in range(int(rng.integers(3, 10))):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = edge_l if side > 0 else edge_r
        standing = rng.random() < 0.3
        v = 0.0 if standing else rng.uniform(0.8, 1.6) * (1.0 if rng.random() < 0.5 else -1.0)
        movers.append(Mover(rng.uniform(-20.0, s_end + 60.0), v, edge + side * rng.uniform(1.3, 2.0),
                            rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.7), rng.uniform(1.5, 1.9), K_PED,
                            "human.pedestrian.adult", "pedestrian.standing" if standing else "pedestrian.moving",
                            v < 0))
    n_sc = int(rng.poisson((s_hi - s_lo) / SCATTER_SPACING))
    # road and pavement (kerb line to ~6 m beyond it)
    sx, sy, _ = road.at(rng.uniform(s_lo, s_hi, n_sc), rng.uniform(edge_r - 6.0, edge_l + 6.0, n_sc))
    scatter = np.stack([sx, sy, rng.uniform(-8.0, 2.0, n_sc)], 1)
    desc = (f"synthetic street, {nf}+{no} lanes, parking {'R' if park_r else ''}{'L' if park_l else ''}"
            f"{'-' if not (park_r or park_l) else ''}, {n_int} intersections, "
            f"{len(movers)} dynamic objects, " + ("ego stationary" if stationary else f"ego mean {ego_v.mean():.1f} m/s"))
    return World(road=road, static=np.asarray(boxes, np.float64).reshape(-1, 8), static_kind=np.asarray(kinds, np.int64),
                 static_ann=ann, movers=movers, ego_t=ego_t, ego_s=ego_s, ego_v=ego_v, ego_d=ego_d, description=desc,
                 scatter=scatter)


def dynamic_state(world: World, t: float):
    """Boxes (D, 8), kinds (D,) and global velocities (D, 2) m/s of the movers at time t (s)."""
    a = world.mover_arrays
    if a is None:
        ms = world.movers
        a = world.mover_arrays = {
            "s0": np.array([m.s0 for m in ms]), "v": np.array([m.v for m in ms]), "d": np.array([m.d for m in ms]),
            "l": np.array([m.length for m in ms]), "w": np.array([m.width for m in ms]),
            "h": np.array([m.height for m in ms]), "flip": np.array([m.flip for m in ms], bool),
            "kind": np.array([m.kind for m in ms], np.int64)}
    x, y, h = world.road.at(a["s0"] + a["v"] * t, a["d"])
    yaw = h + np.where(a["flip"], np.pi, 0.0)
    boxes = np.stack([x, y, np.zeros_like(x), a["h"], a["l"] / 2, a["w"] / 2, np.cos(yaw), np.sin(yaw)], -1)
    vel = np.stack([a["v"] * np.cos(h), a["v"] * np.sin(h)], -1)
    return boxes.reshape(-1, 8), a["kind"], vel.reshape(-1, 2)


def ego_state(world: World, t: float):
    """Ego at time t (s): 4x4 ego->global, global velocity (2,) m/s, yaw rate rad/s."""
    s = float(np.interp(t, world.ego_t, world.ego_s))
    v = float(np.interp(t, world.ego_t, world.ego_v))
    x, y, h = world.road.at(s, world.ego_d)
    h = float(h)
    T = np.eye(4)
    T[:3, :3] = _rotz(h)
    T[0, 3], T[1, 3] = float(x), float(y)
    return T, np.array([v * math.cos(h), v * math.sin(h)]), v * float(world.road.curvature(s))


# ---------------------------------------------------------------- sensors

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
    refl = np.where(hit == GROUND, 8.0, _KIND_TABLE[np.maximum(kinds[np.maximum(hit, 0)], 0), 0])
    inten = np.clip(np.round(refl * (0.3 + 0.7 * cos_inc) * rng.uniform(0.7, 1.3, len(idx))), 0, 255)
    r = t + rng.normal(0.0, 0.02, len(idx))
    pts = np.empty((len(idx), 5), np.float32)
    pts[:, :3] = _LIDAR_DIRS[idx] * r[:, None]
    pts[:, 3] = inten
    pts[:, 4] = _LIDAR_RING[idx]
    return pts, hit


_FAN = np.radians(RADAR_FAN_DEG)
_FAN_DIRS = np.stack([np.cos(_FAN), np.sin(_FAN), np.zeros_like(_FAN)], -1)
# ARS408 coverage: far scan +-9 deg to 250 m; near scan +-40 deg to 100 m (nuScenes radars
# report near-scan clusters that far) narrowing to 50 m at +-60 deg.
_FAN_RANGE = np.where(np.abs(RADAR_FAN_DEG) <= 9.0, 250.0,
                      np.where(np.abs(RADAR_FAN_DEG) <= 40.0, 100.0, 100.0 - 2.5 * (np.abs(RADAR_FAN_DEG) - 40.0)))
_DYN_STATIC = (np.array([1, 3, 4, 5]), np.array([0.61, 0.28, 0.10, 0.01]))
_DYN_CLUTTER = (np.array([3, 4, 1, 0]), np.array([0.40, 0.30, 0.20, 0.10]))


def _hash_unit(key: np.ndarray, salt: int) -> np.ndarray:
    """Integer keys -> uniform (0, 1), the same for the same key in every sweep (splitmix64)."""
    h = np.asarray(key).astype(np.uint64) + np.uint64((salt * 0x9E3779B97F4A7C15) % 2 ** 64)
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h = h ^ (h >> np.uint64(31))
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) / float(2 ** 53)


def _hash_normal(key: np.ndarray, salt: int) -> np.ndarray:
    """Integer keys -> standard normal, fixed per key (Box-Muller on two hashes)."""
    u1, u2 = _hash_unit(key, salt), _hash_unit(key, salt + 1)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def _pick(rng, values_probs, n):
    v, p = values_probs
    return v[rng.choice(len(v), size=n, p=p)]


def simulate_radar(boxes, kinds, vel, sensor_to_global, sensor_vel, gain_db, first_dynamic, rng, scatter=None):
    """One radar sweep (ARS408-like cluster list).

    boxes (N, 8) / kinds (N,) / vel (N, 2) global m/s; sensor_to_global 4x4; sensor_vel (2,)
    global m/s of the sensor; boxes from index first_dynamic on are movers (a still one is
    'stopped', dyn_prop 7). Returns the PCD record array (sensor frame: x forward, y left, m;
    velocities m/s in the sensor frame; z = 0) sorted by range, and the box id of each point
    (-1 for clutter and ghosts). scatter: (M, 3) road-surface scatterers, global x, y, rcs.
    """
    R2 = sensor_to_global[:2, :2]
    origin = sensor_to_global[:3, 3].copy()
    dirs_g = np.ascontiguousarray(_FAN_DIRS @ sensor_to_global[:3, :3].T)
    seen = np.flatnonzero(~np.isin(kinds, RADAR_TRANSPARENT))   # foliage: the radar looks through it
    t, hit, face = cast_rays(origin, dirs_g, _FAN_RANGE, np.ascontiguousarray(boxes[seen]), False, 720)
    hit = np.where(hit >= 0, seen[np.maximum(hit, 0)], hit)
    nray = len(t)
    ray = np.nonzero(hit >= 0)[0]
    b = hit[ray]
    r = t[ray]
    kt = _KIND_TABLE[kinds[b]]
    nrm = surface_normals(dirs_g[ray], b, face[ray], boxes)
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", nrm, dirs_g[ray])), 0.0, 1.0)
    ext = kt[:, 3] > 0
    # surfaces: scattering centres at fixed places, one per `spacing` m of each face (box-local
    # coordinate along the face), the ray nearest each centre sees it; none finer than the
    # azimuth resolution (clusters merge far away)
    bx = boxes[b]
    dx = origin[0] + r * dirs_g[ray, 0] - bx[:, 0]
    dy = origin[1] + r * dirs_g[ray, 1] - bx[:, 1]
    lx, ly = dx * bx[:, 6] + dy * bx[:, 7], -dx * bx[:, 7] + dy * bx[:, 6]
    fx = face[ray] == FACE_X
    u = np.where(fx, ly, lx)                                    # m along the face
    side = np.where(fx, 2 * (lx > 0), 1 + 2 * (ly > 0))         # which of the four faces
    spacing = kt[:, 3] * (CLUSTER_SPACING[0] + (CLUSTER_SPACING[1] - CLUSTER_SPACING[0]) * _hash_unit(b, 7))
    # moving vehicles split into more clusters: wheels and body separate in Doppler
    spacing = spacing * np.where(np.hypot(vel[b, 0], vel[b, 1]) > 0.4, 0.7, 1.0)
    cell = np.floor(u / np.maximum(spacing, 1e-6)).astype(np.int64)
    off_centre = np.abs(u - (cell + 0.5) * spacing)
    key = (b * 8 + side) * 100003 + cell
    order = np.lexsort((off_centre, key))
    first = np.zeros(len(b), bool)
    if len(b):
        first[order[np.r_[True, key[order][1:] != key[order][:-1]]]] = True
    sel_ext = ext & first
    # azimuth resolution: of two selected rays of one box closer than it, the later one merges
    min_gap = max(1, int(round(AZ_RESOLUTION_DEG / (RADAR_FAN_DEG[1] - RADAR_FAN_DEG[0]))))
    cand = np.flatnonzero(sel_ext)
    cand = cand[np.lexsort((ray[cand], b[cand]))]
    close = (b[cand][1:] == b[cand][:-1]) & (ray[cand][1:] - ray[cand][:-1] < min_gap)
    sel_ext[cand[1:][close]] = False
    # compact targets: `clusters` detections expected from all rays that hit the object
    nhits = np.bincount(b, minlength=len(boxes))[b]
    sel_pt = (~ext) & (rng.random(len(b)) < kt[:, 4] / np.maximum(nhits, 1))
    sel = sel_ext | sel_pt
    ray, b, r, kt, cos_inc, key = ray[sel], b[sel], r[sel], kt[sel], cos_inc[sel], np.where(ext[sel], key[sel], b[sel])
    z_fixed = _hash_normal(key, 11)
    z = RCS_PERSIST * z_fixed + math.sqrt(1.0 - RCS_PERSIST ** 2) * rng.standard_normal(len(b))
    rcs = kt[:, 1] + kt[:, 2] * z
    rcs = np.where(kt[:, 3] > 1.4, rcs + 10.0 * np.log10(np.maximum(cos_inc, 0.1)), rcs)  # specular walls
    az = _FAN[ray]
    far = (np.abs(az) <= np.radians(9.0)) & (r > 80.0)
    # radar equation: SNR falls 40 dB per decade of range; far scan has higher antenna gain
    snr = rcs - 40.0 * np.log10(np.maximum(r, 1.0) / R_REF) + np.where(far, 16.0, 0.0) + gain_db
    pd = 1.0 / (1.0 + np.exp(-(snr - 0.0) / 2.0))
    det = rng.random(len(b)) < pd
    ray, b, r, rcs, snr, az, key = ray[det], b[det], r[det], rcs[det], snr[det], az[det], key[det]
    ext_det = _KIND_TABLE[kinds[b], 3] > 1.4   # walls and façades make ghosts

    # returns from behind the first surface, weaker, same bearing: multipath off walls and
    # façades, and the road bounce under car bodies that lets the ARS408 see the next object
    ng = min(int(rng.poisson(GHOSTS_PER_SWEEP)), len(r))
    gi = rng.choice(len(r), size=ng, replace=False) if ng else np.zeros(0, np.int64)
    # the multipath geometry is fixed, so a scattering centre's ghost comes back at the same depth
    g_r = r[gi] + 1.0 + 19.0 * _hash_unit(key[gi], 13) + rng.normal(0.0, 0.3, ng)
    g_rcs = rcs[gi] - 4.0 - 8.0 * _hash_unit(key[gi], 17)
    # clutter in free space in front of the first surface (road surface, rain, side lobes)
    # more sensitive channels also raise more false alarms (about x2 per +6 dB)
    nc = int(rng.poisson(CLUTTER_PER_SWEEP * 2.0 ** (gain_db / 6.0)))
    ci = rng.integers(0, nray, nc)
    # false alarms arise near real reflectors (side lobes, multipath), rarely in open near field
    c_r = np.minimum(t[ci], 100.0) * rng.uniform(0.6, 0.98, nc)
    c_rcs = rng.uniform(-12.0, 1.0, nc)

    # persistent road-surface scatterers: visible (nearer than the first surface on their
    # bearing), in range and in the near field of view, each detected with SCATTER_PD
    if scatter is not None and len(scatter):
        loc = (scatter[:, :2] - origin[:2]) @ R2
        s_r = np.hypot(loc[:, 0], loc[:, 1])
        s_az = np.arctan2(loc[:, 1], loc[:, 0])
        fan_i = np.clip(np.round((np.degrees(s_az) - RADAR_FAN_DEG[0]) / (RADAR_FAN_DEG[1] - RADAR_FAN_DEG[0])),
                        0, nray - 1).astype(np.int64)
        vis = (np.abs(np.degrees(s_az)) <= RADAR_FAN_DEG[-1]) & (s_r < SCATTER_RANGE) & (s_r > 1.0) & (s_r < t[fan_i])
        vis &= rng.random(len(scatter)) < SCATTER_PD
        c_r = np.concatenate([c_r, s_r[vis]])
        c_rcs = np.concatenate([c_rcs, scatter[vis, 2]])
        ci = np.concatenate([ci, fan_i[vis]])
        c_az = np.concatenate([_FAN[ci[:nc]], s_az[vis]])
        nc = len(c_r)
    else:
        c_az = _FAN[ci]

    all_r = np.concatenate([r, g_r, c_r])
    all_az = np.concatenate([az, az[gi], c_az])
    all_rcs = np.concatenate([rcs, g_rcs, c_rcs])
    all_snr = np.concatenate([snr, g_rcs - 40.0 * np.log10(np.maximum(g_r, 1.0) / R_REF) + gain_db,
                              c_rcs - 40.0 * np.log10(np.maximum(c_r, 1.0) / R_REF)])
    all_b = np.concatenate([b, -np.ones(ng + nc, np.int64)])
    kind_of = np.concatenate([np.where(ext_det, 0, 1), np.full(ng, 2), np.full(nc, 3)])  # 0 ext 1 pt 2 ghost 3 clutter
    if len(all_r) > RADAR_MAX_POINTS:
        # the ARS408 reports at most 125 clusters: the strongest survive
        keep = np.sort(np.argsort(-all_snr, kind="stable")[:RADAR_MAX_POINTS])
        all_r, all_az, all_rcs, all_b, kind_of = all_r[keep], all_az[keep], all_rcs[keep], all_b[keep], kind_of[keep]
    n = len(all_r)
    # measurement noise: range 0.1-0.4 m, azimuth ~0.5-1 deg
    rn = all_r + rng.normal(0.0, 1.0, n) * (0.1 + 0.0015 * all_r)
    azn = all_az + rng.normal(0.0, 1.0, n) * np.radians(np.where(all_r > 70.0, 0.4, 0.8))
    ux, uy = np.cos(all_az), np.sin(all_az)          # line of sight, sensor frame
    u_g = np.stack([ux, uy], -1) @ R2.T              # line of sight, global frame
    v_t = np.where(all_b[:, None] >= 0, vel[np.maximum(all_b, 0)], 0.0)
    vr_comp = np.einsum("ij,ij->i", v_t, u_g)
    vr_raw = vr_comp - u_g @ sensor_vel
    vr_comp = vr_comp + rng.normal(0.0, 0.08, n)
    vr_raw = vr_raw + rng.normal(0.0, 0.08, n)
    speed = np.hypot(v_t[:, 0], v_t[:, 1])
    dyn = _pick(rng, _DYN_STATIC, n)
    moving = speed > 0.4
    cosang = np.where(moving, vr_comp / np.maximum(speed, 1e-6), 0.0)
    dyn = np.where(moving, np.where(cosang < -0.7, 2, np.where(cosang > 0.7, 0, 6)), dyn)
    # the ARS408 often calls a mover "crossing" when its clusters' Doppler is split (wheels, body)
    dyn = np.where(moving & (dyn == 0) & (rng.random(n) < 0.2), 6, dyn)
    stopped = (all_b >= 0) & (kinds[np.maximum(all_b, 0)] == K_CAR) & (speed <= 0.4) & (all_b >= first_dynamic)
    dyn = np.where(stopped, 7, dyn)
    dyn = np.where(kind_of == 3, _pick(rng, _DYN_CLUTTER, n), dyn)

    rec = np.zeros(n, PCD_DTYPE)
    rec["x"], rec["y"] = rn * np.cos(azn), rn * np.sin(azn)
    rec["dyn_prop"] = dyn
    rec["rcs"] = np.round(np.clip(all_rcs, -64.0, 63.5) * 2.0) / 2.0
    rec["vx"], rec["vy"] = vr_raw * ux, vr_raw * uy
    rec["vx_comp"], rec["vy_comp"] = vr_comp * ux, vr_comp * uy
    rec["is_quality_valid"] = 1
    rec["ambig_state"] = rng.choice([3, 0, 1, 2], size=n, p=[0.88, 0.08, 0.03, 0.01])
    rec["invalid_state"] = rng.choice([0, 4, 7, 11, 9, 16], size=n, p=[0.84, 0.05, 0.04, 0.03, 0.02, 0.02])
    base = np.clip(19 + (rn > 40.0) + (rn > 90.0) + (rng.random(n) < 0.2), 19, 22)
    rec["x_rms"] = base
    rec["y_rms"] = np.clip(base + (rng.random(n) < 0.3), 19, 22)
    rec["vx_rms"] = np.clip(16 + (rn > 60.0) + (rng.random(n) < 0.2), 16, 19)
    rec["vy_rms"] = np.clip(16 + (rn > 60.0) + (rng.random(n) < 0.25), 16, 19)
    rec["pdh0"] = rng.choice([1, 3, 6], size=n, p=[0.55, 0.33, 0.12])
    order = np.argsort(np.hypot(rec["x"], rec["y"]), kind="stable")
    rec = rec[order]
    rec["id"] = np.arange(n)
    return rec, all_b[order]


def write_pcd(path, rec: np.ndarray) -> None:
    """Binary PCD v0.7 with the 18 nuScenes radar fields, header as in the real files."""
    n = len(rec)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              "FIELDS " + " ".join(f for f, _ in PCD_FIELDS) + "\n"
              "SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1\n"
              "TYPE F F F I I F F F F F I I I I I I I I\n"
              "COUNT 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.astype(PCD_DTYPE, copy=False).tobytes())


# ---------------------------------------------------------------- one scene -> tables + files

def _sweep_times(rng, hz: float, t_lo: float, t_hi: float, phase: float, jitter_s: float) -> np.ndarray:
    """Sweep times (s) in [t_lo, t_hi] at rate hz, starting at phase, with small timing jitter."""
    period = 1.0 / hz
    n0 = math.floor((t_lo - phase) / period)
    k = np.arange(n0, math.ceil((t_hi - phase) / period) + 1)
    t = phase + k * period + rng.uniform(-jitter_s, jitter_s, len(k))
    return t[(t >= t_lo) & (t <= t_hi)]


def _visibility(n_pts: int, box: np.ndarray, origin: np.ndarray) -> str:
    """Visibility token from lidar points against the count an unoccluded box would get."""
    dx, dy = box[0] - origin[0], box[1] - origin[1]
    r = max(math.hypot(dx, dy), 1.0)
    phi = math.atan2(dy, dx) - math.atan2(box[7], box[6])
    w_app = abs(2 * box[4] * math.sin(phi)) + abs(2 * box[5] * math.cos(phi))
    h_app = min(box[3], origin[2]) + max(0.0, box[3] - origin[2]) * 0.3
    expected = w_app * h_app / (r * r * (2 * math.pi / LIDAR_AZ_STEPS) * math.radians(1.33))
    f = n_pts / max(expected, 1.0)
    return "1" if f < 0.4 else "2" if f < 0.6 else "3" if f < 0.8 else "4"


def _scene(out: Path, seed: int, index: int, duration: float, calib_tokens: dict, tables: dict) -> None:
    """Simulate scene `index` and append its records to `tables`; writes the sensor files under out."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    world = build_world(rng, is_stationary_scene(seed, index), duration)
    tok = lambda kind, i: _token(seed, index, kind, i)  # noqa: E731
    epoch = EPOCH_US + index * SCENE_SPACING_US
    logfile = f"n000-synth-s{seed}-{index:04d}"
    log_token = tok("log", 0)
    tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": "n000",
                          "date_captured": "2020-09-13", "location": "synth-town"})

    n_samples = max(1, int(round(duration * SAMPLE_HZ))) + 1
    n_lidar = (n_samples - 1) * int(round(LIDAR_HZ / SAMPLE_HZ)) + 1
    t_lidar = np.arange(n_lidar) / LIDAR_HZ + np.concatenate([[0.0], rng.uniform(-3e-4, 3e-4, n_lidar - 1)])
    sample_t = t_lidar[:: int(round(LIDAR_HZ / SAMPLE_HZ))]
    t_last = float(sample_t[-1])
    times = {"LIDAR_TOP": t_lidar}
    for ch in RADAR_CHANNELS:
        times[ch] = _sweep_times(rng, RADAR_HZ, -0.5 / RADAR_HZ, t_last + 0.5 / RADAR_HZ,
                                 rng.uniform(0.0, 1.0 / RADAR_HZ), 1e-3)
    # microsecond timestamps; times are re-derived from them so files and poses agree exactly
    stamps = {ch: epoch + np.round(t * 1e6).astype(np.int64) for ch, t in times.items()}
    sample_stamps = stamps["LIDAR_TOP"][:: int(round(LIDAR_HZ / SAMPLE_HZ))]
    sample_tokens = [tok("sample", i) for i in range(n_samples)]
    scene_token = tok("scene", 0)
    for i, st in enumerate(sample_stamps):
        tables["sample"].append({"token": sample_tokens[i], "timestamp": int(st), "scene_token": scene_token,
                                 "prev": sample_tokens[i - 1] if i else "",
                                 "next": sample_tokens[i + 1] if i + 1 < n_samples else ""})
    tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_samples,
                            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                            "name": f"scene-{index:04d}", "description": world.description})

    n_static = len(world.static)
    ann_objects = [(i, cat, att) for i, cat, att in world.static_ann] + \
                  [(n_static + j, m.category, m.attribute) for j, m in enumerate(world.movers)]
    ann_boxes = np.array([i for i, _, _ in ann_objects], np.int64)
    # per sample: box id -> lidar / radar point counts of the keyframe sweeps
    lidar_counts = [None] * n_samples
    radar_counts = [np.zeros(n_static + len(world.movers), np.int64) for _ in range(n_samples)]
    key_pose = [None] * n_samples

    for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
        folder = "LIDAR_TOP" if ch == "LIDAR_TOP" else ch
        ts = stamps[ch]
        key_of = {}   # sweep index -> sample index for keyframes
        for si, st in enumerate(sample_stamps):
            key_of[int(np.argmin(np.abs(ts - st)))] = si
        nearest = np.abs(ts[:, None] - sample_stamps[None, :]).argmin(1)
        calib = _calib_matrix(ch)
        sd_tokens = [tok(f"sd/{ch}", i) for i in range(len(ts))]
        for i, st in enumerate(ts):
            t = (int(st) - epoch) * 1e-6
            ego_T, ego_v, yaw_rate = ego_state(world, t)
            dyn_boxes, dyn_kinds, dyn_vel = dynamic_state(world, t)
            boxes = np.ascontiguousarray(np.concatenate([world.static, dyn_boxes]))
            kinds = np.concatenate([world.static_kind, dyn_kinds])
            s2g = ego_T @ calib
            is_key = i in key_of
            name = f"{logfile}__{ch}__{int(st)}" + (".pcd.bin" if ch == "LIDAR_TOP" else ".pcd")
            rel = f"{'samples' if is_key else 'sweeps'}/{folder}/{name}"
            if ch == "LIDAR_TOP":
                pts, hit = simulate_lidar(boxes, kinds, s2g, rng)
                pts.tofile(out / rel)
                if is_key:
                    lidar_counts[key_of[i]] = np.bincount(hit[hit >= 0], minlength=len(boxes))
                    key_pose[key_of[i]] = s2g[:3, 3].copy()
            else:
                vel = np.concatenate([np.zeros((n_static, 2)), dyn_vel])
                lever = s2g[:2, 3] - ego_T[:2, 3]
                sensor_vel = ego_v + yaw_rate * np.array([-lever[1], lever[0]])
                rec, pb = simulate_radar(boxes, kinds, vel, s2g, sensor_vel, RADAR_GAIN_DB[ch], n_static, rng,
                                         world.scatter)
                write_pcd(out / rel, rec)
                if is_key:
                    radar_counts[key_of[i]] += np.bincount(pb[pb >= 0], minlength=len(boxes))
            tables["ego_pose"].append({"token": sd_tokens[i], "timestamp": int(st),
                                       "rotation": [float(v) for v in _quat_z(math.atan2(ego_T[1, 0], ego_T[0, 0]))],
                                       "translation": [float(ego_T[0, 3]), float(ego_T[1, 3]), 0.0]})
            tables["sample_data"].append({
                "token": sd_tokens[i], "sample_token": sample_tokens[key_of.get(i, int(nearest[i]))],
                "ego_pose_token": sd_tokens[i], "calibrated_sensor_token": calib_tokens[ch],
                "timestamp": int(st), "fileformat": "pcd", "is_key_frame": bool(is_key), "height": 0, "width": 0,
                "filename": rel, "prev": sd_tokens[i - 1] if i else "",
                "next": sd_tokens[i + 1] if i + 1 < len(ts) else ""})

    # annotations: movable objects within 70 m of the ego at each keyframe
    inst_anns: dict[int, list] = {}
    ann_records = {}
    for si, st in enumerate(sample_stamps):
        t = (int(st) - epoch) * 1e-6
        dyn_boxes, _, _ = dynamic_state(world, t)
        boxes = np.concatenate([world.static, dyn_boxes])
        origin = key_pose[si]
        near = np.hypot(boxes[ann_boxes, 0] - origin[0], boxes[ann_boxes, 1] - origin[1]) < 70.0
        for oi in np.nonzero(near)[0]:
            bi, cat, att = ann_objects[oi]
            bx = boxes[bi]
            n_l, n_r = int(lidar_counts[si][bi]), int(radar_counts[si][bi])
            atok = tok("ann", oi * 10_000 + si)
            inst_anns.setdefault(oi, []).append(atok)
            ann_records[atok] = {
                "token": atok, "sample_token": sample_tokens[si], "instance_token": tok("instance", oi),
                "visibility_token": _visibility(n_l, bx, origin),
                "attribute_tokens": [ATTRIBUTES[att]] if att else [],
                "translation": [round(float(bx[0]), 4), round(float(bx[1]), 4), round(float((bx[2] + bx[3]) / 2), 4)],
                "size": [round(float(2 * bx[5]), 3), round(float(2 * bx[4]), 3), round(float(bx[3] - bx[2]), 3)],
                "rotation": [float(v) for v in _quat_z(math.atan2(bx[7], bx[6]))],
                "num_lidar_pts": n_l, "num_radar_pts": n_r, "prev": "", "next": ""}
    for oi in sorted(inst_anns):
        chain = inst_anns[oi]
        for j, atok in enumerate(chain):
            ann_records[atok]["prev"] = chain[j - 1] if j else ""
            ann_records[atok]["next"] = chain[j + 1] if j + 1 < len(chain) else ""
            tables["sample_annotation"].append(ann_records[atok])
        tables["instance"].append({"token": tok("instance", oi), "category_token": CATEGORIES[ann_objects[oi][1]][0],
                                   "nbr_annotations": len(chain), "first_annotation_token": chain[0],
                                   "last_annotation_token": chain[-1]})


_TABLES = ("log", "scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance")


def _scene_tables(tmp: Path, seed: int, index: int, duration: float, calib_tokens: dict) -> dict:
    """One scene's files under tmp; returns its table records (a worker process's unit of work)."""
    tables = {name: [] for name in _TABLES}
    _scene(tmp, seed, index, duration, calib_tokens, tables)
    return tables


def write_synth(out: Path, scenes: int = 24, seed: int = 0, version: str = "v1.0-synth", duration: float = 20.0,
                overwrite: bool = False, progress: Callable[[int, int], None] | None = None, workers: int = 1) -> Path:
    """Write a synthetic nuScenes dataroot with `scenes` scenes of `duration` s at `out`; returns out.

    Atomic: everything is written into a temporary folder beside `out`, which replaces `out`
    only when complete. Same (scenes, seed, version, duration) -> byte-identical files, for any
    number of `workers` (scene i draws only from its own seed; tables are joined in scene order).
    """
    out = Path(out)
    if isinstance(scenes, bool) or not isinstance(scenes, (int, np.integer)) or scenes < 1:
        raise DataError(f"--scenes: got {scenes!r}, expected an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise DataError(f"--seed: got {seed!r}, expected an integer >= 0")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise DataError(f"--duration: got {duration!r}, expected a number of seconds > 0")
    if not version or "/" in version or version.startswith("."):
        raise DataError(f"--version: got {version!r}, expected a folder name such as v1.0-synth")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise DataError(f"--workers: got {workers!r}, expected an integer >= 1")
    if out.exists() and not overwrite:
        raise DataError(f"{out}: already exists; pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise DataError(f"{out.parent}: parent folder of --out " +
                        ("is a file, not a folder" if out.parent.exists() else "does not exist"))
    scenes, seed, duration = int(scenes), int(seed), float(duration)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        if progress is not None:
            progress(0, scenes)
        for sub in ("samples", "sweeps"):
            for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
                (tmp / sub / ch).mkdir(parents=True)
        (tmp / "maps").mkdir()
        (tmp / version).mkdir()
        calib_tokens = {ch: _token(seed, -1, "calibrated_sensor", i) for i, ch in enumerate(CALIB)}
        one = partial(_scene_tables, tmp, seed, duration=duration, calib_tokens=calib_tokens)
        per_scene = []
        parallel = workers > 1 and scenes > 1
        with ProcessPoolExecutor(max_workers=min(int(workers), scenes)) if parallel else nullcontext() as pool:
            for t in (pool.map(one, range(scenes)) if parallel else map(one, range(scenes))):  # scene order
                per_scene.append(t)
                if progress is not None:
                    progress(len(per_scene), scenes)
        tables = {name: [r for t in per_scene for r in t[name]] for name in _TABLES}
        map_token = _token(seed, -1, "map", 0)
        (tmp / "maps" / f"{map_token}.png").write_bytes(_PNG_1x1)
        tables["map"] = [{"token": map_token, "log_tokens": [r["token"] for r in tables["log"]],
                          "category": "semantic_prior", "filename": f"maps/{map_token}.png"}]
        tables["sensor"] = [{"token": tok, "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "radar"}
                            for ch, tok in SENSORS.items()]
        tables["calibrated_sensor"] = [{"token": calib_tokens[ch], "sensor_token": SENSORS[ch],
                                        "translation": list(t), "rotation": list(q), "camera_intrinsic": []}
                                       for ch, (t, q) in CALIB.items()]
        tables["attribute"] = [{"token": tok, "name": name, "description": ""} for name, tok in ATTRIBUTES.items()]
        tables["visibility"] = [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY]
        tables["category"] = [{"token": tok, "name": name, "index": idx, "description": d}
                              for name, (tok, idx, d) in CATEGORIES.items()]
        for name, recs in tables.items():
            with open(tmp / version / f"{name}.json", "w") as f:
                json.dump(recs, f, sort_keys=True, indent=0)
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, trash / "old")
            os.rename(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# ---------------------------------------------------------------- realism statistics

RANGE_BINS = (0.0, 25.0, 50.0, 100.0, 250.0)   # radar range histogram edges (m, sensor frame)


def synth_stats(dataroot, version, keyframes_only: bool = True) -> dict:
    """Sensor statistics of a dataroot, over keyframes (or all sweeps).

    lidar_points: mean points per LIDAR_TOP sweep; radar_points: channel -> mean points per
    sweep (unfiltered); dyn_prop: fractions of dyn_prop 0..7 over all radar points;
    radar_range: fractions of radar points per RANGE_BINS bin (range in the sensor frame).
    """
    idx = NuScenesIndex(dataroot, version)
    n_lidar, radar_n, radar_pts = [], {ch: [] for ch in RADAR_CHANNELS}, []
    for name in idx.scene_names:
        sc = idx.scene(name)
        for ch, sweeps in sc.sweeps.items():
            for sw in sweeps:
                if keyframes_only and not sw.is_key_frame:
                    continue
                if ch == "LIDAR_TOP":
                    n_lidar.append(len(read_lidar(sw.path)))
                elif ch in radar_n:
                    p = read_radar(sw.path)
                    radar_n[ch].append(len(p))
                    radar_pts.append(p[:, [RADAR_COL["x"], RADAR_COL["y"], RADAR_COL["dyn_prop"]]])
    pts = np.concatenate(radar_pts) if radar_pts else np.zeros((0, 3), np.float32)
    total = max(len(pts), 1)
    dyn = np.bincount(pts[:, 2].astype(np.int64).clip(0, 7), minlength=8)[:8] / total
    rng_hist = np.histogram(np.hypot(pts[:, 0], pts[:, 1]), bins=RANGE_BINS)[0] / total
    return {"lidar_points": float(np.mean(n_lidar)) if n_lidar else 0.0,
            "radar_points": {ch: float(np.mean(v)) if v else 0.0 for ch, v in radar_n.items()},
            "dyn_prop": [float(v) for v in dyn],
            "radar_range": [float(v) for v in rng_hist],
            "range_bins": list(RANGE_BINS),
            "n_lidar_sweeps": len(n_lidar), "n_radar_sweeps": sum(len(v) for v in radar_n.values())}


def compare_stats(synth: dict, real: dict) -> list[tuple[str, float, float, float]]:
    """Rows (quantity, synth, real, synth / real) for every statistic of synth_stats."""
    rows = [("lidar points/sweep", synth["lidar_points"], real["lidar_points"])]
    rows += [(f"radar points/sweep {ch}", synth["radar_points"][ch], real["radar_points"][ch]) for ch in RADAR_CHANNELS]
    rows += [(f"dyn_prop={k} fraction", synth["dyn_prop"][k], real["dyn_prop"][k]) for k in range(8)]
    b = synth["range_bins"]
    rows += [(f"radar range {b[k]:g}-{b[k + 1]:g} m fraction", synth["radar_range"][k], real["radar_range"][k])
             for k in range(len(b) - 1)]
    return [(q, float(s), float(r), float(s / r) if r > 0 else float("inf") if s > 0 else 1.0) for q, s, r in rows]
