"""The synthetic radar where the lidar has no line of sight: through foliage, under vehicle bodies; the
driving side; the cluster-against-label table per radar and band."""
from __future__ import annotations

import math

import numpy as np

from labelgen.synth.radar import RadarModel, _first_surfaces
from labelgen.synth.world import (K_CAR, K_HEDGE, K_WALL, KEEP_LEFT_BLOCK, KEEP_LEFT_PER_BLOCK, MIRROR_Y, box_row,
                                  build_world, driving_side, ego_state, mirror_world)

GAMMA = 1.5          # dB/m one way
UNDER = 12.0         # dB two way
MODEL = RadarModel(foliage_db_per_m=GAMMA, under_body_loss_db=UNDER)


def _sensor(z: float = 0.5) -> np.ndarray:
    s2g = np.eye(4)
    s2g[2, 3] = z
    return s2g


def _scene(between: int | None, depth: float = 1.2):
    """A wall 20 m ahead (3 m high, 60 m wide); `between` a hedge (2 m high) or a car (1.5 m) 10 m ahead, `depth` m
    deep, as wide as the wall."""
    rows, kinds = [box_row(20.15, 0.0, 0.0, 3.0, 0.3, 60.0, 0.0)], [K_WALL]
    if between is not None:
        top = 2.0 if between == K_HEDGE else 1.5
        rows.append(box_row(10.0 + depth / 2.0, 0.0, 0.0, top, depth, 60.0, 0.0))
        kinds.append(between)
    return np.asarray(rows, np.float64), np.asarray(kinds, np.int64)


def test_a_hedge_attenuates_what_stands_behind_it_by_twice_its_path_length():
    # every ray that meets the wall crossed the hedge, the slab 10-11.2 m ahead: where it leaves it below its 2 m
    # top, its path inside is 1.2 m / (cos azimuth cos elevation), and the two-way loss is 2 x 1.5 dB/m x that
    # path, exactly; without the hedge nothing is lost
    boxes, kinds = _scene(K_HEDGE)
    _, ray, b, r, _, _, elev, dirs, loss, dr, _ = _first_surfaces(boxes, kinds, _sensor(), MODEL, None)
    wall = b == 0
    az = np.arctan2(dirs[wall, 1], dirs[wall, 0])
    under_top = 0.5 + 11.2 * np.tan(elev[wall]) / np.cos(az) < 2.0
    assert wall.sum() > 100 and under_top.sum() > 100
    expect = 2.0 * GAMMA * 1.2 / (np.cos(az) * np.cos(elev[wall]))
    assert np.allclose(loss[wall][under_top], expect[under_top], rtol=0, atol=1e-9)
    assert np.all(dr[wall] == 0.0)
    bare = _first_surfaces(*_scene(None), _sensor(), MODEL, None)
    assert np.all(bare[8] == 0.0) and (bare[2] == 0).sum() == wall.sum()


def test_foliage_returns_volume_clusters_from_inside_at_the_penetration_profile():
    # the volume clusters of the hedge: from its entry face, depth d inside drawn from the two-way penetration
    # profile exp(-2 a d) truncated at the chord; u = 0.5 (no rng) gives the profile's median, exactly (rays that
    # leave it through the far face, below its top)
    boxes, kinds = _scene(K_HEDGE)
    _, ray, b, r, _, _, elev, dirs, loss, dr, _ = _first_surfaces(boxes, kinds, _sensor(), MODEL, None)
    az_all = np.arctan2(dirs[:, 1], dirs[:, 0])
    vol = (b == 1) & (0.5 + 11.2 * np.tan(elev) / np.cos(az_all) < 2.0)
    az = az_all[vol]
    assert vol.sum() > 100 and np.all(loss[vol] == 0.0)
    assert np.allclose(r[vol], 10.0 / (np.cos(az) * np.cos(elev[vol])), atol=1e-9)   # the entry face
    a2 = 2.0 * GAMMA * math.log(10.0) / 10.0
    chord = 1.2 / (np.cos(az) * np.cos(elev[vol]))
    median = -np.log1p(-0.5 * (1.0 - np.exp(-a2 * chord))) / a2
    assert np.allclose(dr[vol], median, atol=1e-9) and np.all((dr[vol] > 0) & (dr[vol] < chord))


