"""The procedural street world: road, lots, scenery and movers, in the global frame (metres, z up).

Each scene is a curved street (lanes, kerbs, parking strips with parked cars, façades, walls,
fences, hedges, guard rails, poles, trees, intersections) with moving vehicles and pedestrians,
and an ego vehicle driving along it. Geometry is a (N, 8) box array (labelgen.synth.cast).
Every draw comes from the scene's generator, in a fixed order: same generator, same world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import yaw_transform

# Box kinds: world object classes (the sensor models give each kind its reflectivity and RCS).
(K_BUILDING, K_WALL, K_FENCE, K_RAIL, K_KERB, K_POLE, K_TRUNK, K_CANOPY, K_CAR, K_TRUCK, K_PED, K_BARRIER,
 K_HEDGE) = range(13)
N_KINDS = 13

# Share of frontage left open on a side of the street, one value drawn per side and scene.
OPEN_FRONTAGE = (0.2, 0.5, 0.8, 1.0)
# Hedges and shrubs: the lidar sees foliage, the radar sees through it (to the façade behind),
# so no number of aggregated sweeps shows them to ray tracing. Chance per frontage stretch.
HEDGE_P = 0.45                # in front of a building (front garden)
OPEN_HEDGE_P = 0.5            # along an open stretch (park, field, lot edge)
# Most radar "clutter" over a road is not random: manholes, drains, joints and cat's eyes sit
# below the lidar height band (so the labels call them free) and return again sweep after sweep.
SCATTER_SPACING = 3.0         # m of road per road-surface scatterer (mean)
PARK_WIDTH = 2.3              # m, parking strip


def stationary_offset(seed: int) -> int:
    """Scenes with index % 10 == this value have a standing ego (one in every ten consecutive)."""
    return int(np.random.default_rng([seed, 0x57A7]).integers(10))


def is_stationary_scene(seed: int, index: int) -> bool:
    return index % 10 == stationary_offset(seed)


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
    static: np.ndarray          # (N, 8) boxes, see labelgen.synth.cast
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


@dataclass
class _Street:
    """The street being laid out: its road, cross-section and the static boxes placed so far."""

    rng: np.random.Generator
    road: Road
    s_lo: float
    s_hi: float
    lw: float                   # lane width (m)
    nf: int                     # lanes forward
    no: int                     # lanes oncoming
    park_r: bool
    park_l: bool
    edge_r: float               # road edge (kerb line) offsets (m, left positive)
    edge_l: float
    ego_lane: int
    inters: list = field(default_factory=list)   # (centre s, width) of intersections
    boxes: list = field(default_factory=list)
    kinds: list = field(default_factory=list)
    ann: list = field(default_factory=list)

    def add(self, s, d, z0, z1, length, width, kind, yaw_off=0.0) -> int:
        x, y, h = self.road.at(s, d)
        self.boxes.append(_box_row(float(x), float(y), z0, z1, length, width, float(h) + yaw_off))
        self.kinds.append(kind)
        return len(self.boxes) - 1

    def in_gap(self, s, margin=0.0) -> bool:
        return any(abs(s - c) < w / 2.0 + margin for c, w in self.inters)

    def hedge(self, edge, side, s0, length, off) -> None:
        """A hedge row along [s0, s0 + length] at `off` m beyond the kerb line, with gaps (gates, paths)."""
        rng = self.rng
        a = s0
        while a < s0 + length - 1.0:
            seg = min(rng.uniform(4.0, 15.0), s0 + length - a)
            w = rng.uniform(0.6, 1.4)
            self.add(a + seg / 2.0, edge + side * (off + w / 2.0), 0.0, rng.uniform(0.8, 2.0), seg, w, K_HEDGE)
            a += seg + (rng.uniform(1.0, 3.0) if rng.random() < 0.4 else 0.0)


def _lay_street(rng, ego_s) -> _Street:
    """Road, lanes, parking sides, ego lane and intersections, drawn in this order."""
    s_lo, s_hi = -130.0, float(ego_s[-1]) + 270.0   # radar sees 250 m ahead; back radars ~70 m
    road = _make_road(rng, s_lo - 20.0, s_hi + 20.0)
    lw = rng.uniform(3.2, 3.7)
    nf, no = int(rng.integers(1, 3)), int(rng.integers(1, 3))   # lanes forward / oncoming
    park_r, park_l = rng.random() < 0.75, rng.random() < 0.6
    edge_r = -(nf * lw + (PARK_WIDTH if park_r else 0.3))
    edge_l = no * lw + (PARK_WIDTH if park_l else 0.3)
    st = _Street(rng, road, s_lo, s_hi, lw, nf, no, park_r, park_l, edge_r, edge_l, int(rng.integers(nf)))
    # intersections: gaps in kerbs, parking, façades on both sides
    n_int = int(rng.integers(0, 3))
    st.inters = [(rng.uniform(s_lo + 40, s_hi - 40), rng.uniform(12.0, 22.0)) for _ in range(n_int)]
    return st


def _kerb_and_parking(st: _Street, side: float, edge: float, park: bool) -> None:
    """Kerb (0.15 m step, 6 m segments), then parked cars with gaps, or else maybe a guard rail."""
    rng = st.rng
    for s in np.arange(st.s_lo, st.s_hi, 6.0):
        if not st.in_gap(s + 3.0):
            st.add(s + 3.0, edge + side * 0.15, 0.0, 0.15, 6.0, 0.3, K_KERB)
    if park:
        s = st.s_lo
        while s < st.s_hi:
            if rng.random() < 0.18:
                s += rng.uniform(5.0, 25.0)
                continue
            big = rng.random() < 0.08
            length = rng.uniform(6.0, 9.0) if big else rng.uniform(3.9, 5.0)
            width = rng.uniform(2.2, 2.5) if big else rng.uniform(1.75, 2.0)
            height = rng.uniform(2.5, 3.2) if big else rng.uniform(1.4, 1.8)
            sc = s + length / 2.0
            if not st.in_gap(sc, length / 2.0):
                yaw_off = 0.0 if rng.random() < 0.8 else math.pi
                d = edge - side * (PARK_WIDTH / 2.0 + rng.uniform(-0.15, 0.1))
                i = st.add(sc, d, 0.0, height, length, width, K_TRUCK if big else K_CAR, yaw_off)
                st.ann.append((i, "vehicle.truck" if big else "vehicle.car", "vehicle.parked"))
            s += length + rng.uniform(0.6, 2.5)
    elif rng.random() < 0.5:
        # guard rail stretch along the kerb instead of parking
        a = rng.uniform(st.s_lo, st.s_hi - 60)
        for s in np.arange(a, a + rng.uniform(40, 150), 4.0):
            if not st.in_gap(s):
                st.add(s + 2.0, edge + side * 0.4, 0.3, 0.8, 4.0, 0.12, K_RAIL)


def _sidewalk(st: _Street, edge: float, side: float) -> None:
    """Poles and trees (trunk and canopy) on the sidewalk."""
    rng = st.rng
    s = st.s_lo + rng.uniform(0, 20)
    while s < st.s_hi:
        if not st.in_gap(s, 1.0):
            d = edge + side * rng.uniform(0.5, 1.0)
            if rng.random() < 0.55:
                st.add(s, d, 0.0, rng.uniform(5.0, 9.0), 0.22, 0.22, K_POLE)
            else:
                st.add(s, d, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
                cw = rng.uniform(2.5, 5.0)
                st.add(s, d, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
        s += rng.uniform(12.0, 40.0)


def _lot(st: _Street, edge: float, side: float, s: float, length: float, setback: float, walk: float) -> None:
    """One built lot: a building (maybe behind a front-garden hedge), or a wall/fence with maybe a building behind."""
    rng = st.rng
    r = rng.random()
    if r < 0.65:
        if rng.random() < HEDGE_P and setback > walk + 2.5:   # front garden
            st.hedge(edge, side, s, length, walk + rng.uniform(0.3, min(3.0, setback - walk - 1.5)))
        depth = rng.uniform(8.0, 25.0)
        st.add(s + length / 2.0, edge + side * (setback + depth / 2.0), 0.0, rng.uniform(4.0, 25.0),
               length, depth, K_BUILDING)
    else:
        kind = K_WALL if r < 0.85 else K_FENCE
        top = rng.uniform(1.2, 3.0) if kind == K_WALL else rng.uniform(1.0, 2.0)
        thick = 0.3 if kind == K_WALL else 0.1
        st.add(s + length / 2.0, edge + side * setback, 0.0, top, length, thick, kind)
        if rng.random() < 0.7:
            depth = rng.uniform(8.0, 20.0)
            back = setback + rng.uniform(4.0, 15.0)
            st.add(s + length / 2.0, edge + side * (back + depth / 2.0), 0.0, rng.uniform(4.0, 20.0),
                   length * rng.uniform(0.6, 1.0), depth, K_BUILDING)


def _frontage(st: _Street, edge: float, side: float, walk: float) -> None:
    """Buildings at varying setbacks, walls/fences with buildings behind, and open stretches
    (lots, plazas, fields) where neither sensor finds anything to hit."""
    rng = st.rng
    s = st.s_lo
    open_p = OPEN_FRONTAGE[int(rng.integers(len(OPEN_FRONTAGE)))]
    while s < st.s_hi:
        length = rng.uniform(10.0, 45.0)
        setback = walk + rng.uniform(3.0, 14.0)            # 5-18 m from the road edge
        gap = st.in_gap(s + length / 2.0, length / 2.0)
        if gap or rng.random() < open_p:
            if not gap and rng.random() < OPEN_HEDGE_P:
                st.hedge(edge, side, s, length, walk + rng.uniform(0.3, 3.0))
            s += length + rng.uniform(0.0, 3.0)
            continue
        _lot(st, edge, side, s, length, setback, walk)
        s += length + (rng.uniform(8.0, 20.0) if rng.random() < 0.15 else rng.uniform(0.0, 4.0))


def _street_side(st: _Street, side: float, edge: float, park: bool, ego_end: float) -> None:
    """Everything static on one side of the street, in draw order."""
    rng = st.rng
    _kerb_and_parking(st, side, edge, park)
    walk = rng.uniform(2.0, 4.0)
    _sidewalk(st, edge, side)
    _frontage(st, edge, side, walk)
    # barriers: a short row at the kerb
    if rng.random() < 0.3:
        a = rng.uniform(-20.0, ego_end + 60.0)
        for j in range(int(rng.integers(2, 6))):
            i = st.add(a + j * 2.2, edge + side * 0.6, 0.0, 1.0, 2.0, 0.5, K_BARRIER)
            st.ann.append((i, "movable_object.barrier", ""))
    # buildings seen down the cross streets
    for c, w in st.inters:
        if rng.random() < 0.7:
            st.add(c, edge + side * rng.uniform(25.0, 45.0), 0.0, rng.uniform(5.0, 20.0), w * 0.8, 10.0, K_BUILDING)


def _vehicles(st: _Street, ego_t, ego_s, duration: float) -> list:
    """A standing queue (maybe), then oncoming and same-direction traffic in their lanes."""
    rng, nf, no, lw = st.rng, st.nf, st.no, st.lw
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
    # the ego lane's traffic pulls away ahead, so it never hits the ego
    lane_speed = {li: rng.uniform(15.5, 18.0) if li == st.ego_lane else rng.uniform(5.0, 15.0)
                  for li in range(len(lanes))}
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
        s0 = _vehicle_start(rng, li == st.ego_lane, sgn, v, ego_t, ego_s, duration)
        if any(abs(s0 - o) < 14.0 for o in used.get(li, [])):
            continue
        used.setdefault(li, []).append(s0)
        placed += 1
        movers.append(_vehicle(rng, s0, v, d, sgn < 0))
    return movers


def _vehicle_start(rng, ego_lane: bool, sgn: float, v: float, ego_t, ego_s, duration: float) -> float:
    """Arc length at t = 0 of a new vehicle in its lane."""
    if ego_lane:
        return rng.uniform(15.0, 80.0)
    if sgn > 0:
        return rng.uniform(-60.0, 120.0)
    # meet the ego at some time of the scene, 0-100 m ahead of it then
    tc = rng.uniform(0.0, duration)
    return float(np.interp(tc, ego_t, ego_s)) + abs(v) * tc + rng.uniform(-10.0, 100.0)


def _vehicle(rng, s0: float, v: float, d: float, flip: bool) -> Mover:
    """A car (80 %), truck (12 %) or bus (8 %) with nuScenes-typical dimensions (m)."""
    r = rng.random()
    if r < 0.8:
        dims, kind, cat = (rng.uniform(4.0, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.4, 1.8)), K_CAR, "vehicle.car"
    elif r < 0.92:
        dims, kind, cat = (rng.uniform(6.0, 9.0), rng.uniform(2.3, 2.5), rng.uniform(2.8, 3.5)), K_TRUCK, "vehicle.truck"
    else:
        dims, kind, cat = (rng.uniform(10.5, 12.0), rng.uniform(2.5, 2.6), rng.uniform(3.0, 3.4)), K_TRUCK, "vehicle.bus.rigid"
    return Mover(s0, v, d, *dims, kind, cat, "vehicle.moving", flip)


def _pedestrians(st: _Street, s_end: float) -> list:
    """3-9 pedestrians on the sidewalks, 30 % standing, the others walking 0.8-1.6 m/s."""
    rng = st.rng
    movers = []
    for _ in range(int(rng.integers(3, 10))):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.edge_l if side > 0 else st.edge_r
        standing = rng.random() < 0.3
        v = 0.0 if standing else rng.uniform(0.8, 1.6) * (1.0 if rng.random() < 0.5 else -1.0)
        movers.append(Mover(rng.uniform(-20.0, s_end + 60.0), v, edge + side * rng.uniform(1.3, 2.0),
                            rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.7), rng.uniform(1.5, 1.9), K_PED,
                            "human.pedestrian.adult", "pedestrian.standing" if standing else "pedestrian.moving",
                            v < 0))
    return movers


def _scatterers(st: _Street) -> np.ndarray:
    """Road-surface scatterers over the road and pavement (kerb line to ~6 m beyond it): x, y, rcs."""
    rng = st.rng
    n_sc = int(rng.poisson((st.s_hi - st.s_lo) / SCATTER_SPACING))
    sx, sy, _ = st.road.at(rng.uniform(st.s_lo, st.s_hi, n_sc), rng.uniform(st.edge_r - 6.0, st.edge_l + 6.0, n_sc))
    return np.stack([sx, sy, rng.uniform(-8.0, 2.0, n_sc)], 1)


def build_world(rng: np.random.Generator, stationary: bool, duration: float) -> World:
    """One procedural street scene; all geometry in the global frame (metres)."""
    ego_t, ego_s, ego_v = _ego_profile(rng, stationary, duration)
    st = _lay_street(rng, ego_s)
    ego_d = -(st.ego_lane + 0.5) * st.lw
    for side, edge, park in ((-1.0, st.edge_r, st.park_r), (1.0, st.edge_l, st.park_l)):
        _street_side(st, side, edge, park, float(ego_s[-1]))
    movers = _vehicles(st, ego_t, ego_s, duration) + _pedestrians(st, float(ego_s[-1]))
    scatter = _scatterers(st)
    park = f"{'R' if st.park_r else ''}{'L' if st.park_l else ''}{'-' if not (st.park_r or st.park_l) else ''}"
    desc = (f"synthetic street, {st.nf}+{st.no} lanes, parking {park}, {len(st.inters)} intersections, "
            f"{len(movers)} dynamic objects, " + ("ego stationary" if stationary else f"ego mean {ego_v.mean():.1f} m/s"))
    return World(road=st.road, static=np.asarray(st.boxes, np.float64).reshape(-1, 8),
                 static_kind=np.asarray(st.kinds, np.int64), static_ann=st.ann, movers=movers,
                 ego_t=ego_t, ego_s=ego_s, ego_v=ego_v, ego_d=ego_d, description=desc, scatter=scatter)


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
    T = yaw_transform(float(x), float(y), 0.0, h)
    return T, np.array([v * math.cos(h), v * math.sin(h)]), v * float(world.road.curvature(s))
