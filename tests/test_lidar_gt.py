"""labelgen.lidar_gt on analytic scenes built in code (exact cells), and on the real scene-0916.

Analytic scenes: the lidar sits 1.8 m above the ego origin, the ego drives along +x (0.5 m per
sweep, 20 Hz), every sweep sees the same global world (expressed in its own sensor frame),
and the target radar is at global (5, 0, 0.5) looking along +x, so grid cell (i, j) has its
centre at global (5.2 + 0.4 i, -9.8 + 0.4 j). Ground points (z = 0, never hits) cover
x in [-20, 70], y in [-20, 20] so the coverage hull holds the near part of the grid.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from labelgen.grid import DEFAULT_GRID, FREE, IGNORE, OCCUPIED, RADAR_CHANNELS, UNOBSERVED, GridSpec
from labelgen.lidar_gt import (LabelParams, aggregate_scene, clean_obstacles, fill_holes, fov_mask, label_frame,
                               moving_boxes_at, moving_instances, rasterize_polygon)
from labelgen.geometry import invert_transform, yaw_transform as T
from labelgen.nuscenes_io import Box, DataError, NuScenesIndex, Scene, Sweep
from realdata import REAL

G = DEFAULT_GRID
LIDAR_H = 1.8
DX = 0.5             # m of ego travel per sweep
DT = 50_000          # µs between sweeps
TARGET_X = 5.0
GROUND_X, GROUND_Y = (-20.0, 70.0), (-20.0, 20.0)


TARGET = T(TARGET_X, 0.0, 0.5)


def ground_points(step=0.5) -> np.ndarray:
    x, y = np.meshgrid(np.arange(GROUND_X[0], GROUND_X[1] + 1e-9, step),
                       np.arange(GROUND_Y[0], GROUND_Y[1] + 1e-9, step), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


def wall_points(x_wall, y=(-15.0, 15.0)) -> np.ndarray:
    ys = np.arange(y[0], y[1] + 1e-9, 0.05)
    zs = np.arange(0.4, 2.41, 0.2)
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    return np.stack([np.full(yy.size, x_wall), yy.ravel(), zz.ravel()], 1)


CAR_X, CAR_Y0, CAR_V = TARGET_X + 12.2, -4.0, 5.0   # car heading +y at 5 m/s, centre x fixed
CAR_W, CAR_L, CAR_H = 1.8, 4.5, 1.5


def car_points(t_s: float) -> np.ndarray:
    """Outline (all four sides, 0.4..1.4 m high) of the car at time t (s), global frame."""
    cy = CAR_Y0 + CAR_V * t_s
    hw, hl = CAR_W / 2, CAR_L / 2
    side_y = np.arange(-hl, hl + 1e-9, 0.05)
    side_x = np.arange(-hw, hw + 1e-9, 0.05)
    xy = np.concatenate([np.stack([np.full_like(side_y, -hw), side_y], 1), np.stack([np.full_like(side_y, hw), side_y], 1),
                         np.stack([side_x, np.full_like(side_x, -hl)], 1), np.stack([side_x, np.full_like(side_x, hl)], 1)])
    xy = xy + [CAR_X, cy]
    zs = np.arange(0.4, 1.41, 0.25)
    return np.concatenate([np.column_stack([xy, np.full(len(xy), z)]) for z in zs])


def car_box(t_us: int, attributes=("vehicle.moving",), instance="car0") -> Box:
    yaw = math.pi / 2
    return Box(instance=instance, timestamp=t_us, center=np.array([CAR_X, CAR_Y0 + CAR_V * t_us * 1e-6, CAR_H / 2]),
               size=np.array([CAR_W, CAR_L, CAR_H]), rotation=np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]),
               category="vehicle.car", attributes=tuple(attributes))


def make_scene(tmp: Path, world, n_sweeps=10, boxes=(), name="analytic") -> Scene:
    """world(k, t_seconds) -> (M, 3) global points seen by sweep k; written as .pcd.bin files."""
    tmp.mkdir(parents=True, exist_ok=True)
    s2e = T(z=LIDAR_H)
    sweeps = []
    for k in range(n_sweeps):
        e2g = T(x=k * DX)
        pts = world(k, k * DT * 1e-6)
        local = (pts - (e2g @ s2e)[:3, 3]).astype(np.float32)  # identity rotations: a translation
        raw = np.zeros((len(local), 5), np.float32)
        raw[:, :3] = local
        path = tmp / f"{name}_{k:03d}.pcd.bin"
        raw.tofile(path)
        sweeps.append(Sweep(token=f"lidar{k}", channel="LIDAR_TOP", timestamp=k * DT, path=path,
                            is_key_frame=(k % 10 == 0), sample_token=f"sample{k // 10}",
                            sensor_to_ego=s2e, ego_to_global=e2g))
    return Scene(name=name, token=name, description="", location="", sweeps={"LIDAR_TOP": sweeps},
                 boxes=sorted(boxes, key=lambda b: b.timestamp))


def expected_fov(grid=G, near_deg=60.0, near_range=70.0, far_deg=9.0, far_range=250.0) -> np.ndarray:
    """Independent FoV: cell centres within +-near_deg up to near_range or +-far_deg up to far_range."""
    i, j = np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij")
    x = grid.x_min + (i + 0.5) * grid.res
    y = grid.y_min + (j + 0.5) * grid.res
    r = np.sqrt(x * x + y * y)
    az = np.degrees(np.arctan2(np.abs(y), x))
    return ((az <= near_deg) & (r <= near_range)) | ((az <= far_deg) & (r <= far_range))


def hull_cells(agg, sensor_to_global=TARGET) -> np.ndarray:
    return rasterize_polygon(agg.hull, invert_transform(sensor_to_global), G)


def cell_global_x(rows):
    return TARGET_X + G.x_min + (np.asarray(rows) + 0.5) * G.res


# ---------------------------------------------------------------- (a) wall

@pytest.fixture(scope="module")
def wall_scene(tmp_path_factory):
    ground = ground_points()
    wall = wall_points(TARGET_X + 20.25)   # grid row 50 (x in [20.0, 20.4))
    pts = np.concatenate([ground, wall])
    return make_scene(tmp_path_factory.mktemp("wall"), lambda k, t: pts)


@pytest.fixture(scope="module")
def wall_labels(wall_scene):
    agg = aggregate_scene(wall_scene)
    return agg, label_frame(agg, TARGET)


def test_wall_free_occupied_unobserved(wall_labels):
    agg, lab = wall_labels
    fov, hull = expected_fov(), hull_cells(agg)
    seen = fov & hull
    # the hull holds everything up to ~2 m before the end of the ground points
    rows = np.arange(G.rows)
    assert hull[cell_global_x(rows) < GROUND_X[1] - 2.0].all()
    exp = np.full(G.shape, IGNORE, np.uint8)
    exp[:50][seen[:50]] = FREE
    exp[50][seen[50]] = OCCUPIED
    exp[51:][seen[51:]] = UNOBSERVED
    assert np.array_equal(lab, exp)
    assert (lab[50] == OCCUPIED).all()          # the whole wall row is seen
    assert (lab[51:] != FREE).all() and (lab[:50] != OCCUPIED).all()
    # straight ahead: free right up to the wall, unobserved right behind it
    assert lab[49, 25] == FREE and lab[50, 25] == OCCUPIED and lab[51, 25] == UNOBSERVED


def test_wall_hits_count_distinct_sweeps(wall_scene, wall_labels):
    agg, _ = wall_labels
    assert agg.n_sweeps == 10
    assert agg.n_points == sum(os.path.getsize(s.path) // 20 for s in wall_scene.sweeps["LIDAR_TOP"])
    # every wall point lies in one 0.1 m column of the raster; each sweep hits it once
    assert agg.hits.max() == 10
    cols = np.nonzero(agg.hits.any(1))[0]
    assert len(cols) == 1
    assert agg.x0 + cols[0] * agg.fine_res <= TARGET_X + 20.25 < agg.x0 + (cols[0] + 1) * agg.fine_res + 1e-9
    # ground (z = 0) and the band above 2.5 m never hit
    assert agg.hits.sum() == 10 * np.count_nonzero(agg.hits)
    np.testing.assert_allclose(agg.sensor_xy, [[k * DX, 0.0] for k in range(10)])


def test_wall_too_few_sweeps_is_not_an_obstacle(tmp_path):
    # the wall is seen by 5 sweeps only: 5 x (4 fine columns hit at most 1 of the 4 sample rows) ... below
    # min_hits when the raster is sampled only once per cell
    ground, wall = ground_points(), wall_points(TARGET_X + 20.25)
    scene = make_scene(tmp_path, lambda k, t: np.concatenate([ground, wall]) if k < 5 else ground)
    agg = aggregate_scene(scene)
    assert agg.hits.max() == 5
    params = LabelParams(samples_per_cell=1)
    lab = label_frame(agg, TARGET, params)
    assert not (lab == OCCUPIED).any()
    # with 4 x 4 samples per cell four sample points fall in the wall column: 4 x 5 = 20 >= 6
    assert (label_frame(agg, TARGET)[50] == OCCUPIED).all()


# ---------------------------------------------------------------- (b) no obstacles, (c) hull and FoV

@pytest.fixture(scope="module")
def ground_only(tmp_path_factory):
    ground = ground_points()
    scene = make_scene(tmp_path_factory.mktemp("ground"), lambda k, t: ground)
    agg = aggregate_scene(scene)
    return agg, label_frame(agg, TARGET)


def test_ground_only_is_free_inside_hull_and_fov(ground_only):
    agg, lab = ground_only
    assert agg.hits.sum() == 0
    assert not (lab == OCCUPIED).any() and not (lab == UNOBSERVED).any()
    seen = expected_fov() & hull_cells(agg)
    assert np.array_equal(lab == FREE, seen)
    assert np.array_equal(lab == IGNORE, ~seen)
    assert (lab == FREE).sum() > 0.5 * G.rows * G.cols * (GROUND_X[1] - TARGET_X) / 86.0


def test_outside_hull_is_ignore(ground_only):
    agg, lab = ground_only
    minx, miny, maxx, maxy = agg.hull.bounds
    # the hull is the ground's extent up to the 1 m coverage voxels
    assert GROUND_X[1] - 1.0 <= maxx <= GROUND_X[1] + 1.0
    assert GROUND_X[0] - 1.0 <= minx <= GROUND_X[0] + 1.0
    rows = np.arange(G.rows)
    gx = cell_global_x(rows)
    assert (lab[gx > GROUND_X[1] + 1.5] == IGNORE).all()       # beyond the lidar coverage
    inside = gx < GROUND_X[1] - 1.5
    assert (lab[inside][expected_fov()[inside]] == FREE).all()
    # rasterize_polygon: cell centres in the polygon, up to the boundary cells
    import shapely
    x, y = G.cell_centers()
    cx, cy = (x + TARGET_X).ravel(), y.ravel()
    truth = shapely.contains_xy(agg.hull, cx, cy).reshape(G.shape)
    mism = hull_cells(agg) != truth
    if mism.any():
        d = shapely.distance(agg.hull.exterior, shapely.points(cx[mism.ravel()], cy[mism.ravel()]))
        assert d.max() <= G.res


def test_fov_mask_exact_cells():
    fov = fov_mask(G, LabelParams())
    assert np.array_equal(fov, expected_fov())
    # last column (y = 9.8): the 60 deg edge lies at x = 9.8 / tan 60 = 5.66 m, between rows 13 and 14
    assert not fov[13, 49] and fov[14, 49] and not fov[13, 0] and fov[14, 0]
    assert not fov[0, 0] and not fov[0, 49] and fov[0, 24] and fov[0, 25]
    # beyond 70 m only the +-9 deg far sector: all of the 20 m wide grid lies in it from x = 63.1 m on
    assert fov[G.rows - 1].all()
    # a 40 m wide grid, column 80 (centre y = 12.2 m): the near sector ends at r = 70 m (x <= 68.93 m,
    # row 171) and starts at 60 deg (x >= 12.2 / tan 60 deg = 7.04 m, row 18); the far sector starts at
    # 9 deg (x >= 12.2 / tan 9 deg = 77.03 m, row 193)
    wide = GridSpec(x_min=0.0, x_max=86.0, y_min=-20.0, y_max=20.0, res=0.4)
    fw = fov_mask(wide, LabelParams())
    assert np.array_equal(fw, expected_fov(wide))
    col = fw[:, 80]
    assert not col[:18].any() and col[18:172].all() and not col[172:193].any() and col[193:].all()
    fw2 = fov_mask(wide, LabelParams(fov_far_deg=20.0))      # a wider far sector closes the gap
    assert fw2[:, 80][18:].all()


def test_fov_cells_ignore_in_labels(wall_labels, ground_only):
    for _, lab in (wall_labels, ground_only):
        assert (lab[~expected_fov()] == IGNORE).all()
        assert lab[13, 49] == IGNORE and lab[13, 0] == IGNORE
        assert lab[14, 49] == FREE and lab[14, 0] == FREE


# ---------------------------------------------------------------- (d) moving objects

N_MOVING = 21  # 1 s; keyframe boxes at 0, 0.5, 1.0 s


@pytest.fixture(scope="module")
def moving_scene(tmp_path_factory):
    ground = ground_points()
    boxes = [car_box(k * DT) for k in (0, 10, 20)]
    return make_scene(tmp_path_factory.mktemp("moving"), lambda k, t: np.concatenate([ground, car_points(t)]),
                      n_sweeps=N_MOVING, boxes=boxes)


def _trail_cells():
    """Grid cells (rows, cols) that the car's sides sweep over, well inside the trail."""
    x0 = CAR_X - TARGET_X
    rows = np.arange(int((x0 - CAR_W / 2) / G.res), int((x0 + CAR_W / 2) / G.res) + 1)
    y_lo, y_hi = CAR_Y0 - CAR_L / 2, CAR_Y0 + CAR_V * (N_MOVING - 1) * DT * 1e-6 + CAR_L / 2
    cols = np.arange(int((y_lo - G.y_min) / G.res), int((y_hi - G.y_min) / G.res) + 1)
    return rows, cols