def test_the_wall_behind_a_hedge_is_detected_at_the_attenuated_rate(monkeypatch):
    # detections before the report steps (resolution cells, RCS floor, near field, cap): a strong wall (every
    # centre far above threshold) keeps every centre behind 1.2 m of hedge (7.2 dB two-way at most here); a weak
    # one loses detections, about as the logistic detection curve says for 4-7 dB less SNR
    from labelgen.synth import radar
    from labelgen.synth.radar import _detections
    monkeypatch.setattr(radar, "resolve_cells", lambda r, *_: np.ones(len(r), bool))
    got = {}
    for name, between in (("bare", None), ("hedge", K_HEDGE)):
        boxes, kinds = _scene(between)
        for gain in (60.0, -42.0):
            keys = []
            for s in range(20):
                _, b, _, _, snr, _, key, _ = _detections(boxes, kinds, np.zeros((len(boxes), 2)), _sensor(), gain,
                                                         np.random.default_rng(s), MODEL)
                keys.append(sorted(key[b == 0].tolist()))
            got[name, gain] = keys
    assert got["hedge", 60.0] == got["bare", 60.0] and len(got["bare", 60.0][0]) > 50
    n = {k: sum(map(len, v)) for k, v in got.items()}
    assert 0.1 * n["bare", -42.0] < n["hedge", -42.0] < 0.8 * n["bare", -42.0]


def test_under_a_car_body_the_level_layer_sees_the_wall_behind_at_the_under_body_loss():
    # a car 10 m ahead hides the wall from the level ray; the level layer also returns the wall with a two-way
    # loss of exactly under_body_loss_db; the elevated layers meet the car, or pass over it without loss
    boxes, kinds = _scene(K_CAR, depth=4.5)
    _, ray, b, r, _, _, elev, dirs, loss, _, _ = _first_surfaces(boxes, kinds, _sensor(), MODEL, None)
    under = (b == 0) & (elev == 0.0)
    assert under.sum() > 100 and np.all(loss[under] == UNDER)
    assert np.all(loss[(b == 0) & (elev > 0)] == 0.0)                    # over the car's roof (1.5 m)
    assert np.all(0.5 + 10.0 * np.tan(elev[(b == 0) & (elev > 0)]) > 0.5)
    bare = _first_surfaces(*_scene(None), _sensor(), MODEL, None)
    assert under.sum() == ((bare[2] == 0) & (bare[6] == 0.0)).sum()     # every level ray that meets the wall, under the car
    assert ((b == 1) & (elev == 0.0)).sum() == 481                      # and the car on all of them


def test_the_under_body_path_needs_the_bounce_beyond_the_body():
    # radar 0.5 m up, car body 0.2 m over the road, 4.5 m deep: the path exists from d 0.5 / 0.3 >= d + 4.5 on,
    # i.e. for a car entered 6.75 m away or farther (along the boresight); at 6 m there is none, at 7.5 m there is
    def level_wall(d):
        rows = [box_row(20.15, 0.0, 0.0, 3.0, 0.3, 60.0, 0.0), box_row(d + 2.25, 0.0, 0.0, 1.5, 4.5, 0.8, 0.0)]
        out = _first_surfaces(np.asarray(rows), np.asarray([K_WALL, K_CAR]), _sensor(), MODEL, None)
        az = np.arctan2(out[7][:, 1], out[7][:, 0])
        return ((out[2] == 0) & (out[6] == 0.0) & (np.abs(az) < math.radians(1.0)) & (out[8] == UNDER)).sum()
    assert level_wall(6.0) == 0 and level_wall(7.5) > 0


