"""The procedural street world: road, lots, scenery and movers, in the global frame (metres, z up).

Each scene is a curved street (lanes, kerbs, parking strips with parked cars, façades, walls,
fences, hedges, guard rails, poles, trees, intersections) with moving vehicles and pedestrians,
and an ego vehicle driving along it; or another scene type laid along the same kind of centreline
(LAYOUTS: a parking-lot aisle between rows of stalls, a wide arterial, a green road lined with
vegetation, an open plaza). Geometry is a (N, 8) box array (labelgen.synth.cast).
Every draw comes from the scene's generator, in a fixed order: same generator, same world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..geometry import rot_pitch_roll, yaw_transform

# Box kinds: world object classes (the sensor models give each kind its reflectivity and RCS).
(K_BUILDING, K_WALL, K_FENCE, K_RAIL, K_KERB, K_POLE, K_TRUNK, K_CANOPY, K_CAR, K_TRUCK, K_PED, K_BARRIER,
 K_HEDGE, K_TERRAIN) = range(14)
N_KINDS = 14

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


@dataclass(frozen=True)
class Layout:
    """The cross-section and scenery parameters of one scene type (ranges are uniform draws)."""

    lanes_f: tuple = (1, 2)             # lanes forward, inclusive range
    lanes_o: tuple = (1, 2)             # lanes oncoming
    lane_w: tuple = (3.2, 3.7)          # m
    park_p: tuple = (0.75, 0.6)         # chance of a parking strip, right / left
    open_frontage: tuple = OPEN_FRONTAGE
    hedge_p: float = HEDGE_P
    open_hedge_p: float = OPEN_HEDGE_P
    setback: tuple = (3.0, 14.0)        # m beyond the sidewalk to a building or wall
    sidewalk_gap: tuple = (12.0, 40.0)  # m between poles / trees on the sidewalk
    pole_p: float = 0.55                # a sidewalk object is a pole, else a tree
    ego_speed: tuple = (2.0, 15.0)      # m/s
    median_rail_p: float = 0.0          # chance of a guard rail between the two directions


# Scene types beyond the street, so that the world's variety covers real scenes (nuScenes logs
# drive through streets, arterials, parking lots, plazas and green residential roads; scene-0916
# is a parking lot). Dimensions are design-standard ones: 90-degree stalls 2.4-2.7 m x 5.0 m with
# 6.0-7.3 m aisles, arterial lanes 3.3-3.7 m. Speeds: scene-0916's ego drives 3.5-6.1 m/s through
# its lot (lidar poses). Every block of 10 consecutive scenes holds each type by SCENE_TYPES
# (3 streets, 1 parking aisle, 3 enclosed lots, 1 green road, 1 wide road, 1 plaza, in a seeded order),
# so make all's 30 scenes hold every type at least 3 times; the counts are not fitted to any score.
LAYOUTS = {
    "street": Layout(),
    "parking": Layout(lanes_f=(1, 1), lanes_o=(1, 1), lane_w=(3.0, 3.6), park_p=(0.0, 0.0), ego_speed=(2.0, 7.0),
                      sidewalk_gap=(25.0, 45.0), pole_p=0.7),
    "wide": Layout(lanes_f=(3, 4), lanes_o=(3, 4), lane_w=(3.3, 3.7), park_p=(0.3, 0.3), open_frontage=(0.5, 0.8, 1.0),
                   setback=(3.0, 30.0), sidewalk_gap=(15.0, 40.0), median_rail_p=0.5),
    "green": Layout(park_p=(0.4, 0.3), open_frontage=(0.5, 0.8, 1.0), hedge_p=0.9, open_hedge_p=0.95,
                    sidewalk_gap=(6.0, 15.0), pole_p=0.15, ego_speed=(2.0, 12.0)),
    "plaza": Layout(park_p=(0.2, 0.2), open_frontage=(0.6, 0.8), setback=(20.0, 60.0), sidewalk_gap=(15.0, 30.0),
                    ego_speed=(2.0, 10.0)),
    "lot": Layout(ego_speed=(2.0, 7.0)),  # _lay_lot lays its own cross-section: only the ego's speed applies
}
# "lot": an enclosed parking lot the ego winds through (see _lay_lot). Three in ten because the
# label-coverage check (bench/synth_stats.py) asks that at least a tenth of the scenes be as enclosed
# as scene-0916 in every range band, and a lot is so in about half of its draws (scene-0916's free
# share at 30-60 m is at the 52nd percentile of the 25 lots of seeds 0-2, at 60-86 m at the 48th): with
# two in ten, one scene in ten or fewer is, and the 10th percentile sits on scene-0916's edge (with two,
# and half the lots' sides rising, 5 of 9 bands covered over 54 scenes; with three, 9 of 9 over 81).
# The open aisles of "parking" never are (free 30-60 m 0.15-0.26 against scene-0916's 0.06).
SCENE_TYPES = (("street", 3), ("parking", 1), ("lot", 3), ("green", 1), ("wide", 1), ("plaza", 1))  # per 10 scenes


def scene_type(seed: int, index: int) -> str:
    """Scene `index`'s type: position index % 10 of its block's seeded order of SCENE_TYPES."""
    block = [name for name, n in SCENE_TYPES for _ in range(n)]
    order = np.random.default_rng([seed, index // len(block), 0x5CE]).permutation(len(block))
    return block[int(order[index % len(block)])]


# The driving side: nuScenes drives in Boston (keeps right) and Singapore (keeps left). Of v1.0-trainval's 850
# scenes 467 are in boston-seaport and 383 in singapore-onenorth / -queenstown / -hollandvillage (183 / 115 / 85;
# the log table's location per scene, as tabulated in github.com/tzmhuang/drive_map static/geo_points.js,
# commit e979c2e; scene-0916 is singapore-queenstown). So every block of KEEP_LEFT_BLOCK consecutive scenes
# holds KEEP_LEFT_PER_BLOCK that keep left (9 / 20 = 0.45 against 383 / 850 = 0.451), in a seeded order.
KEEP_LEFT_BLOCK, KEEP_LEFT_PER_BLOCK = 20, 9
# A keep-left scene is its keep-right draw mirrored across the global line y = MIRROR_Y (m): the middle of the
# 300-2000 m range the scenes' origins are drawn in, so mirrored scenes stay in it.
MIRROR_Y = 1150.0


def driving_side(seed: int, index: int) -> str:
    """Scene `index`'s driving side, "left" or "right": KEEP_LEFT_PER_BLOCK of each block of KEEP_LEFT_BLOCK."""
    order = np.random.default_rng([seed, index // KEEP_LEFT_BLOCK, 0x51DE]).permutation(KEEP_LEFT_BLOCK)
    return "left" if order[index % KEEP_LEFT_BLOCK] < KEEP_LEFT_PER_BLOCK else "right"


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
    scene_type: str = "street"         # a LAYOUTS key
    mover_arrays: dict | None = None   # movers as arrays, built on first use
    side: str = "right"                # the driving side: "right" (Boston) or "left" (Singapore)
    attitude: np.ndarray | None = None  # (2, 3, 3) body pitch / roll sinusoids (see draw_attitude); None: level


def mirror_world(world: World) -> World:
    """The world reflected across the global line y = MIRROR_Y: right-hand traffic becomes left-hand traffic
    (the road's left is the mirror of its right, so lane offsets d and headings change sign; movers and the
    ego keep their arc lengths and speeds). Boxes keep their extents; z is unchanged."""
    r = world.road
    road = Road(s=r.s.copy(), x=r.x.copy(), y=2.0 * MIRROR_Y - r.y, h=-r.h, k=-r.k)
    static = world.static.copy()
    static[:, 1] = 2.0 * MIRROR_Y - static[:, 1]
    static[:, 7] = -static[:, 7]                  # yaw -> -yaw: cos kept, sin negated
    scatter = None
    if world.scatter is not None:
        scatter = world.scatter.copy()
        scatter[:, 1] = 2.0 * MIRROR_Y - scatter[:, 1]
    movers = [replace(m, d=-m.d) for m in world.movers]
    side = "left" if world.side == "right" else "right"
    attitude = None
    if world.attitude is not None:                # a mirror rolls the other way; pitch is kept
        attitude = world.attitude.copy()
        attitude[1, :, 0] = -attitude[1, :, 0]
    return replace(world, road=road, static=static, movers=movers, ego_d=-world.ego_d, scatter=scatter,
                   mover_arrays=None, side=side, attitude=attitude, description=world.description + f", keeps {side}")


def box_row(x, y, z0, z1, length, width, yaw) -> list[float]:
    """One row of a box array (labelgen.synth.cast BOX_COLS): centre x, y, z range, half length and width, cos and sin of yaw."""
    return [x, y, z0, z1, length / 2.0, width / 2.0, math.cos(yaw), math.sin(yaw)]


def _ego_profile(rng, stationary: bool, duration: float, speed=(2.0, 15.0)):
    """Ego speed on a 10 ms grid from -0.5 s to duration + 0.5 s: smooth, within `speed` m/s, or zero."""
    t = np.arange(-0.5, duration + 0.5 + 1e-9, 0.01)
    v = np.zeros_like(t)
    if not stationary:
        cur = rng.uniform(*speed)
        target = rng.uniform(*speed)
        next_change = rng.uniform(3.0, 8.0)
        for i, ti in enumerate(t):
            if ti > next_change:
                target, next_change = rng.uniform(*speed), ti + rng.uniform(3.0, 8.0)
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
    layout: Layout = field(default_factory=Layout)
    inters: list = field(default_factory=list)   # (centre s, width) of intersections
    boxes: list = field(default_factory=list)
    kinds: list = field(default_factory=list)
    ann: list = field(default_factory=list)
    frame: tuple | None = None  # enclosed lots: (cos, sin, x0, y0, angle) of the lot frame in the global frame

    def add(self, s, d, z0, z1, length, width, kind, yaw_off=0.0) -> int:
        x, y, h = self.road.at(s, d)
        self.boxes.append(box_row(float(x), float(y), z0, z1, length, width, float(h) + yaw_off))
        self.kinds.append(kind)
        return len(self.boxes) - 1

    def to_global(self, x, y, point: bool = True) -> tuple:
        """A lot-frame point (or, point False, a direction) in the global frame (enclosed lots, metres)."""
        c, sn, ox, oy, _ = self.frame
        if not point:
            return c * x - sn * y, sn * x + c * y
        return ox + c * x - sn * y, oy + sn * x + c * y

    def add_xy(self, x, y, z0, z1, length, width, kind, yaw=0.0) -> int:
        """A box placed in the lot frame (enclosed lots: metres, x along the aisles) -> global."""
        gx, gy = self.to_global(x, y)
        self.boxes.append(box_row(float(gx), float(gy), z0, z1, length, width, self.frame[4] + yaw))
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


def _lay_street(rng, ego_s, layout: Layout = LAYOUTS["street"]) -> _Street:
    """Road, lanes, parking sides, ego lane and intersections, drawn in this order."""
    L = layout
    s_lo, s_hi = -130.0, float(ego_s[-1]) + 270.0   # radar sees 250 m ahead; back radars ~70 m
    road = _make_road(rng, s_lo - 20.0, s_hi + 20.0)
    lw = rng.uniform(*L.lane_w)
    nf, no = int(rng.integers(L.lanes_f[0], L.lanes_f[1] + 1)), int(rng.integers(L.lanes_o[0], L.lanes_o[1] + 1))
    park_r, park_l = rng.random() < L.park_p[0], rng.random() < L.park_p[1]
    edge_r = -(nf * lw + (PARK_WIDTH if park_r else 0.3))
    edge_l = no * lw + (PARK_WIDTH if park_l else 0.3)
    st = _Street(rng, road, s_lo, s_hi, lw, nf, no, park_r, park_l, edge_r, edge_l, int(rng.integers(nf)), L)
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
            if rng.random() < st.layout.pole_p:
                st.add(s, d, 0.0, rng.uniform(5.0, 9.0), 0.22, 0.22, K_POLE)
            else:
                st.add(s, d, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
                cw = rng.uniform(2.5, 5.0)
                st.add(s, d, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
        s += rng.uniform(*st.layout.sidewalk_gap)


def _lot(st: _Street, edge: float, side: float, s: float, length: float, setback: float, walk: float) -> None:
    """One built lot: a building (maybe behind a front-garden hedge), or a wall/fence with maybe a building behind."""
    rng = st.rng
    r = rng.random()
    if r < 0.65:
        if rng.random() < st.layout.hedge_p and setback > walk + 2.5:   # front garden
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
    L = st.layout
    open_p = L.open_frontage[int(rng.integers(len(L.open_frontage)))]
    while s < st.s_hi:
        length = rng.uniform(10.0, 45.0)
        setback = walk + rng.uniform(*L.setback)            # street: 5-18 m from the road edge
        gap = st.in_gap(s + length / 2.0, length / 2.0)
        if gap or rng.random() < open_p:
            if not gap and rng.random() < L.open_hedge_p:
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


# 90-degree parking (design standards): stalls 2.4-2.7 m wide and 5.0 m deep, two-way aisles
# 6.0-7.3 m; lots fill to 50-95 % (scene-0916's lidar shows rows of mostly full stalls).
STALL_W, STALL_DEPTH, AISLE_W, STALL_FILL = (2.4, 2.7), 5.0, (6.0, 7.3), (0.5, 0.95)


def _parked_car(st: _Street, s: float, d: float, yaw_off: float, add=None) -> None:
    """One parked car (or, 8 %, a van/truck) centred at (s, d), turned by yaw_off from the road
    (add=st.add_xy: at lot-frame (x, y), turned by yaw_off from the lot's x axis)."""
    rng = st.rng
    add = add or st.add
    big = rng.random() < 0.08
    length = rng.uniform(5.0, 6.0) if big else rng.uniform(3.9, 5.0)
    width = rng.uniform(2.0, 2.3) if big else rng.uniform(1.75, 2.0)
    height = rng.uniform(2.2, 2.8) if big else rng.uniform(1.4, 1.8)
    i = add(s, d, 0.0, height, length, width, K_TRUCK if big else K_CAR, yaw_off)
    st.ann.append((i, "vehicle.truck" if big else "vehicle.car", "vehicle.parked"))


# Lots hold more than cars. scene-0916's annotations, per keyframe within 30 m of the ego: 24.7 parked
# cars and trucks, 4.4 parked two-wheelers and 5.6 standing or sitting people (0.18 and 0.23 per car);
# the lots here had no two-wheelers among the stalls and 0.5-2 people standing. So a share of the stalls
# is a bay of 2-3 motorcycles side by side, and a share has a group of 1-3 people standing at its aisle
# end; both shares are drawn per lot (or per side of a parking aisle), so lots range from cars only to
# busier than scene-0916. Over 40 enclosed lots, per parked car: two-wheelers (with the bicycle racks)
# median 0.14, 90th percentile 0.46; people 0.26 and 0.45 (about half the groups stand in the ego's
# lane and go, see _clear_road); over 40 parking aisles 0.09 / 0.15 and 0.39 / 0.60.
MOTO_BAY_SHARE = (0.0, 0.06)    # of filled stalls
PED_STALL_SHARE = (0.0, 0.4)    # of filled stalls
MOTO_DIMS = ((1.8, 2.1), (0.7, 0.9), (1.1, 1.4))   # m, length, width, height of a scooter / motorcycle


def _stall(st: _Street, x: float, y: float, front: float, share: tuple, add) -> None:
    """A filled stall centred at (x, y) of `add`'s frame, its aisle end `front` m from the centre across
    the row: a parked car, or (share[0]) a bay of 2-3 two-wheelers; then (share[1]) people standing at
    its aisle end, static all scene (annotated pedestrian.standing)."""
    rng = st.rng
    if rng.random() < share[0]:
        n = int(rng.integers(2, 4))
        pitch = STALL_W[0] / n
        for j in range(n):
            ln, wd, ht = (rng.uniform(*d) for d in MOTO_DIMS)
            i = add(x + (j - (n - 1) / 2.0) * pitch, y + rng.uniform(-0.3, 0.3), 0.0, ht, ln, min(wd, pitch - 0.1),
                    K_BARRIER, math.pi / 2.0 + rng.normal(0.0, 0.03))
            st.ann.append((i, "vehicle.motorcycle", "cycle.without_rider"))
    else:
        yaw = (math.pi / 2.0 if rng.random() < 0.5 else -math.pi / 2.0) + rng.normal(0.0, 0.05)
        _parked_car(st, x + rng.uniform(-0.2, 0.2), y + rng.uniform(-0.4, 0.4), yaw, add=add)
    if rng.random() < share[1]:
        # in front of the row's end, clear of a car's nose (up to 0.4 m past the line): centres 0.5-0.9 m
        # into the aisle; the ego's lane is kept clear by _clear_road
        y_front = y + front + math.copysign(rng.uniform(0.5, 0.9), front)
        x_p = x + rng.uniform(-1.0, 1.0)
        for j in range(int(rng.integers(1, 4))):
            i = add(x_p + 1.0 * j, y_front + rng.uniform(-0.1, 0.1), 0.0, rng.uniform(1.5, 1.9),
                    rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.7), K_PED, rng.uniform(-math.pi, math.pi))
            st.ann.append((i, "human.pedestrian.adult", "pedestrian.standing"))


def _clutter_share(rng) -> tuple:
    """One lot's (two-wheeler bay share, standing-people share) of its filled stalls."""
    return rng.uniform(*MOTO_BAY_SHARE), rng.uniform(*PED_STALL_SHARE)


def _parking_side(st: _Street, side: float, edge: float) -> None:
    """One side of a parking-lot aisle: 1-3 double rows of 90-degree stalls behind each other,
    separated by aisles, light poles and trees between back-to-back rows, two-wheelers at a row
    end, and the lot's edge (building, fence or hedge) beyond the last row."""
    rng = st.rng
    fill = rng.uniform(*STALL_FILL)
    stall_w = rng.uniform(*STALL_W)
    share = _clutter_share(rng)
    d0 = edge
    n_rows = int(rng.integers(1, 4))
    for row in range(n_rows):
        for half in (0, 1):               # the two back-to-back rows of a double row
            if row == 0 and half == 1 and rng.random() < 0.3:
                continue                  # a single row along the first aisle
            dc = d0 + side * (STALL_DEPTH * half + STALL_DEPTH / 2.0)
            s = st.s_lo + rng.uniform(0.0, stall_w)
            while s < st.s_hi:
                if not st.in_gap(s, 1.5) and rng.random() < fill:
                    # the first half's aisle end faces d0's aisle, the second half's the next one
                    _stall(st, s, dc, side * STALL_DEPTH / 2.0 * (1.0 if half else -1.0), share, st.add)
                s += stall_w
        mid = d0 + side * STALL_DEPTH     # the line between the two halves: poles and trees
        s = st.s_lo + rng.uniform(0.0, 30.0)
        while s < st.s_hi:
            if st.in_gap(s, 1.0):
                st.add(s, mid, 0.0, rng.uniform(6.0, 10.0), 0.25, 0.25, K_POLE)
            elif rng.random() < 0.3:
                st.add(s, mid, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
                cw = rng.uniform(3.0, 6.0)
                st.add(s, mid, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
            s += rng.uniform(20.0, 40.0)
        d0 += side * (2.0 * STALL_DEPTH + rng.uniform(*AISLE_W))
    if rng.random() < 0.5:                # bicycles / scooters at a rack in the last aisle: 0.6 x 1.8 m targets
        a = rng.uniform(-20.0, st.s_hi - 150.0)
        for j in range(int(rng.integers(4, 16))):
            i = st.add(a + j * 0.8, d0 - side * rng.uniform(1.5, 2.5), 0.0, 1.1, 1.8, 0.6, K_BARRIER, math.pi / 2.0)
            st.ann.append((i, "vehicle.bicycle", "cycle.without_rider"))
    far = d0 + side * rng.uniform(1.0, 4.0)
    r = rng.random()
    if r < 0.4:                            # a building along the lot's edge, with gaps
        s = st.s_lo
        while s < st.s_hi:
            length = rng.uniform(20.0, 60.0)
            depth = rng.uniform(10.0, 30.0)
            st.add(s + length / 2.0, far + side * depth / 2.0, 0.0, rng.uniform(4.0, 20.0), length, depth, K_BUILDING)
            s += length + rng.uniform(2.0, 15.0)
    elif r < 0.7:
        for s in np.arange(st.s_lo, st.s_hi, 10.0):
            st.add(s + 5.0, far, 0.0, rng.uniform(1.2, 2.0), 10.0, 0.1, K_FENCE)
    else:
        st.hedge(0.0, side, st.s_lo, st.s_hi - st.s_lo, abs(far))


def _lot_movers(st: _Street, s_end: float, ped_offset=(0.3, 12.0)) -> list:
    """A parking lot's traffic: 0-3 cars crawling along the oncoming half of the aisle (2-5 m/s),
    0-2 leaving ahead of the ego in its half (7.5-9 m/s, faster than the ego's at most 7 m/s, so
    it never reaches them) and 4-14 pedestrians walking between the rows."""
    rng = st.rng
    movers = []
    for _ in range(int(rng.integers(0, 4))):
        v = -rng.uniform(2.0, 5.0)
        movers.append(_vehicle(rng, rng.uniform(0.0, s_end + 120.0), v, 0.5 * st.lw, True))
    for j in range(int(rng.integers(0, 3))):
        movers.append(_vehicle(rng, rng.uniform(12.0, 60.0) + 20.0 * j, rng.uniform(7.5, 9.0), -0.5 * st.lw, False))
    return movers + _pedestrians(st, s_end, count=(4, 15), offset=ped_offset)


# Enclosed lots. scene-0916's ego (lidar poses) winds through its lot at 3.5-6.1 m/s: about 150 degrees
# of right turn in its first 10 s, a 45 m straight, then 20 and 45 degrees, 93 m in all, in a lot closed
# by buildings and trees (beyond 30 m its labels are 75 % unobserved). Here: 2-4 aisles between double
# rows of 90-degree stalls 20-45 m long, cross aisles at both ends, an edge 1-4 m beyond the outer rows
# and cross aisles with one entrance and one exit, and an ego that serpentines through the aisles: two
# 90-degree turns from one aisle into the next, at the 5-7.5 m centreline radius of a car turning at
# walking pace (its minimum is about 5 m).
LOT_LENGTH, LOT_AISLES, TURN_R, LOT_MARGIN = (20.0, 45.0), (2, 4), (5.0, 7.5), (1.0, 4.0)


def _serpentine(x0: float, lx: float, cw: float, pitch: float, n_aisles: int, r: float, s_lo: float,
                s_hi: float, x_in: float, x_out: float, ds: float = 0.5):
    """Lot-frame centreline (s, x, y, h, k) over [s_lo, s_hi]: an access road from -y turning right at
    radius r onto aisle 0 (y = 0, heading +x) at x = x_in (outside the lot's near edge; x = x0 at s = 0),
    then two turns into each next aisle (y = j * pitch, heading alternating), straight out of the last
    one and a turn to +y at x = x_out (outside its edge). Heading integrates curvature exactly per segment."""
    q = math.pi / 2.0 * r                           # length of a 90-degree turn
    s_a0 = x_in - x0                                # arc length where the entry turn ends
    segs = [(max(s_a0 - q - s_lo, 0.0), 0.0), (q, -1.0 / r), (lx + cw / 2.0 - r - x_in, 0.0)]
    for j in range(1, n_aisles):
        k = (1.0 if j % 2 else -1.0) / r            # left turns at the far end, right turns at the near end
        segs += [(q, k), (pitch - 2.0 * r, 0.0), (q, k), (lx + cw - 2.0 * r, 0.0)]
    east = n_aisles % 2 == 1                        # the last aisle heads +x
    out_len = x_out - (lx + cw / 2.0 - r) if east else (-cw / 2.0 + r) - x_out
    segs += [(max(out_len, 0.0), 0.0), (q, (1.0 if east else -1.0) / r), (max(s_hi - s_lo, 1.0), 0.0)]
    s = np.arange(s_lo, s_hi + ds, ds)
    h, k = np.full_like(s, math.pi / 2.0), np.zeros_like(s)
    a = min(s_lo, s_a0 - q)                         # (the entry turn may begin before s_lo)
    for length, kk in segs:                         # H(s) = h0 + sum_j k_j clip(s - a_j, 0, L_j)
        h += kk * np.clip(s - a, 0.0, length)
        k[(s >= a) & (s < a + length)] = kk
        a += length
    hm = 0.5 * (h[1:] + h[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(hm) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(hm) * ds)])
    x += x_in - np.interp(s_a0, s, x)
    y -= np.interp(s_a0, s, y)
    return s, x, y, h, k


def _lot_edge(st: _Street, a: tuple, b: tuple, out: tuple, gaps: list, r: float) -> None:
    """A boundary from lot-frame point a to b (axis-parallel), `out` the outward unit normal:
    buildings (r < 0.4), a wall (< 0.65), a fence (< 0.8) or a hedge, open at `gaps` [(t, width)]
    (t: metres from a)."""
    rng = st.rng
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    yaw = math.atan2(uy, ux)
    t = 0.0
    while t < length:
        if r < 0.4:
            seg, depth, gap_after = rng.uniform(15.0, 50.0), rng.uniform(10.0, 30.0), rng.uniform(0.0, 4.0)
        else:
            seg, depth, gap_after = (rng.uniform(4.0, 15.0), rng.uniform(0.6, 1.4), 0.0) if r >= 0.8 else (10.0, 0.3 if r < 0.65 else 0.1, 0.0)
        seg = min(seg, length - t)
        inside = [c + w / 2.0 for c, w in gaps if c - w / 2.0 <= t < c + w / 2.0]
        if inside:                        # in a gate: resume at its far side
            t = max(inside)
            continue
        for c, w in gaps:                 # a segment reaching into a gate stops at its near side
            if t < c - w / 2.0 < t + seg:
                seg = c - w / 2.0 - t
        mid = t + seg / 2.0
        if seg > 0.5:
            cx, cy = a[0] + ux * mid + out[0] * depth / 2.0, a[1] + uy * mid + out[1] * depth / 2.0
            if r < 0.4:
                st.add_xy(cx, cy, 0.0, rng.uniform(4.0, 20.0), seg, depth, K_BUILDING, yaw)
            elif r < 0.8:
                kind = K_WALL if r < 0.65 else K_FENCE
                st.add_xy(cx, cy, 0.0, rng.uniform(1.2, 3.0) if kind == K_WALL else rng.uniform(1.0, 2.0), seg, depth, kind, yaw)
            else:
                st.add_xy(cx, cy, 0.0, rng.uniform(0.8, 2.0), seg, depth, K_HEDGE, yaw)
        t += seg + gap_after


# Lots are ringed by vegetation: trees and shrubs stand all round scene-0916's lot. So beyond each edge
# lies a belt of low shrubs (lidar-opaque, radar-transparent foliage) and trees, its depth and density
# drawn per lot from none to a closed thicket. scene-0916's keyframe lidar holds 1639 returns per sweep
# 4-8 m above the ground at 20-40 m from the ego (tree crowns, façades) and 371 at 0.3-1.0 m; make all's
# lots with this belt 790-1370 and 145-300, so it is no denser than scene-0916's surroundings (a density
# bound of 0.2 moved neither count; shrubs 0.5-2.0 m instead of 0.3-1.5 m gave 148-256 at 0.3-1.0 m).
LOT_GREEN_DENSITY = (0.0, 0.12)   # plants per m^2 of the belt
LOT_GREEN_DEPTH = (5.0, 30.0)     # m beyond the edge
LOT_GREEN_TREES = 0.4             # share of trees among the belt's plants
LOT_GREEN_SHRUB_H = (0.3, 1.5)    # m


def _green_belt(st: _Street, a: tuple, b: tuple, out: tuple, density: float, depth: float) -> None:
    """Shrubs and trees (a share LOT_GREEN_TREES), `density` per m^2, over a belt `depth` m deep beyond the
    lot edge a-b (lot frame, m), outward direction `out`, reaching `depth` past both ends (so the corner
    squares hold two belts' plants); what lands on the access roads is cleared by _clear_road."""
    rng = st.rng
    ux, uy = np.sign(b[0] - a[0]), np.sign(b[1] - a[1])
    length = abs(b[0] - a[0]) + abs(b[1] - a[1]) + 2.0 * depth
    for _ in range(int(rng.poisson(density * length * depth))):
        t, d = rng.uniform(-depth, length - depth), rng.uniform(0.5, depth)
        x, y = a[0] + ux * t + out[0] * d, a[1] + uy * t + out[1] * d
        if rng.random() < LOT_GREEN_TREES:
            st.add_xy(x, y, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
            cw = rng.uniform(3.0, 6.0)
            st.add_xy(x, y, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
        else:
            st.add_xy(x, y, 0.0, rng.uniform(*LOT_GREEN_SHRUB_H), rng.uniform(1.0, 4.0), rng.uniform(1.0, 4.0), K_HEDGE,
                      rng.uniform(0.0, math.pi))


# Lots lie in terrain: scene-0916's lot is flat, but beyond it the ground rises (lidar rings climb a slope
# in the 0.3-2.5 m band). Its aggregated keyframe lidar (lowest return per 1 m cell, over the path's
# ground): in the quadrant where the slope is, 0.2 m at 4-8 m from the path, 0.6 m at 8-12, 1.2 m at
# 12-16 and 1.7 m at 16-20 m (a grade of about 0.13; 0.19 at the 75th percentile), then 7-10 m beyond
# 24 m (the crest and the crowns of its trees). All round the lot, only 10.7 % of the lidar's cells
# 24-80 m from the path show ground at the path's level; flat lots give a median of 50 % (17 lots,
# seeds 0-2), lots rising on every side 15 % (p25-p75 9-24 %, 25 lots of seeds 0-2).
# So every side of a lot rises (beyond a gate: behind its access road, where the buildings stand): from
# TERRAIN_START m out at a grade from TERRAIN_GRADE to a crest TERRAIN_HEIGHT m up (ranges that hold the
# measured 0.13 and 7-10 m), then flat for TERRAIN_DEPTH m. Laid as treads (boxes of kind K_TERRAIN)
# 0.25 m high up to the labels' 2.5 m band top, 1 m above: a riser is below the lidar's ring spacing on
# a slope at these ranges (over 1 m).
TERRAIN_START = (0.0, 8.0)       # m beyond the lot edge
TERRAIN_GRADE = (0.05, 0.3)      # rise per metre
TERRAIN_HEIGHT = (1.0, 12.0)     # m, the crest over the lot
TERRAIN_DEPTH = 60.0             # m of flat top beyond the crest


def _terrain(st: _Street, a: tuple, b: tuple, out: tuple, clear: float = 0.0):
    """A slope rising beyond the lot edge a-b (lot frame, m; `out` the outward unit normal), spanning
    exactly a..b, from `clear` + TERRAIN_START m beyond it. Each tread crosses the slope line half-way up
    its riser. Returns ground(d, u0, u1): the lowest ground (m) under a footprint reaching from d m beyond
    the edge outwards, u0..u1 m along it from a; 0 unless the footprint lies within the side."""
    rng = st.rng
    start = clear + rng.uniform(*TERRAIN_START)
    grade, top = rng.uniform(*TERRAIN_GRADE), rng.uniform(*TERRAIN_HEIGHT)
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])
    mx, my = (a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0
    tops = [0.0]
    while tops[-1] < top - 1e-9:
        tops.append(min(top, tops[-1] + (0.25 if tops[-1] < 2.5 - 1e-9 else 1.0)))
    # tread i (top tops[i]) spans bounds[i-1]..bounds[i]: from mid-riser below to mid-riser above
    bounds = [start + (lo + hi) / 2.0 / grade for lo, hi in zip(tops[:-1], tops[1:])]
    bounds.append(start + top / grade + TERRAIN_DEPTH)
    for i in range(1, len(tops)):
        d0, d1 = bounds[i - 1], bounds[i]
        st.add_xy(mx + out[0] * (d0 + d1) / 2.0, my + out[1] * (d0 + d1) / 2.0, 0.0, tops[i], length, d1 - d0,
                  K_TERRAIN, yaw)
    bounds, heights = np.array(bounds), np.array(tops + [0.0])

    def ground(d_near: float, d_far: float, u0: float, u1: float) -> float:
        if u0 < 0.0 or u1 > length:
            return 0.0                                # (partly) beyond the side's ends: flat corners
        h = heights[np.searchsorted(bounds, [d_near, d_far], side="right")]
        return float(h.min())                         # the treads rise, then end: the lowest is at an end
    return ground


def _half_extent(bx, v: tuple) -> float:
    """Half-extent (m) of box row bx's footprint along the unit direction v (global frame)."""
    return abs(bx[4] * (bx[6] * v[0] + bx[7] * v[1])) + abs(bx[5] * (-bx[7] * v[0] + bx[6] * v[1]))


def _lift(st: _Street, i0: int, a: tuple, b: tuple, out: tuple, ground) -> None:
    """Stand the boxes i0.. on the terrain beyond edge a-b (lot frame): raise each by the lowest ground
    under its footprint (so nothing floats; what reaches over a riser is partly buried)."""
    ag = st.to_global(*a)
    og = st.to_global(*out, point=False)
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    ug = st.to_global((b[0] - a[0]) / length, (b[1] - a[1]) / length, point=False)
    for i in range(i0, len(st.boxes)):
        bx = st.boxes[i]
        rx, ry = bx[0] - ag[0], bx[1] - ag[1]
        d, u = rx * og[0] + ry * og[1], rx * ug[0] + ry * ug[1]
        ro, ru = _half_extent(bx, og), _half_extent(bx, ug)   # along the outward normal, along the side
        dz = ground(d - ro, d + ro, u - ru, u + ru)
        bx[2] += dz
        bx[3] += dz


def _lay_lot(rng, ego_s, layout: Layout) -> _Street:
    """An enclosed lot and the ego's serpentine path through it (the road of the scene), drawn in this order."""
    s_lo, s_hi = -130.0, float(ego_s[-1]) + 270.0
    aw, stall_w, fill = rng.uniform(*AISLE_W), rng.uniform(*STALL_W), rng.uniform(*STALL_FILL)
    lx, n = rng.uniform(*LOT_LENGTH), int(rng.integers(LOT_AISLES[0], LOT_AISLES[1] + 1))
    pitch, r = aw + 2.0 * STALL_DEPTH, rng.uniform(*TURN_R)
    # the ego starts up to half-way along the serpentine (s_in m past the lot's entrance), so that
    # what lies behind it is mostly the lot too, as on scene-0916's winding drive
    s_in = rng.uniform(0.0, 0.5 * (n - 1) * (lx + aw + pitch))
    m = rng.uniform(*LOT_MARGIN, 4)                   # the edge beyond the rows / cross aisles: near, far, bottom, top
    xa, xb = -aw - m[0], lx + aw + m[1]
    exit_far = n % 2 == 1                             # the last aisle is driven towards +x when n is odd
    # the access roads turn 1 m outside the gates (a lot opens onto a street, not onto a straight
    # corridor: scene-0916's labels hold 0.5 % free cells at 60-86 m, behind the ego or ahead)
    s, x, y, h, k = _serpentine(0.0, lx, aw, pitch, n, r, s_lo - 20.0 + s_in, s_hi + 20.0 + s_in,
                                xa - 1.0, xb + 1.0 if exit_far else xa - 1.0)
    s = s - s_in
    th = rng.uniform(-np.pi, np.pi)
    c, sn = math.cos(th), math.sin(th)
    ox, oy = rng.uniform(300.0, 2000.0), rng.uniform(300.0, 2000.0)
    road = Road(s=s, x=ox + c * x - sn * y, y=oy + sn * x + c * y, h=h + th, k=k)
    lw = aw / 2.0
    st = _Street(rng, road, s_lo, s_hi, lw, 1, 1, False, False, -(lw + 0.3), lw + 0.3, 0, layout,
                 frame=(c, sn, ox, oy, th))
    y_last = (n - 1) * pitch
    rows = [-aw / 2.0 - STALL_DEPTH / 2.0, y_last + aw / 2.0 + STALL_DEPTH / 2.0]
    for j in range(n - 1):
        rows += [j * pitch + aw / 2.0 + STALL_DEPTH / 2.0, j * pitch + aw / 2.0 + 1.5 * STALL_DEPTH]
    isl = rng.uniform(1.0, 3.0)                       # end islands of the rows
    share = _clutter_share(rng)
    for yr in sorted(rows):
        # aisles run along y = j * pitch: a stall's aisle end is its half-depth towards the nearest one
        front = math.copysign(STALL_DEPTH / 2.0, round(yr / pitch) * pitch - yr)
        xs = isl + stall_w / 2.0
        while xs < lx - isl:
            if rng.random() < fill:
                _stall(st, xs, yr, front, share, st.add_xy)
            xs += stall_w
    for yi in [j * pitch + aw / 2.0 + STALL_DEPTH for j in range(n - 1)]:   # islands between back-to-back rows
        for xi in (isl / 2.0, lx - isl / 2.0, *rng.uniform(0.0, lx, int(rng.integers(0, 3)))):
            if rng.random() < 0.5:
                st.add_xy(xi, yi, 0.0, rng.uniform(6.0, 10.0), 0.25, 0.25, K_POLE)
            else:
                st.add_xy(xi, yi, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
                cw = rng.uniform(3.0, 6.0)
                st.add_xy(xi, yi, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
    ya, yb = -aw / 2.0 - STALL_DEPTH - m[2], y_last + aw / 2.0 + STALL_DEPTH + m[3]
    gate = aw + 2.0
    edges = [((xa, ya), (xa, yb), (-1.0, 0.0), [(-ya, gate)] + ([] if exit_far else [(y_last - ya, gate)])),
             ((xb, ya), (xb, yb), (1.0, 0.0), [(y_last - ya, gate)] if exit_far else []),
             ((xa, ya), (xb, ya), (0.0, -1.0), []), ((xa, yb), (xb, yb), (0.0, 1.0), [])]
    # a low edge (wall, fence, hedge), and buildings 4-60 m beyond it on 90 % of the sides, longer than
    # the side: scene-0916's radar returns 32 % of its points from 50-100 m and its lidar hull covers
    # 82 % of the 30-60 m band and 41 % of the 60-86 m band (bench/synth_stats.py), so the lot is low-
    # edged and its surroundings stand within both sensors' range.
    ground = []
    for a, b, out, gaps in edges:
        # beyond a gate the slope rises behind the access road (a cutting), where the buildings stand
        ground.append(_terrain(st, a, b, out, r + 6.0 if gaps else 0.0))
        _lot_edge(st, a, b, out, gaps, rng.uniform(0.4, 1.0))
        if rng.random() < 0.9:
            # beyond a gate the access road runs along the edge (centre 1 + r m out): the buildings
            # face it from across the road, not from on it
            off = rng.uniform(r + 6.0 if gaps else 4.0, 60.0)
            ux, uy = np.sign(b[0] - a[0]), np.sign(b[1] - a[1])          # along the side (axis-parallel)
            a2 = (a[0] + out[0] * off - ux * off, a[1] + out[1] * off - uy * off)
            b2 = (b[0] + out[0] * off + ux * off, b[1] + out[1] * off + uy * off)
            i0 = len(st.boxes)
            _lot_edge(st, a2, b2, out, [], 0.0)
            _lift(st, i0, a, b, out, ground[-1])
    density, depth = rng.uniform(*LOT_GREEN_DENSITY), rng.uniform(*LOT_GREEN_DEPTH)
    for (a, b, out, _), under in zip(edges, ground):
        i0 = len(st.boxes)
        _green_belt(st, a, b, out, density, depth)
        _lift(st, i0, a, b, out, under)
    if rng.random() < 0.5:                            # bicycles / scooters at a rack along an edge: 0.6 x 1.8 m
        a = rng.uniform(0.0, max(lx - 15.0, 1.0))
        for j in range(int(rng.integers(4, 16))):
            i = st.add_xy(a + j * 0.8, ya + 1.2, 0.0, 1.1, 1.8, 0.6, K_BARRIER, math.pi / 2.0)
            st.ann.append((i, "vehicle.bicycle", "cycle.without_rider"))
    return st


# Lots and parking aisles: no box but a tree crown (2.3 m up or more: it may overhang) reaches within
# ROAD_CLEARANCE m of the path's centreline (the oncoming half; and what the edge buildings, the belt or
# another part of the lot put on an access road goes, lifted onto the terrain or not) or within
# EGO_CLEARANCE m of the ego's lane line, 1.5-1.8 m right of it (the ego is 1.8 m wide, its side radars
# 0.8 m out). Stall rows start 3-3.65 m from the centreline.
ROAD_CLEARANCE, EGO_CLEARANCE = 1.3, 1.3


def _box_distance(b: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) from each box of b (N, 8) to the nearest of the points (px, py) (global)."""
    rx, ry = px[None, :] - b[:, 0:1], py[None, :] - b[:, 1:2]
    lx = np.abs(b[:, 6:7] * rx + b[:, 7:8] * ry) - b[:, 4:5]
    ly = np.abs(-b[:, 7:8] * rx + b[:, 6:7] * ry) - b[:, 5:6]
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0)).min(1)


def _clear_road(st: _Street, ego_d: float) -> None:
    """Drop the static boxes (and their annotations) too near the path (see ROAD_CLEARANCE, EGO_CLEARANCE)."""
    b = np.asarray(st.boxes, np.float64).reshape(-1, 8)
    if not len(b):
        return
    s = np.arange(st.road.s[0], st.road.s[-1], 0.5)
    cx, cy, _ = st.road.at(s)
    ex, ey, _ = st.road.at(s, ego_d)
    keep = (np.asarray(st.kinds) == K_CANOPY) | ((_box_distance(b, cx, cy) > ROAD_CLEARANCE) &
                                                 (_box_distance(b, ex, ey) > EGO_CLEARANCE))
    new = np.cumsum(keep) - 1
    st.boxes = [row for row, k in zip(st.boxes, keep) if k]
    st.kinds = [kd for kd, k in zip(st.kinds, keep) if k]
    st.ann = [(int(new[i]), c, a) for i, c, a in st.ann if keep[i]]


def _plaza_side(st: _Street, side: float, edge: float) -> None:
    """An open plaza or lot beside the road: bollards, light poles, lone trees and a few cars
    parked at random angles out to 40 m, buildings only far off (drawn by the frontage)."""
    rng = st.rng
    n = int(rng.poisson((st.s_hi - st.s_lo) / 15.0))
    for _ in range(n):
        s, d = rng.uniform(st.s_lo, st.s_hi), edge + side * rng.uniform(1.0, 40.0)
        r = rng.random()
        if r < 0.4:
            st.add(s, d, 0.0, 1.0, 0.2, 0.2, K_POLE)                 # bollard
        elif r < 0.6:
            st.add(s, d, 0.0, rng.uniform(6.0, 10.0), 0.25, 0.25, K_POLE)
        elif r < 0.8:
            st.add(s, d, 0.0, rng.uniform(2.5, 3.5), 0.4, 0.4, K_TRUNK)
            cw = rng.uniform(3.0, 6.0)
            st.add(s, d, rng.uniform(2.3, 3.0), rng.uniform(5.0, 8.0), cw, cw, K_CANOPY)
        else:
            _parked_car(st, s, d, rng.uniform(-math.pi, math.pi))


def _vegetation_side(st: _Street, side: float, edge: float) -> None:
    """Dense vegetation: shrub patches (foliage: lidar-opaque, radar-transparent) 1-4 m across,
    scattered 1-25 m beyond the kerb, under the trees of the sidewalk."""
    rng = st.rng
    n = int(rng.poisson((st.s_hi - st.s_lo) / 6.0))
    for _ in range(n):
        w, l_ = rng.uniform(1.0, 4.0), rng.uniform(1.0, 4.0)
        st.add(rng.uniform(st.s_lo, st.s_hi), edge + side * rng.uniform(1.0, 25.0), 0.0, rng.uniform(0.6, 2.5),
               l_, w, K_HEDGE, rng.uniform(0.0, math.pi))


def _vehicles(st: _Street, ego_t, ego_s, duration: float) -> list:
    """A standing queue (maybe), then oncoming and same-direction traffic in their lanes."""
    rng, nf, no, lw = st.rng, st.nf, st.no, st.lw
    movers = []
    lanes = [(-(i + 0.5) * lw, 1.0) for i in range(nf)] + [((i + 0.5) * lw, -1.0) for i in range(no)]
    s_end = float(ego_s[-1])
    # oncoming traffic scales with scene length, so long scenes keep meeting vehicles
    # and with the lanes beyond two per direction (a wide road carries more vehicles)
    n_on = int(rng.integers(3, 8) * max(1.0, duration / 5.0) * max(1.0, no / 2.0))
    n_veh = n_on + int(rng.integers(1, 4) * max(1.0, nf / 2.0))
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


def _pedestrians(st: _Street, s_end: float, count=(3, 10), offset=(1.3, 2.0)) -> list:
    """count[0]..count[1]-1 pedestrians `offset` m beyond the kerbs (default: 3-9 on the sidewalks),
    30 % standing, the others walking 0.8-1.6 m/s."""
    rng = st.rng
    movers = []
    for _ in range(int(rng.integers(*count))):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.edge_l if side > 0 else st.edge_r
        standing = rng.random() < 0.3
        v = 0.0 if standing else rng.uniform(0.8, 1.6) * (1.0 if rng.random() < 0.5 else -1.0)
        movers.append(Mover(rng.uniform(-20.0, s_end + 60.0), v, edge + side * rng.uniform(*offset),
                            rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.7), rng.uniform(1.5, 1.9), K_PED,
                            "human.pedestrian.adult", "pedestrian.standing" if standing else "pedestrian.moving",
                            v < 0))
    return movers


def _scatterers(st: _Street, margin: float = 6.0) -> np.ndarray:
    """Road-surface scatterers over the road and pavement (kerb line to `margin` m beyond it): x, y, rcs."""
    rng = st.rng
    n_sc = int(rng.poisson((st.s_hi - st.s_lo) / SCATTER_SPACING))
    sx, sy, _ = st.road.at(rng.uniform(st.s_lo, st.s_hi, n_sc), rng.uniform(st.edge_r - margin, st.edge_l + margin, n_sc))
    return np.stack([sx, sy, rng.uniform(-8.0, 2.0, n_sc)], 1)


def build_world(rng: np.random.Generator, stationary: bool, duration: float, scene_type: str = "street",
                side: str = "right") -> World:
    """One procedural scene of `scene_type` (a LAYOUTS key), driving on `side` ("right" or "left": the mirror
    image of the same draws); all geometry in the global frame (metres)."""
    if side not in ("right", "left"):
        raise ValueError(f"side {side!r}: expected 'right' or 'left'")
    mirrored = side == "left"                  # (`side` is reused below for the sides of the street)
    L = LAYOUTS[scene_type]
    ego_t, ego_s, ego_v = _ego_profile(rng, stationary, duration, L.ego_speed)
    st = _lay_lot(rng, ego_s, L) if scene_type == "lot" else _lay_street(rng, ego_s, L)
    ego_d = -(st.ego_lane + 0.5) * st.lw
    s_end = float(ego_s[-1])
    if scene_type == "lot":
        _clear_road(st, ego_d)
        # pedestrians at the stall fronts, scatterers over the aisle: offsets inside the turns' radius
        movers = _lot_movers(st, s_end, ped_offset=(0.2, 0.8))
    elif scene_type == "parking":
        # cross aisles every 35-70 m: gaps in the rows, light poles at their ends
        c = st.s_lo + rng.uniform(10.0, 40.0)
        st.inters = []
        while c < st.s_hi:
            st.inters.append((c, rng.uniform(*AISLE_W)))
            c += rng.uniform(35.0, 70.0)
        for side, edge in ((-1.0, st.edge_r), (1.0, st.edge_l)):
            _parking_side(st, side, edge)
        _clear_road(st, ego_d)
        movers = _lot_movers(st, s_end)
    else:
        for side, edge, park in ((-1.0, st.edge_r, st.park_r), (1.0, st.edge_l, st.park_l)):
            _street_side(st, side, edge, park, s_end)
            if scene_type == "plaza":
                _plaza_side(st, side, edge)
            elif scene_type == "green":
                _vegetation_side(st, side, edge)
        if rng.random() < L.median_rail_p:     # a guard rail on the centre line of a wide road
            for s in np.arange(st.s_lo, st.s_hi, 4.0):
                if not st.in_gap(s):
                    st.add(s + 2.0, 0.0, 0.3, 0.8, 4.0, 0.12, K_RAIL)
        movers = _vehicles(st, ego_t, ego_s, duration) + _pedestrians(st, s_end)
    scatter = _scatterers(st, 1.0 if scene_type == "lot" else 6.0)
    park = f"{'R' if st.park_r else ''}{'L' if st.park_l else ''}{'-' if not (st.park_r or st.park_l) else ''}"
    layout = ("an enclosed lot" if scene_type == "lot" else
              f"{st.nf}+{st.no} lanes, parking {park}, {len(st.inters)} "
              f"{'cross aisles' if scene_type == 'parking' else 'intersections'}")
    desc = (f"synthetic {scene_type}, {layout}, {len(movers)} dynamic objects, "
            + ("ego stationary" if stationary else f"ego mean {ego_v.mean():.1f} m/s"))
    world = World(road=st.road, static=np.asarray(st.boxes, np.float64).reshape(-1, 8),
                 static_kind=np.asarray(st.kinds, np.int64), static_ann=st.ann, movers=movers,
                 ego_t=ego_t, ego_s=ego_s, ego_v=ego_v, ego_d=ego_d, description=desc, scatter=scatter,
                 scene_type=scene_type)
    return mirror_world(world) if mirrored else world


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


# The ground is not the ego's plane. Over scene-0916's LIDAR_TOP keyframes the lowest return of each 2-degree
# azimuth sector at 5-15 m lies -0.19 / -0.00 / +0.12 m from the ego's plane (p10 / p50 / p90;
# labelgen.synth.stats.ground_deviation, printed by bench/synth_stats.py). The world's ground is flat, so the
# body carries that departure: pitch and roll each a sum of ATTITUDE_TERMS sinusoids, zero mean; a stationary
# ego keeps one tilt. Each number is a statistic of scene-0916 through the estimate that its confound spares
# (ground_deviation's "tilt"):
#  - pitch against the ground plane the lidar sees at 5-15 m (ground_plane_tilt; ego_pose's pitch, -4.3..+2.6
#    deg, holds the road's grades and ramps): its within-scene sd, 0.54 deg, and the lag at which its
#    autocorrelation falls below 0.5, 1.22 s. The world's plane estimate equals its drawn pitch to 0.02-0.1 deg
#    but where a kerb or car fills sectors, so the drawn sd is the real sd scaled by the world's ratio of
#    per-scene sd to drawn sd (0.76 / 0.72 over make all's 27 moving scenes); periods uniform over 3-15 s give
#    the plane a half-lag of 1.21 s.
#  - roll from ego_pose (the plane's roll is a kerb's step as much as the body's: in the world it reads 0.55
#    deg of sd against 0.29 drawn): sd p5..p95 span / 3.29 (-0.25..+0.69 deg), half-lag 0.55 s; periods over
#    1.35-6.75 s: 3-15 s scaled by 0.55 / 1.22, the real half-lag over the world's ego_pose roll's at 3-15 s,
#    as a sinusoid sum's half-lag scales with its periods.
ATTITUDE_TERMS = 3
ATTITUDE_PERIOD_S = ((3.0, 15.0), (1.35, 6.75))   # pitch, roll
ATTITUDE_SD_DEG = (0.51, 0.29)                    # pitch, roll


def draw_attitude(rng: np.random.Generator, stationary: bool) -> np.ndarray:
    """(2, ATTITUDE_TERMS, 3) per axis (pitch: > 0 nose down; roll: > 0 left side up, rotations about the ego's
    y and x axes) and term: amplitude (rad), angular frequency (rad/s; 0 for a stationary ego), phase (rad)."""
    out = np.zeros((2, ATTITUDE_TERMS, 3))
    for a, (sd, period) in enumerate(zip(ATTITUDE_SD_DEG, ATTITUDE_PERIOD_S)):
        # a sinusoid of amplitude A has variance A^2 / 2; Rayleigh draws with E[R^2] = 1 make E[sum A^2 / 2] = sd^2
        amp = np.radians(sd) * math.sqrt(2.0 / ATTITUDE_TERMS) * rng.rayleigh(1.0 / math.sqrt(2.0), ATTITUDE_TERMS)
        per = rng.uniform(*period, ATTITUDE_TERMS)
        out[a, :, 0] = amp
        out[a, :, 1] = 0.0 if stationary else 2.0 * math.pi / per
        out[a, :, 2] = rng.uniform(0.0, 2.0 * math.pi, ATTITUDE_TERMS)
    return out


def body_attitude(attitude: np.ndarray | None, t: float) -> tuple[float, float]:
    """(pitch, roll) in rad at time t (s) of a draw_attitude array (signs as there); (0, 0) for None."""
    if attitude is None:
        return 0.0, 0.0
    v = (attitude[:, :, 0] * np.sin(attitude[:, :, 1] * t + attitude[:, :, 2])).sum(axis=1)
    return float(v[0]), float(v[1])


def ego_state(world: World, t: float):
    """Ego at time t (s): 4x4 ego->global (the heading, then the body's pitch and roll of world.attitude, about
    the ego origin on the ground), global velocity (2,) m/s, yaw rate rad/s."""
    s = float(np.interp(t, world.ego_t, world.ego_s))
    v = float(np.interp(t, world.ego_t, world.ego_v))
    x, y, h = world.road.at(s, world.ego_d)
    h = float(h)
    T = yaw_transform(float(x), float(y), 0.0, h)
    pitch, roll = body_attitude(world.attitude, t)
    if pitch or roll:
        # about the ego origin (on the ground): x forward pitched by `pitch` (nose down > 0), then rolled
        T[:3, :3] = T[:3, :3] @ rot_pitch_roll(pitch, roll)
    return T, np.array([v * math.cos(h), v * math.sin(h)]), v * float(world.road.curvature(s))