def test_moving_object_removed(moving_scene):
    assert moving_instances(moving_scene, 1.0) == {"car0"}
    agg = aggregate_scene(moving_scene, LabelParams(remove_moving=True))
    assert agg.hits.sum() == 0          # every car return fell in its (interpolated) box
    lab = label_frame(agg, TARGET, LabelParams(remove_moving=True))
    assert not (lab == OCCUPIED).any()
    rows, cols = _trail_cells()
    assert (lab[np.ix_(rows, cols)] == FREE).all()


def test_moving_object_kept_leaves_a_trail(moving_scene):
    params = LabelParams(remove_moving=False)
    agg = aggregate_scene(moving_scene, params)
    assert agg.hits.sum() > 0
    lab = label_frame(agg, TARGET, params)
    occ = lab == OCCUPIED
    rows, cols = _trail_cells()
    trail = np.zeros(G.shape, bool)
    trail[np.ix_(rows, cols)] = True
    assert occ[trail].sum() >= 20
    # the trail spans most of the car's path (y from -6.25 to 3.25 m)
    assert np.ptp(np.nonzero(occ.any(0))[0]) * G.res >= 6.0
    assert not occ[~trail].any()


def test_moving_attribute_or_displacement(moving_scene):
    # no attribute, but 5 m of displacement -> moving; parked, attribute-free, 0 m -> static
    parked = [Box("p", k * DT, np.array([20.0, 5.0, 0.8]), np.array([1.8, 4.5, 1.5]), np.array([1.0, 0, 0, 0]),
                  "vehicle.car", ("vehicle.parked",)) for k in (0, 10, 20)]
    ped = [Box("ped", k * DT, np.array([20.0, -5.0, 0.8]), np.array([0.6, 0.6, 1.7]), np.array([1.0, 0, 0, 0]),
               "human.pedestrian.adult", ("pedestrian.moving",) if k == 10 else ("pedestrian.standing",))
           for k in (0, 10, 20)]
    silent = [car_box(k * DT, attributes=(), instance="silent") for k in (0, 20)]
    # unattributed, out 3 m and back: it moved, though its first and last boxes coincide
    back = [Box("back", k * DT, np.array([30.0 + (3.0 if k == 10 else 0.0), 8.0, 0.8]), np.array([1.8, 4.5, 1.5]),
                np.array([1.0, 0, 0, 0]), "vehicle.car", ()) for k in (0, 10, 20)]
    scene = Scene("s", "s", "", "", {}, sorted(parked + ped + silent + back, key=lambda b: b.timestamp))
    assert moving_instances(scene, 1.0) == {"ped", "silent", "back"}
    assert moving_instances(scene, 6.0) == {"ped"}