def test_a_keep_left_scene_is_the_mirror_image_of_its_keep_right_draw():
    for kind in ("street", "lot"):
        right = build_world(np.random.default_rng(7), False, 4.0, kind)
        left = build_world(np.random.default_rng(7), False, 4.0, kind, side="left")
        assert right.side == "right" and left.side == "left" and left.description.endswith(", keeps left")
        assert np.array_equal(left.static[:, [0, 2, 3, 4, 5, 6]], right.static[:, [0, 2, 3, 4, 5, 6]])
        assert np.allclose(left.static[:, 1], 2.0 * MIRROR_Y - right.static[:, 1])
        assert np.array_equal(left.static[:, 7], -right.static[:, 7]) and left.ego_d == -right.ego_d
        assert np.allclose(mirror_world(left).static, right.static, rtol=0, atol=1e-9)   # twice: the identity
        for t in (0.0, 2.0, 4.0):
            (tr, vr, wr), (tl, vl, wl) = ego_state(right, t), ego_state(left, t)
            assert np.allclose(tl[:2, 3], [tr[0, 3], 2.0 * MIRROR_Y - tr[1, 3]])
            assert math.isclose(math.atan2(tl[1, 0], tl[0, 0]), -math.atan2(tr[1, 0], tr[0, 0]), abs_tol=1e-9)
            assert np.allclose(vl, [vr[0], -vr[1]]) and math.isclose(wl, -wr, abs_tol=1e-12)
    # a street: the ego drives right of the centreline keeping right, left of it keeping left
    assert build_world(np.random.default_rng(7), False, 4.0, "street").ego_d < 0
    assert build_world(np.random.default_rng(7), False, 4.0, "street", side="left").ego_d > 0


def test_every_block_of_twenty_scenes_keeps_left_as_nuscenes_singapore_share():
    # nuScenes v1.0-trainval: 383 of 850 scenes in Singapore (keeps left), 467 in Boston
    assert KEEP_LEFT_BLOCK == 20 and KEEP_LEFT_PER_BLOCK == 9 and abs(9 / 20 - 383 / 850) < 0.001
    for seed in (0, 1):
        sides = [driving_side(seed, i) for i in range(60)]
        assert all(sides[a:a + 20].count("left") == 9 for a in (0, 20, 40))
    assert [driving_side(0, i) for i in range(20)] != [driving_side(1, i) for i in range(20)]   # seeded order


def test_segment_exit_of_a_box_is_exact():
    from labelgen.synth.stats import segment_exit
    # a 4 x 2 m box centred 10 m ahead, turned 90 deg: from the origin along x it is entered at 9 m, left at 11 m
    t0, t1 = segment_exit(0.0, 0.0, np.array([20.0, 20.0, 5.0]), np.array([0.0, 5.0, 0.0]), 10.0, 0.0, math.pi / 2,
                          2.0, 1.0)
    assert np.allclose([t0[0], t1[0]], [9.0 / 20.0, 11.0 / 20.0])
    assert np.isnan(t0[1]) and np.isnan(t1[2])      # the line misses it; the segment ends before it


def test_vehicle_shadow_share_of_the_real_scene_exact():
    # scene-0916: 36 % of its keyframe clusters within 70 m lie in the shadow of an annotated vehicle
    from realdata import REAL

    from labelgen.synth.stats import vehicle_shadow_share
    s = vehicle_shadow_share(REAL, "v1.0-mini")
    assert s["ALL"][1] == 12783 and abs(s["ALL"][0] - 0.36173) < 1e-5
    assert sum(s[ch][1] for ch in s if ch != "ALL") == 12783


