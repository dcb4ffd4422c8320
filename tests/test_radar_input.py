"""labelgen.radar_input: cluster filters, ego-motion warp into the target frame, rasterisation."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from labelgen.grid import DEFAULT_GRID, GridSpec
from labelgen.common.errors import ConfigError
from labelgen.geometry import invert_transform, yaw_transform as T
from labelgen.nuscenes_io import RADAR_COL, RADAR_FIELDS, Sweep
from labelgen.radar_input import STATIC_DYNPROP, RadarParams, WindowPoints, input_grids, keep_mask, rasterize, target_indices, warp_sweep, window_points

C = RADAR_COL


def clusters(rows: list[dict]) -> np.ndarray:
    """(N, 18) float32: defaults valid (invalid_state 0), unambiguous (ambig 3), stationary (dyn 1), v = 0."""
    out = np.zeros((len(rows), len(RADAR_FIELDS)), np.float32)
    out[:, C["ambig_state"]] = 3
    out[:, C["dyn_prop"]] = 1
    for i, r in enumerate(rows):
        for k, v in r.items():
            if k == "v":
                out[i, C["vx_comp"]], out[i, C["vy_comp"]] = v
            else:
                out[i, C[k]] = v
    return out


# ---------------------------------------------------------------- keep_mask

FILTER_ROWS = [
    {},                                            # 0 static by both
    {"dyn_prop": 0, "v": (5.0, 0.0)},              # 1 moving by both
    {"dyn_prop": 1, "v": (3.0, 0.0)},              # 2 fast but dyn_prop stationary
    {"dyn_prop": 0, "v": (0.5, 0.5)},              # 3 slow but dyn_prop moving
    {"dyn_prop": 7, "v": (1.0, 0.0)},              # 4 speed exactly max_speed (kept), stopped
    {"dyn_prop": 3, "v": (0.0, -1.0001)},          # 5 just above max_speed, stationary candidate
    {"dyn_prop": 5, "v": (0.0, 0.0)},              # 6 crossing stationary
    {"dyn_prop": 2, "v": (0.0, 0.0)},              # 7 oncoming (not static by dyn_prop)
    {"invalid_state": 1},                          # 8 invalid
    {"ambig_state": 2},                            # 9 ambiguous
    {"dyn_prop": 6, "v": (0.6, -0.7), "vx": 20.0, "vy": 3.0},  # 10 raw (uncompensated) v is not used
]


@pytest.mark.parametrize("mode, expected", [
    ("velocity", [0, 3, 4, 6, 7, 10]),
    ("dynprop", [0, 2, 4, 5, 6]),
    ("both", [0, 4, 6]),
    ("none", [0, 1, 2, 3, 4, 5, 6, 7, 10]),
])
def test_keep_mask_dynamic_filters(mode, expected):
    pts = clusters(FILTER_ROWS)
    keep = keep_mask(pts, RadarParams(dynamic_filter=mode))
    assert keep.dtype == bool and keep.shape == (len(FILTER_ROWS),)
    assert np.nonzero(keep)[0].tolist() == expected


def test_keep_mask_quality_and_speed_parameters():
    pts = clusters(FILTER_ROWS)
    p = RadarParams(dynamic_filter="none", invalid_states=(0, 1), ambig_states=(2, 3))
    assert keep_mask(pts, p).all()
    assert np.nonzero(keep_mask(pts, RadarParams(dynamic_filter="none", ambig_states=(2,))))[0].tolist() == [9]
    assert np.nonzero(keep_mask(pts, RadarParams(max_speed=5.0)))[0].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 10]
    assert STATIC_DYNPROP == (1, 3, 5, 7)
    assert keep_mask(np.zeros((0, 18), np.float32), RadarParams()).shape == (0,)


def test_radar_params_rejects_unknown_filter():
    with pytest.raises(ConfigError, match="^dynamic_filter 'speed'") as e:
        RadarParams(dynamic_filter="speed")
    assert e.value.param == "dynamic_filter"
    d = RadarParams().to_dict()
    assert d == {"dynamic_filter": "velocity", "max_speed": 1.0, "invalid_states": [0], "ambig_states": [3]}


# ---------------------------------------------------------------- warp

RADAR_TO_EGO = T(3.4, 0.6, 0.5, yaw=math.radians(20))
P_GLOBAL = np.array([130.0, 42.0, 0.7])


def sweeps_with_motion(n=5):
    """Radar sweeps while the ego drives ~13 m/s and yaws 6 deg per sweep, global offset (100, 30)."""
    out = []
    for k in range(n):
        e2g = T(100 + 1.0 * k, 30 + 0.3 * k, 0.0, yaw=math.radians(6 * k))
        out.append(Sweep(token=f"r{k}", channel="RADAR_FRONT", timestamp=75_000 * k, path=Path("/nonexistent"),
                         is_key_frame=False, sample_token="s", sensor_to_ego=RADAR_TO_EGO, ego_to_global=e2g))
    return out


def in_sensor(sw: Sweep, p_global) -> np.ndarray:
    return (invert_transform(sw.sensor_to_global) @ np.append(p_global, 1.0))[:3]


def test_static_point_lands_in_one_cell_after_warp():
    sws = sweeps_with_motion()
    target = sws[-1]
    window = []
    for k, sw in enumerate(sws):
        local = in_sensor(sw, P_GLOBAL)
        raw = clusters([{"x": local[0], "y": local[1], "z": local[2], "rcs": float(k)}])
        window.append((len(sws) - 1 - k, 0, sw, raw))
    # the point is seen at different sensor-frame places in each sweep (the ego moves and yaws) ...
    local_xy = np.array([w[3][0, :2] for w in window])
    r, c, _ = DEFAULT_GRID.to_cells(local_xy.astype(np.float64))
    assert len(set(zip(r.tolist(), c.tolist()))) == len(sws)
    wp = window_points(window, target, RadarParams())
    exp = in_sensor(target, P_GLOBAL)[:2]
    assert wp.xy.dtype == np.float32 and wp.xy.shape == (len(sws), 2)
    np.testing.assert_allclose(wp.xy, np.broadcast_to(exp, (len(sws), 2)), atol=1e-4)
    # ... and in one cell after the warp
    grid = rasterize(wp.xy)
    assert grid.sum() == 1
    rr, cc, inside = DEFAULT_GRID.to_cells(exp[None])
    assert inside[0] and grid[rr[0], cc[0]] == 1
    assert wp.age.tolist() == [4, 3, 2, 1, 0] and wp.rcs.tolist() == [0, 1, 2, 3, 4]
    assert wp.radar.tolist() == [0] * 5 and wp.age.dtype == np.uint8 and wp.radar.dtype == np.uint8


def test_sensor_xy_is_the_source_radar_in_the_target_frame():
    sws = sweeps_with_motion()
    target = sws[-1]
    g2t = invert_transform(target.sensor_to_global)
    window = [(4 - k, 1, sw, clusters([{"x": 10.0 + k}, {"x": 20.0 + k}])) for k, sw in enumerate(sws)]
    wp = window_points(window, target, RadarParams())
    for k, sw in enumerate(sws):
        exp = (g2t @ sw.sensor_to_global)[:2, 3]
        np.testing.assert_allclose(wp.sensor_xy[2 * k:2 * k + 2], [exp, exp], atol=1e-5)
    np.testing.assert_allclose(wp.sensor_xy[-1], [0.0, 0.0], atol=1e-6)  # the target sweep's own radar
    assert wp.radar.tolist() == [1] * 10


def test_velocity_is_rotated_into_the_target_frame():
    target = Sweep("t", "RADAR_FRONT", 0, Path("/x"), True, "s", T(), T(10, 0, 0))
    rotated = Sweep("s", "RADAR_FRONT_LEFT", 0, Path("/x"), True, "s", T(yaw=math.pi / 2), T(10, 0, 0))
    pts = clusters([{"x": 5.0, "y": 0.0, "v": (0.8, 0.0)}])
    wp = window_points([(0, 1, rotated, pts)], target, RadarParams())
    np.testing.assert_allclose(wp.v, [[0.0, 0.8]], atol=1e-7)   # along sensor x of a radar turned 90 deg -> target y
    np.testing.assert_allclose(wp.xy, [[0.0, 5.0]], atol=1e-6)
    xy, v, sensor = warp_sweep(pts, rotated, invert_transform(target.sensor_to_global))
    np.testing.assert_allclose(v, [[0.0, 0.8]], atol=1e-9)
    # translation does not enter the velocity
    moved = Sweep("m", "RADAR_FRONT", 0, Path("/x"), True, "s", T(1.0, 2.0, 0.5, yaw=math.pi), T(10, 0, 0))
    xy, v, sensor = warp_sweep(pts, moved, invert_transform(target.sensor_to_global))
    np.testing.assert_allclose(v, [[-0.8, 0.0]], atol=1e-9)
    np.testing.assert_allclose(sensor, [1.0, 2.0])
    np.testing.assert_allclose(xy, [[-4.0, 2.0]], atol=1e-9)


def test_window_points_filters_before_warp_and_handles_empty():
    sws = sweeps_with_motion(2)
    pts = clusters([{"x": 5.0}, {"x": 6.0, "v": (4.0, 0.0)}, {"x": 7.0, "invalid_state": 3}])
    wp = window_points([(0, 0, sws[-1], pts)], sws[-1], RadarParams())
    np.testing.assert_allclose(wp.xy, [[5.0, 0.0]], atol=1e-6)
    wp = window_points([(0, 0, sws[-1], pts)], sws[-1], RadarParams(dynamic_filter="none"))
    np.testing.assert_allclose(wp.xy, [[5.0, 0.0], [6.0, 0.0]], atol=1e-6)
    empty = window_points([], sws[-1], RadarParams())
    assert empty.xy.shape == (0, 2) and empty.age.shape == (0,) and empty.xy.dtype == np.float32
    none_kept = window_points([(0, 0, sws[-1], pts[2:])], sws[-1], RadarParams())
    assert none_kept.xy.shape == (0, 2) and none_kept.sensor_xy.shape == (0, 2)


# ---------------------------------------------------------------- rasterise

def test_rasterize_cell_boundaries_binary_grid():
    g = GridSpec(x_min=0.0, x_max=4.0, y_min=-2.0, y_max=2.0, res=0.5)   # exact binary fractions
    pts = np.array([
        [0.0, -2.0],      # the corner: row 0, col 0
        [0.5, 0.0],       # on a row boundary -> row 1; y = 0 -> col 4
        [0.4999, -0.0001],  # just before -> row 0, col 3
        [3.9999, 1.9999],  # last cell
        [4.0, 0.0],       # x_max is outside
        [1.0, 2.0],       # y_max is outside
        [-1e-6, 0.0],     # behind the sensor
        [1.0, -2.0001],   # right of the grid
    ])
    out = rasterize(pts, g)
    exp = np.zeros((8, 8), np.uint8)
    exp[0, 0] = exp[1, 4] = exp[0, 3] = exp[7, 7] = 1
    assert out.dtype == np.uint8 and np.array_equal(out, exp)
    assert np.array_equal(rasterize(pts.astype(np.float32), g), exp)
    # repeated points stay binary
    assert rasterize(np.repeat(pts[:1], 5, 0), g).max() == 1
    assert rasterize(np.zeros((0, 2)), g).sum() == 0


def test_rasterize_default_grid():
    # x = 2.0 is the boundary of rows 4 and 5: it belongs to row 5; x = 1.9999 to row 4
    pts = np.array([[0.2, 0.2], [0.8, -10.0], [85.9, 9.9], [2.0, -0.2], [1.9999, -0.2], [86.0, 0.0], [5.0, 10.0]])
    out = rasterize(pts)
    assert out.shape == (215, 50)
    assert sorted(map(tuple, np.argwhere(out).tolist())) == [(0, 25), (2, 0), (4, 24), (5, 24), (214, 49)]


def test_input_grids_nest_over_k():
    rng = np.random.default_rng(1)
    n = 4000
    wp = WindowPoints(xy=np.column_stack([rng.uniform(-5, 90, n), rng.uniform(-12, 12, n)]).astype(np.float32),
                      sensor_xy=np.zeros((n, 2), np.float32), rcs=np.zeros(n, np.float32),
                      v=np.zeros((n, 2), np.float32), age=rng.integers(0, 20, n).astype(np.uint8),
                      radar=np.zeros(n, np.uint8))
    g = input_grids(wp, [1, 5, 20])
    assert sorted(g) == [1, 5, 20]
    for k in (1, 5, 20):
        assert g[k].dtype == np.uint8 and g[k].shape == DEFAULT_GRID.shape
        assert np.array_equal(g[k], rasterize(wp.xy[wp.age < k]))
    assert (g[1] <= g[5]).all() and (g[5] <= g[20]).all()
    assert g[1].sum() < g[5].sum() < g[20].sum()
    assert np.array_equal(g[20], rasterize(wp.xy))


def test_target_indices():
    assert target_indices(41, 20, 20) == [19, 39]
    assert target_indices(40, 20, 20) == [19, 39]
    assert target_indices(39, 20, 20) == [19]
    assert target_indices(19, 20, 20) == []
    assert target_indices(41, 5, 5) == [4, 9, 14, 19, 24, 29, 34, 39]
    assert target_indices(8, 5, 1) == [4, 5, 6, 7]
    assert target_indices(3, 1, 1) == [0, 1, 2]
    assert target_indices(0, 1, 1) == []


# ---------------------------------------------------------------- keyframe windows (--sweeps keyframes)

def test_keyframes_window_holds_only_keyframes_warped_by_their_poses():
    """A radar at 12 Hz with every 6th sweep a keyframe (2 Hz), the ego driving 10 m/s and yawing
    3 deg per sweep. Each sweep sees the static point P_GLOBAL and one tag point 0.1 m x its sweep
    index east of it, so each warped tag says which sweep it came from.
    A keyframes-only K = 3 window of the last keyframe must hold exactly keyframes 36, 42, 48 (ages
    2, 1, 0), and every point must sit where the target pose puts it (computed here by hand)."""
    from labelgen.build import BuildConfig
    from labelgen.window import window_sweeps
    from labelgen.nuscenes_io import Scene

    sx, sy, syaw = 3.4, 0.6, math.radians(20)  # RADAR_TO_EGO
    sws, raw = [], {}
    for i in range(49):
        ex, ey, eyaw = 100 + 10 / 12 * i, 30.0, math.radians(3 * i)
        sw = Sweep(token=f"r{i}", channel="RADAR_FRONT", timestamp=83_333 * i, path=Path("/nonexistent"),
                   is_key_frame=i % 6 == 0, sample_token=f"s{i // 6}", sensor_to_ego=RADAR_TO_EGO,
                   ego_to_global=T(ex, ey, 0.0, yaw=eyaw))
        sws.append(sw)
        tag = P_GLOBAL + np.array([0.1 * i, 0.0, 0.0])
        loc = [in_sensor(sw, p) for p in (P_GLOBAL, tag)]
        raw[sw.token] = clusters([{"x": p[0], "y": p[1], "z": p[2]} for p in loc])
    scene = Scene("analytic", "tok", "", "", {"RADAR_FRONT": sws})
    kf = scene.keyframes_only()
    assert [s.token for s in kf.sweeps["RADAR_FRONT"]] == [f"r{i}" for i in range(0, 49, 6)]
    assert target_indices(len(kf.sweeps["RADAR_FRONT"]), 3, 1) == [2, 3, 4, 5, 6, 7, 8]

    cfg = BuildConfig(frames=(1, 3), stride=1, sweeps="keyframes")
    window = window_sweeps(kf, 0, 8, cfg, raw)
    assert [(age, sw.token) for age, _, sw, _ in window] == [(2, "r36"), (1, "r42"), (0, "r48")]
    assert all(sw.is_key_frame for _, _, sw, _ in window)

    target = kf.sweeps["RADAR_FRONT"][-1]
    wp = window_points(window, target, RadarParams())

    def by_hand(p):  # global -> ego_t -> sensor_t with explicit trigonometry (ego at sweep 48)
        ex, ey, eyaw = 100 + 10 / 12 * 48, 30.0, math.radians(3 * 48)
        dx, dy = p[0] - ex, p[1] - ey
        xe, ye = math.cos(eyaw) * dx + math.sin(eyaw) * dy, -math.sin(eyaw) * dx + math.cos(eyaw) * dy
        xe, ye = xe - sx, ye - sy
        return math.cos(syaw) * xe + math.sin(syaw) * ye, -math.sin(syaw) * xe + math.cos(syaw) * ye

    exp = np.array([by_hand(p) for i in (36, 42, 48) for p in (P_GLOBAL, P_GLOBAL + [0.1 * i, 0.0, 0.0])])
    np.testing.assert_allclose(wp.xy, exp, atol=1e-4)
    assert wp.age.tolist() == [2, 2, 1, 1, 0, 0]
    # the static point lands in one cell for K = 3; K = 1 holds the target keyframe only
    grids = input_grids(wp, [1, 3])
    assert np.array_equal(grids[3], rasterize(exp)) and np.array_equal(grids[1], rasterize(exp[4:]))
    assert len({tuple(c) for c in np.array(DEFAULT_GRID.to_cells(exp[0::2].astype(np.float64))[:2]).T}) == 1
    # the same target in the all-sweeps chain (index 48) has sweeps 46, 47, 48: not keyframes
    assert [sw.token for _, _, sw, _ in window_sweeps(scene, 0, 48, cfg, raw)] == ["r46", "r47", "r48"]


# ---------------------------------------------------------------- the numba kernels against their numpy references

def _keep_mask_numpy(points: np.ndarray, params: RadarParams) -> np.ndarray:
    """keep_mask as numpy computed it before its numba pass: the reference."""
    keep = np.isin(points[:, C["invalid_state"]], params.invalid_states)
    keep &= np.isin(points[:, C["ambig_state"]], params.ambig_states)
    static_v = np.hypot(points[:, C["vx_comp"]], points[:, C["vy_comp"]]) <= params.max_speed
    static_d = np.isin(points[:, C["dyn_prop"]], STATIC_DYNPROP)
    f = params.dynamic_filter
    return keep & (static_v if f == "velocity" else static_d if f == "dynprop" else
                   static_v & static_d if f == "both" else True)


@pytest.mark.parametrize("mode", ["velocity", "dynprop", "both", "none"])
def test_keep_mask_equals_the_numpy_filter(mode):
    rng = np.random.default_rng(3)
    pts = np.zeros((400, len(RADAR_FIELDS)), np.float32)
    for f, hi in (("invalid_state", 18), ("ambig_state", 5), ("dyn_prop", 8)):
        pts[:, C[f]] = rng.integers(0, hi, len(pts))
    pts[:, C["vx_comp"]], pts[:, C["vy_comp"]] = rng.normal(0, 0.5, (2, len(pts)))
    pts[:4, C["vx_comp"]], pts[:4, C["vy_comp"]] = np.float32(0.3), 0.0  # speed == float32(0.3): numpy compares in float32
    for params in (RadarParams(dynamic_filter=mode),
                   RadarParams(dynamic_filter=mode, max_speed=0.3, invalid_states=(0, 1), ambig_states=(3, 4))):
        got, want = keep_mask(pts, params), _keep_mask_numpy(pts, params)
        assert got.dtype == np.bool_ and np.array_equal(got, want) and 0 < want.sum() < len(pts)


def test_the_warp_kernel_is_warp_sweeps_arithmetic_on_sweeps_of_0_1_2_and_many_points():
    # the kernel against numpy's statement of the warp: within one float32 ulp (bit for bit where numpy's BLAS
    # forms the products in the kernel's order, as OpenBLAS on an FMA core; another BLAS may round otherwise);
    # both window paths use the kernel, so they agree bit for bit on any machine (test_stream_window)
    from labelgen.geometry import make_transform
    from labelgen.radar_input import filtered_block, stream_window_points
    from labelgen.window import filter_sweep
    rng = np.random.default_rng(5)

    def pose():
        q = rng.normal(size=4)
        return make_transform(rng.normal(0, 300, 3), q / np.linalg.norm(q))
    sweeps = [Sweep(f"t{i}", "RADAR_FRONT", i, Path("x"), False, "s", pose(), pose()) for i in range(5)]
    params = RadarParams(dynamic_filter="none")
    raw = [clusters([{"x": float(x), "y": float(y), "z": float(z), "v": (float(a), float(b)), "rcs": float(r)}
                     for x, y, z, a, b, r in rng.normal(0, 40, (n, 6))]) for n in (0, 1, 2, 60, 7)]
    window = [(4 - i, i % 3, sweeps[i], raw[i]) for i in range(5)]
    got = stream_window_points([(a, ch, filter_sweep(sw, p, params)) for a, ch, sw, p in window], sweeps[4])
    same = window_points(window, sweeps[4], params)
    for f in ("xy", "sensor_xy", "rcs", "v", "age", "radar"):
        a, b = getattr(got, f), getattr(same, f)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f
    g2s = invert_transform(sweeps[4].sensor_to_global)
    parts = [warp_sweep(p[keep_mask(p, params)], sw, g2s) for _, _, sw, p in window]
    xy, v = (np.concatenate([q[j] for q in parts]).astype(np.float32) for j in (0, 1))
    sensor = np.concatenate([np.broadcast_to(q[2], (len(q[0]), 2)) for q in parts]).astype(np.float32)
    assert len(xy) == 70 and filtered_block(raw[3], params).shape == (60, 7)
    for a, b in ((got.xy, xy), (got.v, v), (got.sensor_xy, sensor)):
        np.testing.assert_array_max_ulp(a, b, maxulp=1)