def test_moving_boxes_interpolated():
    boxes = [car_box(0), car_box(500_000), car_box(1_000_000)]
    scene = Scene("s", "s", "", "", {}, boxes)
    b = moving_boxes_at(scene, {"car0"}, 250_000, margin=0.3)
    assert b.shape == (1, 6)
    cx, cy, c, s, hl, hw = b[0]
    np.testing.assert_allclose([cx, cy], [CAR_X, CAR_Y0 + CAR_V * 0.25], atol=1e-9)
    np.testing.assert_allclose([c, s], [0.0, 1.0], atol=1e-9)       # heading +y
    np.testing.assert_allclose([hl, hw], [CAR_L / 2 + 0.3, CAR_W / 2 + 0.3])
    # within 0.25 s outside the track the nearest box is used; beyond it, none
    np.testing.assert_allclose(moving_boxes_at(scene, {"car0"}, 1_200_000, 0.0)[0, :2], [CAR_X, CAR_Y0 + CAR_V])
    assert moving_boxes_at(scene, {"car0"}, 1_300_000, 0.0).shape == (0, 6)
    assert moving_boxes_at(scene, {"car0"}, -300_000, 0.0).shape == (0, 6)
    assert moving_boxes_at(scene, set(), 250_000, 0.0).shape == (0, 6)
    # yaw interpolation takes the short way round (+170 deg -> -170 deg passes 180 deg)
    q = lambda yaw: np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    b0 = Box("r", 0, np.zeros(3), np.ones(3), q(math.radians(170)), "vehicle.car", ())
    b1 = Box("r", 1000, np.zeros(3), np.ones(3), q(math.radians(-170)), "vehicle.car", ())
    r = moving_boxes_at(Scene("s", "s", "", "", {}, [b0, b1]), {"r"}, 500, 0.0)
    np.testing.assert_allclose(r[0, 2:4], [-1.0, 0.0], atol=1e-9)