def test_label_shares_per_radar_and_band_pool_to_radar_stats(fake_store):
    from labelgen.grid import GridSpec
    from labelgen.store import open_store
    from labelgen.store_stats import radar_label_shares, radar_stats
    g = open_store(fake_store())
    grid = GridSpec.from_dict(g.attrs["grid"])
    shares, pooled = radar_label_shares(g, grid), radar_stats(g, grid)
    for c in ("unobserved", "occupied", "free"):
        assert math.isclose(shares["ALL"]["all"][c], pooled["in_class"][c], abs_tol=1e-12)
    assert math.isclose(shares["ALL"]["all"]["occ_hit"], pooled["occ_hit"], abs_tol=1e-12)
    n_band = sum(shares["ALL"][b]["n"] for b in shares["ALL"] if b != "all")
    assert n_band == shares["ALL"]["all"]["n"] > 0
    # the occupied cells per frame and those holding a cluster: occ_hit's numerator and denominator, pooled
    from labelgen.grid import OCCUPIED
    from labelgen.store import read_array
    labels = read_array(g, "labels")
    a = shares["ALL"]["all"]
    assert math.isclose(a["occ_cells"], float((labels == OCCUPIED).sum()) / len(labels), rel_tol=1e-12)
    assert 0 < a["hit_cells"] <= a["occ_cells"]
    assert math.isclose(sum(shares["ALL"][b]["occ_cells"] for b in shares["ALL"] if b != "all"), a["occ_cells"],
                        rel_tol=1e-12)


def test_a_cluster_carries_its_kinds_rcs_less_the_cluster_share():
    # a pole 20 m ahead with no RCS spread, no false alarms and no ghosts: every cluster it returns reports the
    # kind's whole-target mean plus CLUSTER_RCS_DB (3 - 6 = -3 dBsm, on the 0.5 dB grid), on every sweep
    from labelgen.synth import simulate_radar
    from labelgen.synth.radar import CLUSTER_RCS_DB, RADAR_GAIN_DB, RADAR_KINDS
    from labelgen.synth.world import K_POLE
    assert RADAR_KINDS[K_POLE, 0] + CLUSTER_RCS_DB == -3.0
    model = RadarModel(rcs_sd_scale=0.0, clutter_scale=0.0, ghost_scale=0.0)
    boxes = np.asarray([box_row(20.0, 0.0, 0.0, 6.0, 0.22, 0.22, 0.0)], np.float64)
    n = 0
    for seed in range(20):
        rec, box = simulate_radar(boxes, np.asarray([K_POLE]), np.zeros((1, 2)), _sensor(), np.zeros(2),
                                  RADAR_GAIN_DB["RADAR_FRONT"], 1, np.random.default_rng(seed), model=model)
        assert np.all(box == 0) and np.all(rec["rcs"] == -3.0)
        n += len(rec)
    assert n >= 10


def test_the_five_radars_are_one_sensor_with_one_gain():
    from labelgen.grid import RADAR_CHANNELS
    from labelgen.synth.radar import RADAR_GAIN_DB
    assert sorted(RADAR_GAIN_DB) == sorted(RADAR_CHANNELS) and len(set(RADAR_GAIN_DB.values())) == 1


def test_the_realism_targets_table_takes_its_rows_and_ratios_from_both_sides():
    from bench.synth_stats import TARGET_FACTOR, target_rows
    shares = {"ALL": {"all": {"unobserved": 0.5, "occupied": 0.3, "free": 0.2, "occ_hit": 0.04}}}
    real = {"ALL": {"all": {"unobserved": 0.4, "occupied": 0.3, "free": 0.25, "occ_hit": 0.02}}}
    det = {"RADAR_FRONT": {"n": (100.0, 0, 0), "median_m": 40.0, "beyond_60": 0.3}, "ALL": {}}
    det_r = {"RADAR_FRONT": {"n": (80.0, 0, 0), "median_m": 50.0, "beyond_60": 0.3}, "ALL": {}}
    rows = target_rows(det, det_r, shares, real)
    assert [q for q, *_ in rows] == ["share in unobserved cells", "share in occupied cells", "share in free cells",
                                     "occ_hit", "FRONT clusters/sweep", "FRONT median range (m)",
                                     "FRONT share beyond 60 m"]
    assert [r for *_, r in rows] == [0.5 / 0.4, 1.0, 0.2 / 0.25, 2.0, 1.25, 0.8, 1.0]
    assert TARGET_FACTOR == 1.25


