"""Synthetic nuScenes dataroot: devkit compatibility, rates, determinism, errors, atomicity, realism."""
from __future__ import annotations

import hashlib
import math
import json
from pathlib import Path

import numpy as np
import pytest

from labelgen.common.errors import ConfigError
from labelgen.grid import RADAR_CHANNELS
from labelgen.nuscenes_io import DataError, NuScenesIndex, read_lidar, read_radar
from labelgen.synth import (K_HEDGE, K_WALL, RADAR_MAX_POINTS, box_row, build_world, compare_stats,
                            is_stationary_scene, simulate_lidar, simulate_radar, synth_stats, write_synth)

from realdata import REAL, devkit_chain
VERSION = "v1.0-synth"


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return write_synth(tmp_path_factory.mktemp("s") / "synth", scenes=2, seed=0, duration=3.0)


def test_devkit_and_index_agree(synth):
    from nuscenes.nuscenes import NuScenes
    nusc = NuScenes(version=VERSION, dataroot=str(synth), verbose=False)
    idx = NuScenesIndex(synth, VERSION)
    assert len(nusc.scene) == 2 and idx.scene_names == [s["name"] for s in nusc.scene]
    for rec in nusc.scene:
        sc = idx.scene(rec["name"])
        sample = nusc.get("sample", rec["first_sample_token"])
        n = 1
        while sample["next"]:
            sample = nusc.get("sample", sample["next"])
            n += 1
        assert n == rec["nbr_samples"] == 7                      # 3 s at 2 Hz, both ends included
        for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
            chain = devkit_chain(nusc, nusc.get("sample", rec["first_sample_token"])["data"][ch])
            sweeps = sc.sweeps[ch]
            assert len(chain) == len(sweeps)
            assert sum(s.is_key_frame for s in sweeps) == 7
            for sd, sw in zip(chain, sweeps):
                assert sd["token"] == sw.token and sd["timestamp"] == sw.timestamp
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                np.testing.assert_allclose(sw.ego_to_global[:3, 3], pose["translation"])
                assert pose["timestamp"] == sd["timestamp"]
                folder = "samples" if sd["is_key_frame"] else "sweeps"
                assert sd["filename"].startswith(f"{folder}/{ch}/") and (synth / sd["filename"]).is_file()
        for tok in nusc.get("sample", rec["first_sample_token"])["anns"]:
            ann = nusc.get("sample_annotation", tok)
            assert ann["category_name"].split(".")[0] in ("vehicle", "human", "movable_object")
        assert nusc.get("sample", rec["first_sample_token"])["anns"], "keyframes carry annotations"
    for inst in nusc.instance:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(tok)
            tok = nusc.get("sample_annotation", tok)["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]


def test_rates_and_files(synth):
    idx = NuScenesIndex(synth, VERSION)
    sc = idx.scene(idx.scene_names[0])
    t = lambda ch: np.array([s.timestamp for s in sc.sweeps[ch]]) * 1e-6
    assert 1 / np.median(np.diff(t("LIDAR_TOP"))) == pytest.approx(20.0, rel=0.02)
    keys = np.array([s.timestamp for s in sc.sweeps["LIDAR_TOP"] if s.is_key_frame]) * 1e-6
    assert 1 / np.median(np.diff(keys)) == pytest.approx(2.0, rel=0.02)
    phases = []
    for ch in RADAR_CHANNELS:
        assert 1 / np.median(np.diff(t(ch))) == pytest.approx(13.0, rel=0.03)
        kt = np.array([s.timestamp for s in sc.sweeps[ch] if s.is_key_frame]) * 1e-6
        assert np.all(np.abs(kt - keys) <= 0.5 / 13.0 + 2e-3)   # the nearest sweep is the keyframe
        phases.append(t(ch)[0])
        pts = read_radar(sc.sweeps[ch][3].path)
        assert 0 < len(pts) <= RADAR_MAX_POINTS and np.all(pts[:, 2] == 0)
    assert len(set(np.round(phases, 3))) >= 3   # own phase per radar (two may coincide by chance)
    lid = read_lidar(sc.sweeps["LIDAR_TOP"][0].path)
    assert 25_000 < len(lid) < 35_000 and set(np.unique(lid[:, 4])) <= set(range(32))
    from labelgen.synth.lidar import LIDAR_MAX_RANGE
    assert LIDAR_MAX_RANGE == 100.0                               # HDL-32E: up to 100 m
    assert np.hypot(lid[:, 0], lid[:, 1]).max() <= LIDAR_MAX_RANGE + 1.0


def test_same_seed_same_bytes(synth, tmp_path):
    again = write_synth(tmp_path / "again", scenes=2, seed=0, duration=3.0)
    other = write_synth(tmp_path / "other", scenes=2, seed=1, duration=3.0)
    assert _tree_hash(again) == _tree_hash(synth)
    assert _tree_hash(other) != _tree_hash(synth)


def test_workers_same_bytes(synth, tmp_path):
    # two worker processes, scenes finishing in any order: the same dataroot byte for byte
    assert _tree_hash(write_synth(tmp_path / "w2", scenes=2, seed=0, duration=3.0, workers=2)) == _tree_hash(synth)
    with pytest.raises(ConfigError, match="^workers 0") as e:   # the parameter and the value; the CLI says --workers
        write_synth(tmp_path / "w0", scenes=2, workers=0)
    assert e.value.param == "workers"


@pytest.mark.parametrize("kwargs, param", [({"scenes": 0}, "scenes"), ({"seed": -1}, "seed"),
                                           ({"duration": 0.0}, "duration"), ({"duration": -2.0}, "duration"),
                                           ({"duration": 1e9}, "duration")])
def test_bad_arguments(tmp_path, kwargs, param):
    with pytest.raises(ConfigError, match=f"^{param} ") as e:
        write_synth(tmp_path / "x", **kwargs)
    assert e.value.param == param
    assert not (tmp_path / "x").exists()


def test_numpy_integer_arguments(tmp_path):
    # scene counts and seeds from numpy pass the integer check (labelgen.common.errors.check_int, numpy=True)
    from labelgen.synth.writer import _check_args
    _check_args(tmp_path / "x", np.int64(1), np.int32(0), VERSION, 1.0, np.uint8(1), False)
    for bad in (np.float64(1.0), np.bool_(True), np.int64(0)):
        with pytest.raises(ConfigError, match=r"^scenes .*: expected an integer >= 1$"):
            _check_args(tmp_path / "x", bad, 0, VERSION, 1.0, 1, False)


def test_existing_out_and_overwrite(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(DataError, match="already exists"):
        write_synth(out, scenes=1, duration=0.5)
    assert (out / "old.txt").read_text() == "old"
    write_synth(out, scenes=1, duration=0.5, overwrite=True)
    assert not (out / "old.txt").exists() and (out / VERSION / "scene.json").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["d"]          # no temp folders left behind


def test_parents_are_created_and_a_file_in_the_way_is_named(tmp_path):
    assert write_synth(tmp_path / "a" / "b" / "d", scenes=1, duration=0.5) == tmp_path / "a" / "b" / "d"
    assert (tmp_path / "a" / "b" / "d" / VERSION / "scene.json").is_file()
    (tmp_path / "f").write_text("")
    with pytest.raises(DataError, match=f"^{tmp_path / 'f'}: a parent of --out is a file") as e:
        write_synth(tmp_path / "f" / "x" / "d", scenes=1, duration=0.5)
    assert e.value.param == "out"
    assert write_synth(tmp_path / "a" / "b" / "d", scenes=1, duration=0.5, skip_existing=True) is None


def test_failure_leaves_old_intact(tmp_path):
    out = tmp_path / "d"
    write_synth(out, scenes=1, duration=0.5)
    before = _tree_hash(out)

    def boom(done, total):
        raise RuntimeError("interrupted")
    with pytest.raises(RuntimeError):
        write_synth(out, scenes=2, duration=0.5, overwrite=True, progress=boom)
    assert _tree_hash(out) == before and [p.name for p in tmp_path.iterdir()] == ["d"]


def test_stationary_scenes():
    flags = [is_stationary_scene(0, i) for i in range(24)]
    assert 2 <= sum(flags) <= 3
    i = flags.index(True)
    world = build_world(np.random.default_rng(np.random.SeedSequence([0, i])), True, 3.0)
    assert np.all(world.ego_v == 0) and "stationary" in world.description


def test_tables_field_names(synth):
    real = {"sample_data": ["calibrated_sensor_token", "ego_pose_token", "fileformat", "filename", "height",
                            "is_key_frame", "next", "prev", "sample_token", "timestamp", "token", "width"],
            "sample_annotation": ["attribute_tokens", "instance_token", "next", "num_lidar_pts", "num_radar_pts",
                                  "prev", "rotation", "sample_token", "size", "token", "translation",
                                  "visibility_token"]}
    for table, fields in real.items():
        recs = json.loads((synth / VERSION / f"{table}.json").read_text())
        assert sorted(recs[0]) == fields
    anns = json.loads((synth / VERSION / "sample_annotation.json").read_text())
    assert any(a["num_lidar_pts"] > 20 for a in anns) and any(a["num_radar_pts"] > 0 for a in anns)


def test_stats_within_factor_two_of_real(tmp_path):
    # 3 scenes x 4 s, all sweeps: enough points that one street layout does not decide the result
    root = write_synth(tmp_path / "stats", scenes=3, seed=0, duration=4.0)
    real = synth_stats(REAL, "v1.0-mini")
    ours = synth_stats(root, VERSION, keyframes_only=False)
    side = ("RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT")
    for name, s, r, ratio in compare_stats(ours, real):
        if "fraction" in name and r < 0.05:
            continue          # bins without meaningful mass in the reference
        if name.endswith(side):
            continue          # pooled below
        assert 0.5 <= ratio <= 2.0, f"{name}: synth {s:.3f} real {r:.3f}"
    # the two side-looking radars pooled: which of them looks across the road and which at the near kerb is the
    # driving side's (scene-0916 keeps left; of the synthetic scenes 9 in 20 do), not the sensor's
    s, r = (sum(st["radar_points"][ch] for ch in side) for st in (ours, real))
    assert 0.5 <= s / r <= 2.0, f"side radars: synth {s:.3f} real {r:.3f}"


def _street_wall(with_hedge: bool, at: float = 20.0):
    """A wall `at` m ahead across the radar's view (30 m wide); optionally a hedge at 10 m."""
    rows = [box_row(at, 0.0, 0.0, 3.0, 0.3, 30.0, 0.0)]
    kinds = [K_WALL]
    if with_hedge:
        rows.append(box_row(10.0, 0.0, 0.0, 1.5, 1.0, 30.0, 0.0))
        kinds.append(K_HEDGE)
    boxes = np.asarray(rows, np.float64)
    s2g = np.eye(4)
    s2g[2, 3] = 0.5
    return boxes, np.asarray(kinds, np.int64), np.zeros((len(rows), 2)), s2g


def test_radar_sees_through_hedges_lidar_does_not():
    boxes, kinds, vel, s2g = _street_wall(with_hedge=True)
    rec, box = simulate_radar(boxes, kinds, vel, s2g, np.zeros(2), 10.0, len(boxes), np.random.default_rng(0))
    hedge = box == 1                                             # volume clusters from inside the hedge (9.5-10.5 m)
    assert np.all((rec["x"][hedge] > 9.5 - 0.5) & (rec["x"][hedge] < 10.5 / math.cos(math.radians(60)) + 0.5))
    wall = box == 0
    assert wall.sum() > 10 and np.allclose(rec["x"][wall], 20.0 - 0.15, atol=1.0)   # the wall behind it
    pts, hit = simulate_lidar(boxes, kinds, s2g, np.random.default_rng(0))
    low = (np.abs(pts[:, 1]) < 5.0) & (pts[:, 2] < 0.9) & (hit >= 0)   # sensor frame: below the hedge top
    assert low.sum() > 50 and np.all(pts[low, 0] < 10.0)         # the lidar stops at the hedge


def test_wall_clusters_come_back_at_the_same_places(monkeypatch):
    # same pose, independent per-sweep draws, measurement noise and what drops clusters at random per
    # sweep (the near-field loss; the RCS floor under the RCS's per-sweep part; false alarms and ghosts, which
    # take a centre's resolution cell when stronger) switched off: a strong wall's scattering centres are
    # fixed, to the float
    from labelgen.synth import radar
    monkeypatch.setattr(radar, "near_field_share", lambda r: np.ones(len(r)))
    monkeypatch.setattr(radar, "RCS_FLOOR", -100.0)
    quiet = radar.RadarModel(range_noise_scale=0.0, az_noise_scale=0.0, clutter_scale=0.0, ghost_scale=0.0)
    boxes, kinds, vel, s2g = _street_wall(with_hedge=False, at=8.0)
    sweeps = [simulate_radar(boxes, kinds, vel, s2g, np.zeros(2), 10.0, 1, np.random.default_rng(s), model=quiet)
              for s in (1, 2)]
    ys = [np.sort(rec["y"][box == 0]) for rec, box in sweeps]
    assert len(ys[0]) == len(ys[1]) > 10
    assert np.abs(ys[0] - ys[1]).max() < 1e-4


# ---------------------------------------------------------------- scene types and per-scene radar models

def test_every_block_of_ten_scenes_holds_each_type():
    from collections import Counter
    from labelgen.synth.world import SCENE_TYPES, scene_type
    for seed in (0, 1):
        for block in range(3):
            got = Counter(scene_type(seed, 10 * block + i) for i in range(10))
            assert got == dict(SCENE_TYPES)
    assert [scene_type(0, i) for i in range(20)] != [scene_type(1, i) for i in range(20)]  # seeded order


def _yaw_to_road(world, i):
    """Angle (rad, 0..pi/2) between static box i and the road heading at its position."""
    b = world.static[i]
    d = np.hypot(world.road.x - b[0], world.road.y - b[1])
    a = abs((math.atan2(b[7], b[6]) - world.road.h[int(d.argmin())] + math.pi / 2) % math.pi - math.pi / 2)
    return a


def test_scene_types_have_their_structure():
    from labelgen.synth.world import K_CAR, K_HEDGE
    worlds = {t: build_world(np.random.default_rng(3), False, 10.0, t) for t in ("street", "parking", "wide", "green", "plaza")}
    cars = {t: [i for i, k in enumerate(w.static_kind) if k == K_CAR] for t, w in worlds.items()}
    perp = {t: np.mean([_yaw_to_road(worlds[t], i) > math.radians(80) for i in cars[t]]) for t in ("street", "parking")}
    assert perp["parking"] > 0.9 and perp["street"] < 0.05          # 90-degree stalls vs kerbside parking
    assert len(cars["parking"]) > 3 * len(cars["street"])
    assert worlds["wide"].description.split(", ")[1] in {f"{a}+{b} lanes" for a in (3, 4) for b in (3, 4)}
    hedge = {t: int((w.static_kind == K_HEDGE).sum()) for t, w in worlds.items()}
    assert hedge["green"] > 2 * hedge["street"]
    assert all(w.description.startswith(f"synthetic {t},") for t, w in worlds.items())
    v = worlds["parking"].ego_v
    assert 2.0 <= v.min() and v.max() <= 7.0                          # lot speed (scene-0916: 3.5-6.1 m/s)
    again = build_world(np.random.default_rng(3), False, 10.0, "parking")
    assert np.array_equal(again.static, worlds["parking"].static)


def test_serpentine_turns_exactly_into_the_next_aisle():
    # two 90-degree turns of radius r carry the path from aisle 0 (y = 0, heading +x) into aisle 1
    # (y = pitch, heading -x) and, with right turns at the near end, into aisle 2 (heading +x)
    from labelgen.synth.world import _serpentine
    x0, lx, cw, pitch, r = 5.0, 40.0, 6.5, 16.5, 6.0
    x_in, x_out = -cw - 3.0, lx + cw + 3.0
    s, x, y, h, k = _serpentine(x0, lx, cw, pitch, 3, r, -50.0, 300.0, x_in, x_out)
    assert np.interp(0.0, s, x) == pytest.approx(x0, abs=1e-9) and np.interp(0.0, s, y) == pytest.approx(0.0, abs=1e-9)
    leg1 = (lx + cw / 2 - r - x0) + math.pi * r + (pitch - 2 * r)     # arc length where aisle 1 begins
    at = lambda a, q: float(np.interp(q, s, a))
    assert at(h, leg1 + 1.0) == pytest.approx(math.pi, abs=1e-9) and at(y, leg1 + 1.0) == pytest.approx(pitch, abs=0.02)
    assert at(x, leg1 + 1.0) == pytest.approx(lx + cw / 2 - r - 1.0, abs=0.02)    # 1 m into the straight, heading -x
    leg2 = leg1 + (lx + cw - 2 * r) + math.pi * r + (pitch - 2 * r)
    assert at(h, leg2 + 1.0) == pytest.approx(0.0, abs=1e-9) and at(y, leg2 + 1.0) == pytest.approx(2 * pitch, abs=0.03)
    assert at(x, leg2 + 1.0) == pytest.approx(-cw / 2 + r + 1.0, abs=0.03)
    assert set(np.round(np.abs(k[k != 0]), 12)) == {round(1 / r, 12)}
    # the access road: heading +y along x = x_in - r, a right turn ending at (x_in, 0) heading +x
    s_a0, q = x_in - x0, math.pi / 2 * r
    assert at(h, s_a0 - q - 1.0) == pytest.approx(math.pi / 2, abs=1e-9)
    assert at(x, s_a0 - q - 1.0) == pytest.approx(x_in - r, abs=0.02)
    assert at(y, s_a0 - q - 1.0) == pytest.approx(-r - 1.0, abs=0.02)
    assert at(x, s_a0) == pytest.approx(x_in, abs=1e-9) and at(y, s_a0) == pytest.approx(0.0, abs=1e-9)
    # out of the last aisle (heading +x) to x_out, then a left turn onto +y along x = x_out + r
    end = leg2 + (lx + cw - 2 * r) + (x_out - (lx + cw / 2 - r)) + q
    assert at(h, end + 1.0) == pytest.approx(math.pi / 2, abs=1e-9)
    assert at(x, end + 1.0) == pytest.approx(x_out + r, abs=0.03)
    assert at(y, end + 1.0) == pytest.approx(2 * pitch + r + 1.0, abs=0.03)


def _signed_distance(p: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, N) horizontal signed distance (m, negative inside) from points p (P, 2) to the footprints of boxes (N, 8)."""
    dx, dy = p[:, None, 0] - boxes[None, :, 0], p[:, None, 1] - boxes[None, :, 1]
    ax = np.abs(dx * boxes[:, 6] + dy * boxes[:, 7]) - boxes[:, 4]
    ay = np.abs(-dx * boxes[:, 7] + dy * boxes[:, 6]) - boxes[:, 5]
    return np.hypot(np.maximum(ax, 0), np.maximum(ay, 0)) + np.minimum(np.maximum(ax, ay), 0)


def test_enclosed_lot_ego_winds_between_the_parked_cars():
    from labelgen.synth.world import K_CAR, ego_state
    for seed in (0, 1, 2):
        w = build_world(np.random.default_rng(seed), False, 20.0, "lot")
        assert w.description.startswith("synthetic lot, an enclosed lot,")
        yaw = np.unwrap([math.atan2(*ego_state(w, t)[0][1::-1, 0]) for t in np.arange(0.0, 20.0, 0.1)])
        travel = w.ego_s[-1]
        cars = w.static[w.static_kind == K_CAR]
        assert len(cars) > 20
        ground = w.static[w.static[:, 2] < 1.0]
        for t in np.arange(0.0, 20.0, 0.25):     # the sensors never sit inside a box: >= 0.5 m from every footprint
            assert _signed_distance(ego_state(w, t)[0][None, :2, 3], ground).min() > 0.5
        # a lot's first aisle is at most 70 + 2 x 7.3 m long: an ego that drives further has turned
        if travel > 90.0:
            assert np.ptp(yaw) > math.radians(170)


def test_radar_models_drawn_within_their_ranges():
    from labelgen.synth.radar import DEFAULT_RADAR, RADAR_MODEL_RANGES, RadarModel, draw_radar_model
    ms = [draw_radar_model(np.random.default_rng(s)) for s in range(200)]
    for name, (lo, hi) in RADAR_MODEL_RANGES.items():
        v = np.array([getattr(m, name) for m in ms])
        assert lo <= v.min() and v.max() <= hi and v.max() - v.min() > 0.6 * (hi - lo), name
    assert draw_radar_model(np.random.default_rng(5)) == draw_radar_model(np.random.default_rng(5))
    assert DEFAULT_RADAR == RadarModel() and DEFAULT_RADAR.rcs_persist == 0.85


def test_radar_gain_adds_detections_of_the_same_centres():
    # same draws up to the detection test, higher sensitivity: more of the wall's centres pass
    # (a weak channel, so detection is far from certain)
    from labelgen.synth.radar import RadarModel
    boxes, kinds, vel, s2g = _street_wall(with_hedge=False, at=60.0)
    runs = [simulate_radar(boxes, kinds, vel, s2g, np.zeros(2), -30.0, 1, np.random.default_rng(4),
                           model=RadarModel(gain_db=g, ghost_scale=1e-9, clutter_scale=1e-9)) for g in (-3.0, 3.0)]
    n = [int((box == 0).sum()) for _, box in runs]
    assert n[1] > n[0] > 0


def test_scene_table_records_type_and_radar_model(synth):
    from labelgen.synth.radar import draw_radar_model
    from labelgen.synth.world import scene_type
    rows = json.loads((synth / VERSION / "synth_scene.json").read_text())
    assert [r["name"] for r in rows] == ["scene-0000", "scene-0001"]
    from labelgen.synth.world import driving_side
    for i, r in enumerate(rows):
        assert r["scene_type"] == scene_type(0, i) and r["side"] == driving_side(0, i)
        assert r["radar"] == draw_radar_model(np.random.default_rng(np.random.SeedSequence([0, i, 1]))).to_dict()


def test_cluster_states_follow_the_ars408_rules_measured_on_the_real_scene():
    from labelgen.synth.radar import (OTHER_INVALID, P_OTHER_INVALID, STATE_RANGE_EDGES, _cluster_states,
                                      low_rcs_threshold)
    # the low-RCS flag's threshold: -5 dBsm at 15 m, rising 0.2 dB/m, 0 dBsm from 40 m on
    assert np.allclose(low_rcs_threshold([0.0, 15.0, 25.0, 40.0, 90.0]), [-8.0, -5.0, -3.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    spans = ((0.5, 6.0), (6.0, 15.0), (15.0, 100.0), (100.0, 200.0))   # 50 000 clusters in each band
    r = np.concatenate([rng.uniform(lo, hi, 50_000) for lo, hi in spans])
    rcs = np.round(rng.uniform(-5.0, 20.0, r.size) * 2.0) / 2.0
    dyn = rng.choice([1, 3, 4], size=r.size, p=[0.6, 0.3, 0.1])
    inv, amb = _cluster_states(rng, r, rcs, dyn)
    unknown = dyn == 4                      # "unknown" dynamics: state 7, ambiguous
    assert np.all(inv[unknown] == 7) and np.all(amb[unknown] == 0) and not np.any(inv[~unknown] == 7)
    base = np.isin(inv, (0, 4))
    assert np.isin(inv[~base & ~unknown], OTHER_INVALID[0]).all() and np.isin(amb, (0, 1, 2, 3)).all()
    # among the clusters not in another invalid state, 4 exactly where the RCS is below the threshold
    assert np.array_equal(inv[base] == 4, rcs[base] < low_rcs_threshold(r[base]))
    assert np.array_equal(STATE_RANGE_EDGES, [0.0, 6.0, 15.0, 100.0])
    for (lo, hi), p in zip(spans, P_OTHER_INVALID):   # 3 sd of 45 000 draws: bands 0.01 apart differ
        m = (r >= lo) & (r < hi) & ~unknown
        assert abs((~base)[m].mean() - p) < 0.006
    assert 0.85 < (amb[base] == 3).mean() < 0.97


def test_radar_reports_no_cluster_below_the_rcs_floor():
    from labelgen.synth.radar import RCS_FLOOR, RadarModel
    boxes, kinds, vel, s2g = _street_wall(with_hedge=False, at=20.0)
    for s in range(5):
        rec, _ = simulate_radar(boxes, kinds, vel, s2g, np.zeros(2), 10.0, 1, np.random.default_rng(s),
                                model=RadarModel(clutter_scale=2.0, ghost_scale=2.0))
        assert len(rec) and rec["rcs"].min() >= RCS_FLOOR


def test_cabin_glass_moves_only_cabin_side_returns_into_the_car():
    # a 4.5 x 1.8 x 1.5 m car centred 10 m ahead: a ray at 1.3 m (above the 0.9 m beltline) enters at
    # 7.75 m and leaves at 12.25 m, so a pass drawn at v = 0.5 returns from 10.0 m
    from labelgen.synth.cast import cast_rays
    from labelgen.synth.lidar import _through_glass
    from labelgen.synth.world import K_CAR, K_WALL as WALL
    box = np.array([box_row(10.0, 0.0, 0.0, 1.5, 4.5, 1.8, 0.0)])
    origin = np.array([0.0, 0.0, 1.3])
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [10.0, 0.0, -0.9]])
    dirs[2] /= np.linalg.norm(dirs[2])      # hits the front face at 0.60 m: below the beltline
    origin_hi = np.array([0.0, 0.0, 4.0])   # a ray from above that enters through the roof (FACE_Z)
    for kind, expect in ((K_CAR, 10.0), (WALL, 7.75)):
        t, hit, face = cast_rays(origin, dirs[:3], np.full(3, 100.0), box, True, 64)
        t0 = t.copy()
        u = np.array([0.0, 0.5, 0.0])         # ray 1's draw is above the pass share 0.1
        _through_glass(t, hit, face, origin, dirs[:3], box, np.array([kind]), u, np.full(3, 0.5), K_CAR, 0.1, 0.6)
        assert t0[0] == pytest.approx(7.75) and t[0] == pytest.approx(expect)
        assert t[1] == t0[1] and t[2] == t0[2]
    roof = np.array([[10.0, 0.0, -2.5]]) / math.hypot(10.0, 2.5)
    t, hit, face = cast_rays(origin_hi, roof, np.full(1, 100.0), box, True, 64)
    t0 = t.copy()
    _through_glass(t, hit, face, origin_hi, roof, box, np.array([K_CAR]), np.zeros(1), np.full(1, 0.5), K_CAR, 0.1, 0.6)
    assert hit[0] == 0 and face[0] == 2 and t[0] == t0[0]


def test_lot_edge_runs_up_to_both_sides_of_every_gate():
    from labelgen.synth.world import _lot_edge, _Street
    gaps = [(12.0, 8.5), (40.0, 8.5)]
    for r in (0.5, 0.7, 0.9, 0.2):             # wall, fence, hedge, buildings
        st = _Street(np.random.default_rng(1), None, 0.0, 0.0, 3.0, 1, 1, False, False, -3.3, 3.3, 0,
                     frame=(1.0, 0.0, 0.0, 0.0, 0.0))
        _lot_edge(st, (0.0, 0.0), (0.0, 60.0), (-1.0, 0.0), gaps, r)
        b = np.asarray(st.boxes)
        lo, hi = b[:, 1] - b[:, 4], b[:, 1] + b[:, 4]     # along the side (lot-frame y; yaw 90 deg)
        for c, w in gaps:
            assert ((hi <= c - w / 2 + 1e-9) | (lo >= c + w / 2 - 1e-9)).all()
            if r >= 0.4:                                   # low edges are continuous: they end at the gate
                assert np.isclose(hi, c - w / 2).any() and np.isclose(lo, c + w / 2).any()


class _Draws:
    """A generator stand-in that returns the given uniform draws in order."""

    def __init__(self, *values):
        self.values = list(values)

    def uniform(self, lo, hi):
        v = self.values.pop(0)
        assert lo <= v <= hi
        return v


def test_terrain_rises_in_treads_and_lifts_what_stands_on_it():
    from labelgen.synth.world import K_HEDGE, K_TERRAIN, _lift, _Street, _terrain
    th = 0.5                                             # a rotated, shifted lot frame
    c, sn = math.cos(th), math.sin(th)
    st = _Street(_Draws(2.0, 0.25, 3.0), None, 0.0, 0.0, 3.0, 1, 1, False, False, -3.3, 3.3, 0,
                 frame=(c, sn, 10.0, -5.0, th))

    def lot(b):                                          # global box centres -> lot frame
        x, y = b[:, 0] - 10.0, b[:, 1] + 5.0
        return c * x + sn * y, -sn * x + c * y

    # start 2 m beyond the edge x = 0 (outward -x), grade 0.25, crest 3 m: treads 0.25 m high up to
    # 2.5 m, then one 0.5 m step; each tread from mid-riser below to mid-riser above, the last 60 m on
    ground = _terrain(st, (0.0, 0.0), (0.0, 60.0), (-1.0, 0.0))
    b = np.asarray(st.boxes)
    x, y = lot(b)
    assert st.kinds == [K_TERRAIN] * 11
    assert np.allclose(b[:, 3], [0.25 * k for k in range(1, 11)] + [3.0]) and np.allclose(b[:, 2], 0.0)
    assert np.allclose(-(x + b[:, 5]), [2.5 + k for k in range(10)] + [13.0])       # each tread's start
    assert np.allclose(2 * b[:, 5], [1.0] * 9 + [1.5, 61.0])
    assert np.allclose(y, 30.0) and np.allclose(2 * b[:, 4], 60.0)                  # spans the side exactly
    h = [ground(d, d, 10.0, 20.0) for d in (0.0, 2.49, 2.5, 5.0, 5.6, 12.9, 13.0, 73.9, 74.0)]
    assert h == [0.0, 0.0, 0.25, 0.75, 1.0, 2.5, 3.0, 3.0, 0.0]
    assert ground(5.0, 5.0, -0.1, 2.0) == 0.0 and ground(5.0, 5.0, 58.0, 60.1) == 0.0  # past the side's ends
    # shrubs (lot frame): reaching 5-7 m out stands on the 0.75 m tread (its far end on 1.25 m, buried);
    # one at the edge stays; one reaching past the side's end stays on the flat corner
    for px, py, size in ((-6.0, 20.0, 2.0), (-0.5, 20.0, 1.0), (-6.0, 59.5, 2.0)):
        st.add_xy(px, py, 0.0, 1.0, size, size, K_HEDGE, 0.3)
    # the 0.3 rad yaw widens the 2 m shrub's extent: cos 0.3 + sin 0.3 half-widths each way
    ext = math.cos(0.3) + math.sin(0.3)
    _lift(st, 11, (0.0, 0.0), (0.0, 60.0), (-1.0, 0.0), ground)
    assert ground(6.0 - ext, 6.0 + ext, 0, 1) == 0.75
    assert np.allclose(st.boxes[11][2:4], [0.75, 1.75])
    assert st.boxes[12][2:4] == [0.0, 1.0] and st.boxes[13][2:4] == [0.0, 1.0]


def _terrain_sides(w):
    """A lot world's treads grouped by side: {side: tops sorted}, a side keyed by its yaw and by which
    way it lies from the ego's path."""
    from labelgen.synth.world import K_TERRAIN
    t = w.static[w.static_kind == K_TERRAIN]
    x, y, _ = w.road.at(np.linspace(w.ego_s[0], w.ego_s[-1], 50), w.ego_d)
    yaw = np.round(np.degrees(np.arctan2(t[:, 7], t[:, 6])) % 180.0, 3)
    across = np.sign(-(t[:, 0] - x.mean()) * t[:, 7] + (t[:, 1] - y.mean()) * t[:, 6])
    sides = {}
    for k, key in enumerate(zip(yaw, across)):
        sides.setdefault(key, []).append(t[k, 3])
    return {k: sorted(v) for k, v in sides.items()}


def test_every_side_of_a_lot_rises_whole_and_nothing_floats_or_blocks_the_road():
    from labelgen.synth.world import EGO_CLEARANCE, K_CANOPY, K_TERRAIN, ROAD_CLEARANCE
    for seed in range(6):
        w = build_world(np.random.default_rng(seed), False, 20.0, "lot")
        sides = _terrain_sides(w)
        assert len(sides) == 4
        for tops in sides.values():                        # every tread there: none cleared off a road
            steps = np.diff([0.0] + tops)
            assert np.allclose(steps[:min(10, len(steps) - 1)], 0.25)
            assert (steps > 0).all() and (steps <= 1.0 + 1e-9).all()
        terrain = w.static[w.static_kind == K_TERRAIN]
        for box, kind in zip(w.static, w.static_kind):
            if kind in (K_TERRAIN, K_CANOPY) or box[2] == 0.0:
                continue
            # a lifted box stands no higher than the ground under its centre: the tallest tread there
            under = terrain[_signed_distance(box[None, :2], terrain)[0] < -1e-6]
            assert len(under) and box[2] <= under[:, 3].max() + 1e-9
        # along the whole path, access roads included: nothing but tree crowns within the clearances
        s = np.arange(w.road.s[0], w.road.s[-1], 0.5)
        cx, cy, _ = w.road.at(s)
        ex, ey, _ = w.road.at(s, w.ego_d)
        g = w.static[w.static_kind != K_CANOPY]
        assert _signed_distance(np.stack([cx, cy], 1), g).min() > ROAD_CLEARANCE - 1e-6
        assert _signed_distance(np.stack([ex, ey], 1), g).min() > EGO_CLEARANCE - 1e-6


def test_lots_keep_every_sensor_clear_and_annotate_what_they_hold():
    # the sensors (writer.CALIB, ego frame) stay >= 0.3 m outside every box that reaches below 2 m,
    # all drive long, in lots and parking aisles; every annotation points at a box of its kind
    from labelgen.synth.world import K_BARRIER, K_CAR, K_PED, K_TRUCK, ego_state
    from labelgen.synth.writer import CALIB
    want = {"vehicle.car": K_CAR, "vehicle.truck": K_TRUCK, "vehicle.motorcycle": K_BARRIER,
            "vehicle.bicycle": K_BARRIER, "human.pedestrian.adult": K_PED}
    sensors = np.array([tr[:2] for tr, _ in CALIB.values()])
    cats = set()
    for kind in ("lot", "parking"):
        for seed in range(8):
            w = build_world(np.random.default_rng(seed), False, 20.0, kind)
            g = w.static[w.static[:, 2] < 2.0]
            for t in np.arange(0.0, 20.0, 0.5):
                T = ego_state(w, t)[0]
                assert _signed_distance(sensors @ T[:2, :2].T + T[:2, 3], g).min() > 0.3, (kind, seed, t)
            for i, cat, att in w.static_ann:
                assert w.static_kind[i] == want[cat]
                cats.add((cat, att))
    assert {("vehicle.motorcycle", "cycle.without_rider"), ("vehicle.bicycle", "cycle.without_rider"),
            ("human.pedestrian.adult", "pedestrian.standing")} <= cats


def test_body_attitude_tilts_the_ego_and_the_lidar_sees_the_flat_ground_off_its_plane():
    # one pitch term of 1 degree (nose down, constant), no roll: ego_state's rotation is yaw then pitch about the
    # ego's y axis, and a lidar on that body sees the flat ground ahead at z = x tan(1 degree) in the ego frame
    import math
    from dataclasses import replace

    from labelgen.geometry import quat_of_rot, quat_to_rot, yaw_transform
    from labelgen.synth.lidar import simulate_lidar
    from labelgen.synth.world import body_attitude, build_world, draw_attitude, ego_state
    w = build_world(np.random.default_rng(0), False, 4.0)
    att = np.zeros((2, 3, 3))
    att[0, 0] = (math.radians(1.0), 0.0, math.pi / 2.0)         # sin(pi / 2) = 1: a constant 1 degree
    assert body_attitude(att, 3.0) == (math.radians(1.0), 0.0) and body_attitude(None, 3.0) == (0.0, 0.0)
    T_level, T = ego_state(w, 1.0)[0], ego_state(replace(w, attitude=att), 1.0)[0]
    p = math.radians(1.0)
    pitch = np.array([[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]])
    assert np.allclose(T[:3, :3], T_level[:3, :3] @ pitch, atol=1e-15) and np.array_equal(T[:3, 3], T_level[:3, 3])
    assert np.allclose(quat_to_rot(quat_of_rot(T[:3, :3])), T[:3, :3], atol=1e-12)
    # the lidar 1.84 m up on that body over empty flat ground
    body = np.eye(4)
    body[:3, :3] = pitch
    calib = yaw_transform(0.0, 0.0, 1.84, 0.0)
    pts, _ = simulate_lidar(np.zeros((0, 8)), np.zeros(0, np.int64), body @ calib, np.random.default_rng(1))
    ego = pts[:, :3].astype(np.float64) + calib[:3, 3]
    ahead = (np.abs(ego[:, 1]) < 0.5) & (ego[:, 0] > 5.0) & (ego[:, 0] < 40.0)
    assert ahead.sum() > 10
    assert np.allclose(ego[ahead, 2], ego[ahead, 0] * math.tan(p), atol=0.08)
    # a drawn attitude: zero mean, stationary scenes keep one tilt
    a = draw_attitude(np.random.default_rng(2), stationary=True)
    assert a.shape == (2, 3, 3) and np.all(a[:, :, 1] == 0.0)
    assert body_attitude(a, 0.0) == body_attitude(a, 17.0)


def test_pitch_roll_of_rot_inverts_rot_pitch_roll_whatever_the_yaw():
    # rot_z(yaw) @ rot_pitch_roll(p, r) reads back (p, r) at every yaw; Ry(p) @ Rx(r) as the textbook writes them
    import math

    from labelgen.geometry import pitch_roll_of_rot, rot_pitch_roll, rot_z
    for p, r in ((0.02, -0.01), (-0.3, 0.4), (0.0, 0.0)):
        ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        assert np.allclose(rot_pitch_roll(p, r), ry @ rx, atol=1e-15)
        for yaw in (0.0, 1.0, -2.5, math.pi):
            assert np.allclose(pitch_roll_of_rot(rot_z(yaw) @ rot_pitch_roll(p, r)), (p, r), atol=1e-12)


def test_quat_of_rot_inverts_quat_to_rot_on_every_branch():
    # random rotations (every one of Shepperd's four branches is taken) and the three half turns
    from labelgen.geometry import quat_of_rot, quat_to_rot
    rng = np.random.default_rng(0)
    qs = rng.normal(size=(4000, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    qs *= np.sign(qs[:, :1])
    for q in qs:
        assert np.allclose(quat_of_rot(quat_to_rot(q)), q, atol=1e-12)
    for q in ([0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]):
        R = quat_to_rot(q)
        assert np.allclose(quat_to_rot(quat_of_rot(R)), R, atol=1e-12)


def test_drawn_attitudes_have_zero_mean_and_the_stated_sd():
    # over many scenes and times the pitch and roll are zero-mean with sd ATTITUDE_SD_DEG (within 5 %)
    import math

    from labelgen.synth.world import ATTITUDE_SD_DEG, body_attitude, draw_attitude
    rng = np.random.default_rng(3)
    v = np.array([body_attitude(draw_attitude(rng, False), t) for t in rng.uniform(0.0, 20.0, 20000)])
    sd = np.degrees(v.std(axis=0))
    assert np.allclose(sd, ATTITUDE_SD_DEG, rtol=0.05) and np.all(np.abs(np.degrees(v.mean(axis=0))) < 0.02)
    assert math.isclose(ATTITUDE_SD_DEG[1], 0.29)


def test_the_writer_tilts_the_ego_pose_and_the_lidar_but_casts_the_radar_level(tmp_path, monkeypatch):
    # a 1 s scene: every ego_pose carries the attitude drawn from the scene's own stream at its time; the lidar
    # is cast from the tilted pose, the radar from the level one
    import json
    import math

    import labelgen.synth.writer as W
    from labelgen.geometry import quat_to_rot
    from labelgen.synth.world import body_attitude, draw_attitude, is_stationary_scene
    poses = {"lidar": [], "radar": []}
    lidar, radar = W.simulate_lidar, W.simulate_radar
    monkeypatch.setattr(W, "simulate_lidar", lambda b, k, s2g, rng: poses["lidar"].append(s2g) or lidar(b, k, s2g, rng))
    monkeypatch.setattr(W, "simulate_radar", lambda b, k, v, s2g, *a: poses["radar"].append(s2g) or radar(b, k, v, s2g, *a))
    root = W.write_synth(tmp_path / "w", scenes=1, seed=5, duration=1.0)
    att = draw_attitude(np.random.default_rng(np.random.SeedSequence([5, 0, 2])), is_stationary_scene(5, 0))
    checked = 0
    for rec in json.loads((root / "v1.0-synth" / "ego_pose.json").read_text()):
        R = quat_to_rot(rec["rotation"])
        pitch, roll = -math.asin(R[2, 0]), math.atan2(R[2, 1], R[2, 2])
        want = body_attitude(att, (rec["timestamp"] - W.EPOCH_US) * 1e-6)
        assert abs(pitch - want[0]) < 1e-9 and abs(roll - want[1]) < 1e-9
        checked += 1
    assert checked > 80 and max(abs(a) for a in body_attitude(att, 0.5)) > 1e-4
    assert all(np.allclose(p[:3, 2], [0.0, 0.0, 1.0], atol=1e-12) for p in poses["radar"])   # level
    assert len(poses["radar"]) > 40 and min(p[2, 2] for p in poses["lidar"]) < 1.0 - 1e-8   # tilted