def test_missing_lidar_is_a_data_error(tmp_path):
    scene = make_scene(tmp_path, lambda k, t: ground_points(2.0), n_sweeps=2)
    scene.sweeps["LIDAR_TOP"][1].path.unlink()
    with pytest.raises(DataError, match="does not exist"):
        aggregate_scene(scene)
    with pytest.raises(DataError, match="no LIDAR_TOP"):
        aggregate_scene(Scene("empty", "e", "", ""))


# ---------------------------------------------------------------- (e) morphology

def test_fill_holes_ring():
    m = np.zeros((20, 20), np.uint8)
    m[5:12, 5:12] = 1
    m[6:11, 6:11] = 0                     # a 7x7 ring with a 5x5 hole
    out = fill_holes(m)
    exp = np.zeros_like(m)
    exp[5:12, 5:12] = 1
    assert out.dtype == np.uint8 and np.array_equal(out, exp)
    # a ring open on one side is not a hole; nor is background along the border
    m[8, 11] = 0
    assert np.array_equal(fill_holes(m), m)
    b = np.zeros((6, 6), np.uint8)
    b[:, 2] = 1                           # a wall from border to border: both sides touch the border
    assert np.array_equal(fill_holes(b), b)
    c = np.zeros((6, 6), np.uint8)
    c[0:3, 0:3] = 1
    c[0:2, 0:2] = 0                       # corner pocket open to the border
    assert np.array_equal(fill_holes(c), c)