def test_cluster_spacing_counts_each_in_grid_cluster_against_its_nearest_other_of_the_sweep(tmp_path):
    # one target sweep: a pair 0.3 m apart at 10 m, a pair 3 m apart at 45 / 48 m, a lone cluster at 70 m whose
    # nearest other (10 m away) lies outside the grid, and a cluster of the sweep before (age 1) beside it
    import zarr
    from labelgen.grid import GridSpec
    from labelgen.store_stats import SPACING_EDGES_M, cluster_spacing, nearest_other
    xy = np.array([[10.0, 0.0], [10.3, 0.0], [45.0, 0.0], [48.0, 0.0], [70.0, 5.0], [70.0, 15.0], [70.0, 5.1]],
                  np.float32)
    age = np.array([0, 0, 0, 0, 0, 0, 1], np.uint8)
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    g.create_array("points/xy", data=xy)
    g.create_array("points/age", data=age)
    g.create_array("points/offsets", data=np.array([0, len(xy)], np.int64))
    g.create_array("frames/scene", data=np.zeros(1, np.int32))
    g.attrs["scenes"] = ["scene-a"]
    out = cluster_spacing(g, GridSpec())
    assert [(b, v["n"]) for b, v in out.items()] == [("0-30", 2), ("30-60", 2), ("60-86", 1)]
    assert np.allclose(nearest_other(xy[:6].astype(np.float64), np.array([0, 2, 4])), [0.3, 3.0, 10.0], atol=1e-5)
    assert out["0-30"]["shares"] == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0] and out["0-30"]["below_2m"] == 1.0
    assert out["30-60"]["shares"] == [0.0, 0.0, 0.0, 1.0, 0.0, 0.0] and out["30-60"]["below_2m"] == 0.0
    assert out["60-86"]["shares"][len(SPACING_EDGES_M) - 2] == 1.0  # 10 m: the last bin, 8 m and beyond
    none = cluster_spacing(g, GridSpec(), scenes=["scene-b"])["0-30"]
    assert none["n"] == 0 and np.isnan(none["shares"]).all() and np.isnan(none["below_2m"])


def _blob_store(tmp_path):
    """frame 0: a 2 x 2 blob at rows 10-11 and a diagonal pair at rows 20-21 (one blob, 8-connected) in 0-30 m,
    a 3-cell bar across rows 74-76 (mean row 75, 30.2 m: 30-60 m); frame 1: nothing occupied. One cluster of the
    target sweep on the 2 x 2 blob, one of the sweep before (age 1) on the pair, one target cluster off every blob."""
    import zarr
    from labelgen.grid import FREE, OCCUPIED, GridSpec
    grid = GridSpec()
    labels = np.full((2, *grid.shape), FREE, np.uint8)
    labels[0, 10:12, 5:7] = OCCUPIED
    labels[0, 20, 30] = labels[0, 21, 31] = OCCUPIED
    labels[0, 74:77, 40] = OCCUPIED
    cx, cy = grid.cell_centers()
    xy = np.array([[cx[10, 5], cy[10, 5]], [cx[20, 30], cy[20, 30]], [50.0, 0.0]], np.float32)
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    g.create_array("labels", data=labels)
    g.create_array("points/xy", data=xy)
    g.create_array("points/age", data=np.array([0, 1, 0], np.uint8))
    g.create_array("points/offsets", data=np.array([0, 3, 3], np.int64))
    g.create_array("frames/scene", data=np.array([0, 1], np.int32))
    g.attrs["scenes"] = ["a", "b"]
    return g, grid, labels


def test_occupied_blobs_are_counted_per_band_by_their_mean_row(tmp_path):
    from labelgen.store_stats import occupied_blobs
    g, grid, _ = _blob_store(tmp_path)
    out = occupied_blobs(g, grid)
    assert out["0-30"] == {"per_frame": 1.0, "blobs": 2, "median_cells": 3.0, "hit_share": 0.5}
    assert out["30-60"] == {"per_frame": 0.5, "blobs": 1, "median_cells": 3.0, "hit_share": 0.0}
    assert out["60-86"]["blobs"] == 0 and np.isnan(out["60-86"]["median_cells"]) and np.isnan(out["60-86"]["hit_share"])
    assert occupied_blobs(g, grid, scenes=["b"])["0-30"]["blobs"] == 0


def test_a_blob_touching_an_annotated_cell_is_annotated(tmp_path):
    # one cell of the 2 x 2 blob lies under an annotation: the 0-30 m band keeps the diagonal pair alone
    from labelgen.store_stats import occupied_blobs
    g, grid, labels = _blob_store(tmp_path)
    ann = np.zeros(labels.shape, bool)
    ann[0, 11, 6] = True
    out = occupied_blobs(g, grid, annotated=ann)["0-30"]
    assert (out["per_frame"], out["blobs"], out["hit_share"]) == (1.0, 2, 0.5)
    assert out["unannotated_per_frame"] == 0.5 and out["unannotated_blobs"] == 1
    assert out["unannotated_median_cells"] == 2.0 and out["unannotated_hit_share"] == 0.0


def test_footprint_mask_covers_the_grown_box_and_the_cells_its_outline_crosses():
    # a 2 m wide, 4 m long box centred 10.1 m ahead and 0.0 m left, turned 90 degrees (its length along y),
    # grown 0.4 m a side: x 8.7-11.5 m, y -2.4-2.4 m (no cell centre on an edge); the sensor is the global frame
    from labelgen.grid import GridSpec
    from labelgen.nuscenes_io import Box
    from labelgen.synth.stats import footprint_mask
    grid = GridSpec()
    q = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    bx = Box(instance="i", timestamp=0, center=np.array([10.1, 0.0, 0.8]), size=np.array([2.0, 4.0, 1.6]),
             rotation=np.array(q), category="vehicle.car", attributes=())
    m = footprint_mask([bx], np.eye(4), grid, margin=0.4)
    x, y = grid.cell_centers()
    inside = (np.abs(x - 10.1) < 1.4) & (np.abs(y) < 2.4)         # 7 x 12 centres
    near = (np.abs(x - 10.1) < 1.4 + 0.4) & (np.abs(y) < 2.4 + 0.4)  # and the cells the outline crosses
    assert inside.sum() == 7 * 12 and np.all(m[inside]) and not np.any(m & ~near)
    assert not footprint_mask([], np.eye(4), grid).any()


def test_annotation_masks_mark_each_frames_nearest_keyframe_boxes(tmp_path):
    # a one-scene world's keyframe store: every annotated box of a frame's keyframe whose centre falls in the
    # grid has that centre's cell marked; a frame of a scene the dataroot does not hold gets no mask
    from labelgen.build import BuildConfig, build_dataset
    from labelgen.grid import GridSpec
    from labelgen.nuscenes_io import NuScenesIndex
    from labelgen.store import open_store, read_array
    from labelgen.synth import write_synth
    from labelgen.synth.stats import annotation_masks
    root = write_synth(tmp_path / "root", scenes=1, seed=1, duration=2.0)
    store = tmp_path / "kf.zarr"
    build_dataset(root, "v1.0-synth", store, BuildConfig(frames=(1,), stride=1, sweeps="keyframes", split_by="test"))
    g = open_store(store)
    grid = GridSpec.from_dict(g.attrs["grid"])
    masks = annotation_masks(root, "v1.0-synth", g, grid)
    name = g.attrs["scenes"][0]
    boxes = NuScenesIndex(root, "v1.0-synth").scene(name, channels=()).boxes
    stamps, pose = read_array(g, "frames/timestamp"), read_array(g, "frames/pose")
    key = sorted({b.timestamp for b in boxes})
    checked = 0
    for f in range(len(masks)):
        t = min(key, key=lambda k: abs(k - int(stamps[f])))
        c = np.array([b.center[:2] for b in boxes if b.timestamp == t])
        loc = (c - pose[f][:2, 3]) @ pose[f][:2, :2]
        r, col, inside = grid.to_cells(loc)
        assert masks[f][r[inside], col[inside]].all()
        checked += int(inside.sum())
    assert checked > 0 and 0 < masks.mean() < 0.5
    assert not annotation_masks(tmp_path / "root", "v1.0-synth", _renamed(g, tmp_path), grid).any()