def test_clean_obstacles_closing():
    p = LabelParams()  # dilate 3, erode 3
    m = np.zeros((15, 15), np.uint8)
    m[7, 7] = 1                           # an isolated pixel survives closing
    assert np.array_equal(clean_obstacles(m, p), m)
    e = np.zeros((15, 15), np.uint8)
    e[0, 0] = 1                           # so does one in the corner (erosion replicates the border)
    e[14, 7] = 1
    assert np.array_equal(clean_obstacles(e, p), e)
    g = np.zeros((15, 15), np.uint8)
    g[7, 5] = g[7, 7] = 1                 # a one-cell gap is bridged
    exp = g.copy()
    exp[7, 6] = 1
    assert np.array_equal(clean_obstacles(g, p), exp)
    far = np.zeros((15, 15), np.uint8)
    far[7, 4] = far[7, 8] = 1             # a three-cell gap is not
    assert np.array_equal(clean_obstacles(far, p), far)
    ring = np.zeros((15, 15), np.uint8)
    ring[3:10, 3:10] = 1
    ring[4:9, 4:9] = 0                    # dilation + hole filling + erosion: a solid block
    exp = np.zeros_like(ring)
    exp[3:10, 3:10] = 1
    assert np.array_equal(clean_obstacles(ring, p), exp)
    line = np.zeros((15, 15), np.uint8)
    line[:, 6] = 1                        # a border-to-border line stays one cell wide
    assert np.array_equal(clean_obstacles(line, p), line)
    assert np.array_equal(clean_obstacles(m, LabelParams(dilate=1, erode=1)), m)