def _renamed(g, tmp_path):
    """A copy of store g's frame tables whose one scene has a name the dataroot does not hold."""
    import zarr
    from labelgen.store import read_array
    h = zarr.open_group(str(tmp_path / "renamed.zarr"), mode="w")
    for a in ("frames/scene", "frames/timestamp", "frames/pose"):
        h.create_array(a, data=read_array(g, a))
    h.attrs["scenes"] = ["scene-not-there"]
    return h


def test_lowest_per_sector_finds_each_sectors_lowest_point_per_band():
    # a plane rising 0.02 m per metre along x (a 2 % grade ahead), sampled every degree (at +-0.5, +-1.5, ...) on
    # rings at 10, 20 and 40 m, and one point 5 m down (a pit) at 1 degree, 20 m: each 2-degree sector's lowest z
    # is the plane's at its sample farthest from straight ahead; the sector 0-2 degrees at 20 m holds the pit
    from labelgen.synth.stats import lowest_per_sector
    az = np.radians(np.arange(-179.5, 180.0, 1.0))
    pts = [np.c_[r * np.cos(az), r * np.sin(az), 0.02 * r * np.cos(az)] for r in (10.0, 20.0, 40.0)]
    pts.append(np.array([[20.0 * math.cos(math.radians(1.0)), 20.0 * math.sin(math.radians(1.0)), -5.0]]))
    low = lowest_per_sector(np.concatenate(pts), bands=((5.0, 15.0), (15.0, 30.0), (30.0, 50.0)), sector_deg=2.0)
    assert [len(v) for v in low] == [180, 180, 180]
    assert np.isclose(low[0].min(), -0.2, atol=1e-3) and np.isclose(low[0].max(), 0.2 * math.cos(math.radians(1.5)))
    assert low[1].min() == -5.0 and np.isclose(np.sort(low[1])[1], -0.4, atol=1e-3)
    assert np.isclose(low[2].max(), 0.8 * math.cos(math.radians(1.5)))


def _body_rotation(world):
    """The ego -> global rotation labelgen.synth.world.ego_state composes for world.attitude at t = 0, the
    ego at the origin of a road heading along global x."""
    from labelgen.synth.world import ego_state
    road = type("Road", (), {"at": staticmethod(lambda s_, d_: (0.0, 0.0, 0.0)), "curvature": staticmethod(lambda s_: 0.0)})
    world.ego_t, world.ego_s, world.ego_v, world.ego_d, world.road = np.array([0.0, 1.0]), np.zeros(2), np.zeros(2), 0.0, road
    return ego_state(world, 0.0)[0][:3, :3]


def test_ground_plane_tilt_recovers_the_bodys_pitch_and_roll_in_ego_pose_signs():
    # flat ground (1 cm of noise) seen from a body pitched 1 deg nose down and rolled 0.5 deg left side up, the
    # world's ego_state rotation: pitch_roll_of_rot reads both off the pose, and the plane fit gives both back with
    # the same signs, though a car fills 40 sectors at 8 m
    from labelgen.geometry import pitch_roll_of_rot
    from labelgen.synth.stats import ground_plane_tilt
    from labelgen.synth.world import World
    world = World.__new__(World)
    p, r = math.radians(1.0), math.radians(0.5)
    world.attitude = np.array([[[p / 3, 0.0, math.pi / 2]] * 3, [[r / 3, 0.0, math.pi / 2]] * 3])   # constant sums
    body = _body_rotation(world)
    assert np.allclose(np.degrees(pitch_roll_of_rot(body)), (1.0, 0.5))
    az = np.radians(np.arange(-179.5, 180.0, 1.0))
    ground = np.concatenate([np.c_[d * np.cos(az), d * np.sin(az), np.zeros_like(az)] for d in (6.0, 9.0, 13.0)])
    ground[:, 2] += np.random.default_rng(0).normal(0.0, 0.01, len(ground))
    ego = ground @ body                      # global -> ego: body^T p, as rows
    car = np.radians(np.arange(30.0, 70.0, 1.0))
    ego = np.concatenate([ego, np.c_[8 * np.cos(car), 8 * np.sin(car), np.full_like(car, 0.6)]])
    ego = ego[~((np.degrees(np.arctan2(ego[:, 1], ego[:, 0])) > 30) & (np.degrees(np.arctan2(ego[:, 1], ego[:, 0])) < 70)
                & (ego[:, 2] < 0.5))]        # its sectors hold only the car (the ground there dropped)
    pitch, roll = ground_plane_tilt(ego)
    assert abs(pitch - 1.0) < 0.02 and abs(roll - 0.5) < 0.02
    assert all(math.isnan(v) for v in ground_plane_tilt(ego[:5]))


def test_pooled_acf_half_lag_of_a_sinusoid():
    # a 10 s sinusoid sampled at 2 Hz for 200 s: acf(lag) = cos(2 pi lag / 10) to within the sample's edge
    # effect; it falls below 0.5 between 1.5 and 2.0 s, linearly at 1.5 + 0.5 (c1.5 - 0.5) / (c1.5 - c2.0);
    # a constant series (a parked ego) adds nothing, and with a 5 s sinusoid the lags' values are the two's mean
    from labelgen.synth.stats import acf_half_lag, pooled_acf
    t = np.arange(0.0, 200.0, 0.5)
    lags, acf = pooled_acf([(t, np.sin(2 * np.pi * t / 10.0)), (t, np.ones_like(t))])
    assert np.allclose(acf, np.cos(2 * np.pi * lags / 10.0), atol=0.05)
    c15, c20 = math.cos(2 * math.pi * 0.15), math.cos(2 * math.pi * 0.2)
    assert abs(acf_half_lag(lags, acf) - (1.5 + 0.5 * (c15 - 0.5) / (c15 - c20))) < 0.02
    _, two = pooled_acf([(t, np.sin(2 * np.pi * t / 10.0)), (t, np.sin(2 * np.pi * t / 5.0))])
    _, five = pooled_acf([(t, np.sin(2 * np.pi * t / 5.0))])
    assert np.allclose(two, (acf + five) / 2, atol=1e-12)
    assert math.isnan(acf_half_lag(lags, np.ones_like(lags)))
    # timestamps jittered by up to 0.04 s, shuffled, with nan samples: pairs still meet within 0.06 s of the lag
    rng = np.random.default_rng(1)
    tj = t + rng.uniform(-0.04, 0.04, len(t))
    vj = np.sin(2 * np.pi * tj / 10.0)
    vj[rng.choice(len(t), 20, replace=False)] = np.nan
    o = rng.permutation(len(t))
    _, jit = pooled_acf([(tj[o], vj[o])])
    assert np.allclose(jit, np.cos(2 * np.pi * lags / 10.0), atol=0.06)
    # one sample, or all nan: nothing to correlate
    assert np.all(np.isnan(pooled_acf([([0.0], [1.0]), ([0.0, 0.5], [np.nan, np.nan])])[1]))