# ---------------------------------------------------------------- (f) the real scene

real_only = pytest.mark.real  # the real scene in ../shared is part of the test data


@pytest.fixture(scope="module")
def real(request):
    index = NuScenesIndex(REAL, "v1.0-mini")
    scene = index.scene(index.scene_names[0])
    agg = aggregate_scene(scene)
    fov = fov_mask(G, LabelParams())
    labels = {ch: [label_frame(agg, sw.sensor_to_global, fov=fov) for sw in scene.sweeps[ch]] for ch in RADAR_CHANNELS}
    return index, scene, agg, labels


@real_only
def test_real_labels_every_radar_keyframe(real):
    index, scene, agg, labels = real
    assert agg.n_sweeps == 41 and agg.hull is not None
    codes = set()
    for ch in RADAR_CHANNELS:
        assert len(labels[ch]) == len(scene.sweeps[ch]) == 41
        for lab in labels[ch]:
            assert lab.shape == G.shape and lab.dtype == np.uint8
            assert set(np.unique(lab).tolist()) <= {FREE, OCCUPIED, UNOBSERVED, IGNORE}
            assert (lab[~fov_mask(G, LabelParams())] == IGNORE).all()
            codes |= set(np.unique(lab).tolist())
    assert codes == {FREE, OCCUPIED, UNOBSERVED, IGNORE}
    # each radar sees free space and obstacles somewhere in the scene
    for ch in RADAR_CHANNELS:
        assert any((lab == FREE).any() for lab in labels[ch]), ch
        assert any((lab == OCCUPIED).any() for lab in labels[ch]), ch


@real_only
def test_real_free_space_in_front_of_radar_front(real):
    _, _, _, labels = real
    near = np.array([(lab[5:15, 20:30] == FREE).mean() for lab in labels["RADAR_FRONT"]])
    # measured: 1.0 in 34 of 41 frames, median 1.0 (the ego stops behind a car at the end)
    assert np.median(near) >= 0.9
    assert (near >= 0.8).mean() >= 0.8


@real_only
def test_real_occupied_cells_line_up_with_parked_cars(real):
    index, scene, _, labels = real
    x, y = G.cell_centers()
    sample_ts = {s["token"]: s["timestamp"] for s in index.tables["sample"]}
    rng = np.random.default_rng(0)
    car_d, rand_d = [], []
    for ch in RADAR_CHANNELS:
        for sw, lab in zip(scene.sweeps[ch], labels[ch]):
            occ = lab == OCCUPIED
            if not occ.any():
                continue
            ox, oy = x[occ], y[occ]
            g2s = invert_transform(sw.sensor_to_global)
            t = sample_ts[sw.sample_token]
            for b in scene.boxes:
                if b.timestamp != t or "vehicle.parked" not in b.attributes:
                    continue
                p = g2s[:3, :3] @ b.center + g2s[:3, 3]
                r, c, inside = G.to_cells(p[None, :2])
                if not inside[0] or lab[r[0], c[0]] in (IGNORE, UNOBSERVED):   # outside grid/FoV/hull or hidden
                    continue
                car_d.append(np.hypot(ox - p[0], oy - p[1]).min())
            seen = np.argwhere((lab == FREE) | (lab == OCCUPIED))  # chance: random observed cells
            for k in rng.choice(len(seen), size=min(20, len(seen)), replace=False):
                rr, cc = seen[k]
                rand_d.append(np.hypot(ox - x[rr, cc], oy - y[rr, cc]).min())
    car_d, rand_d = np.array(car_d), np.array(rand_d)
    assert len(car_d) >= 100
    hit_car, hit_rand = (car_d <= 1.0).mean(), (rand_d <= 1.0).mean()
    # measured on scene-0916: 0.93 of 460 parked-car centres vs 0.39 of random observed cells
    assert hit_car >= 0.8, hit_car
    assert hit_car >= hit_rand + 0.3, (hit_car, hit_rand)


def test_label_params_round_trip():
    p = LabelParams(remove_moving=False, ego_box=(-1.0, 4.0, -1.0, 1.0))
    d = p.to_dict()
    assert d["ego_box"] == [-1.0, 4.0, -1.0, 1.0]
    assert LabelParams.from_dict(d) == p and LabelParams.from_dict(LabelParams().to_dict()) == LabelParams()
