"""The synthetic ARS408 at range: far and near scan coverage, the elevation beam, the 125-cluster cap."""
from __future__ import annotations

import math

import numpy as np

from labelgen.synth import simulate_radar
from labelgen.synth.radar import (
    ELEV_HALF_BEAM_DEG,
    RADAR_GAIN_DB,
    RADAR_MAX_POINTS,
    RadarModel,
    cap_selection,
    elevation_loss_db,
)
from labelgen.synth.world import K_BUILDING, K_TERRAIN, box_row

# no false alarms and no returns from behind surfaces: every cluster is a scattering centre of a box
CLEAN = RadarModel(clutter_scale=0.0, ghost_scale=0.0)


def _sensor(z: float = 0.5) -> np.ndarray:
    s2g = np.eye(4)
    s2g[2, 3] = z            # the FRONT radar's mounting height
    return s2g


def _facade(r: float, bearing_deg: float, width: float = 40.0, height: float = 10.0) -> list[float]:
    """A 1 m deep façade `r` m away on `bearing_deg`, square to the line of sight."""
    a = math.radians(bearing_deg)
    return box_row(r * math.cos(a), r * math.sin(a), 0.0, height, 1.0, width, a)


def _run(rows, kinds, seed, model=CLEAN):
    boxes = np.asarray(rows, np.float64)
    return simulate_radar(boxes, np.asarray(kinds, np.int64), np.zeros((len(rows), 2)), _sensor(), np.zeros(2),
                          RADAR_GAIN_DB["RADAR_FRONT"], len(rows), np.random.default_rng(seed), model=model)


def test_facade_at_120_m_on_the_boresight_returns_clusters_in_the_far_beam():
    # 40 m wide at 120 m: it spans +-9.5 deg, and only the far scan (+-9 deg, 250 m) reaches past 100 m
    for seed in range(5):
        rec, box = _run([_facade(120.0, 0.0)], [K_BUILDING], seed)
        assert (box == 0).sum() >= 5 and np.all(box == 0)
        r, az = np.hypot(rec["x"], rec["y"]), np.degrees(np.arctan2(rec["y"], rec["x"]))
        # the face at 119.5 m; a 2-D radar reports the slant range, so up to 119.5 / cos(9 deg) from the top layer
        assert np.all((r > 119.5 - 1.5) & (r < 119.5 / math.cos(math.radians(9.0)) + 1.5))
        assert np.all(np.abs(az) <= 9.0 + 4 * 0.4)        # the far beam, widened by 4 sd of azimuth noise


def test_facade_at_120_m_and_30_deg_off_axis_returns_nothing():
    # the near scan reaches 100 m out to +-40 deg: at 120 m and 30 deg nothing returns; at 90 m it does
    for seed in range(5):
        rec, _ = _run([_facade(120.0, 30.0)], [K_BUILDING], seed)
        assert len(rec) == 0
    near = [(_run([_facade(90.0, 30.0)], [K_BUILDING], seed)[1] == 0).sum() for seed in range(5)]
    assert min(near) >= 5


def test_elevation_beam_sees_a_tall_facade_over_a_crest():
    # a 3 m crest 40 m out (the lots' terrain) and a façade 100 m out, both across the whole fan. From 0.5 m
    # the level and 3 deg layers meet the crest (2.6 m up at 40 m); the 6 deg layer passes over it, 11.0 m
    # up at 100 m, and the 9 deg layer 16.3 m up: a 15 m façade returns, an 8 m one is passed over
    crest = box_row(45.0, 0.0, 0.0, 3.0, 10.0, 400.0, 0.0)
    counts = {}
    for h in (15.0, 8.0):
        counts[h] = [int((_run([crest, _facade(100.0, 0.0, 400.0, h)], [K_TERRAIN, K_BUILDING], s)[1] == 1).sum())
                     for s in range(5)]
    assert min(counts[15.0]) >= 5 and max(counts[8.0]) == 0


def test_elevation_loss_is_6_db_two_way_at_the_datasheet_field_of_view_edge():
    near, far = ELEV_HALF_BEAM_DEG
    assert np.allclose(elevation_loss_db(np.radians([0.0, near, near / 2]), False), [0.0, 6.0, 1.5])
    assert np.allclose(elevation_loss_db(np.radians([far]), True), [6.0])


def test_cap_keeps_every_far_scan_cluster_and_a_uniform_subset_of_the_rest():
    far = np.zeros(300, bool)
    far[np.random.default_rng(1).choice(300, 40, replace=False)] = True
    keep = cap_selection(far, np.random.default_rng(7))
    rng = np.random.default_rng(7)                    # the rule, step by step, on the same draws
    fi, ni = np.flatnonzero(far), np.flatnonzero(~far)
    fi = fi[rng.permutation(40)[:125]]
    ni = ni[rng.permutation(260)[:85]]
    assert np.array_equal(keep, np.sort(np.concatenate([fi, ni])))
    assert len(keep) == RADAR_MAX_POINTS == 125 and np.all(np.diff(keep) > 0) and far[keep].sum() == 40
    # uniform: over many draws every near cluster is kept with probability 85 / 260
    kept = np.zeros(300)
    for s in range(2000):
        kept[cap_selection(far, np.random.default_rng(s))] += 1
    assert np.all(kept[far] == 2000)
    assert abs(kept[~far].mean() / 2000 - 85 / 260) < 1e-9 and np.abs(kept[~far] / 2000 - 85 / 260).max() < 0.05
    # more far-scan clusters than the cap: a random 125 of them, no near one
    many = np.r_[np.ones(130, bool), np.zeros(20, bool)]
    k = cap_selection(many, np.random.default_rng(3))
    assert len(k) == 125 and many[k].all()


def test_near_and_far_scans_detect_centres_independently_one_per_resolution_cell():
    # a strong façade on the boresight (detection certain in both scans): at 50 m both scans report its
    # centres, each scan no two within one of its resolution cells; at 120 m, beyond the near scan's 100 m, the
    # far scan alone
    from labelgen.synth.radar import NEAR_SCAN_M, RANGE_RES_M, _detections, azimuth_resolution_deg
    for at, both in ((50.0, True), (120.0, False)):
        boxes = np.asarray([_facade(at, 0.0, 14.0)], np.float64)   # within +-8 deg at 50 m
        _, b, r, _, _, az, key, far = _detections(boxes, np.asarray([K_BUILDING]), np.zeros((1, 2)), _sensor(), 40.0,
                                                  np.random.default_rng(0))
        assert far.sum() >= 3 and np.all(b == 0)
        if both:
            assert (~far).sum() >= 3
            for scan in (False, True):
                m = far == scan
                dr = np.abs(r[m][:, None] - r[m][None, :])
                da = np.degrees(np.abs(az[m][:, None] - az[m][None, :]))
                same = (dr < RANGE_RES_M[int(scan)]) & (da < azimuth_resolution_deg(az[m], scan)[:, None])
                assert same.sum() == m.sum()                        # each only with itself
        else:
            assert not (~far).any() and np.all(r > NEAR_SCAN_M)


def test_one_cluster_per_resolution_cell_the_strongest():
    # resolve_cells: of two detections of one scan within 0.39 m (near) and the azimuth resolution with the same
    # radial velocity, the stronger alone; apart in range, in scan, in radial velocity or in azimuth, both
    from labelgen.synth.radar import azimuth_resolution_deg, resolve_cells

    def pair(dr=0.2, daz=1.0, at=10.0, dvr=0.0, far=(False, False)):
        az = np.radians([at, at + daz])
        return resolve_cells(np.array([30.0, 30.0 + dr]), az, np.array([0.0, dvr]), np.array([5.0, 9.0]),
                             np.array(far)).tolist()
    assert pair() == [False, True]
    assert pair(dr=0.5) == pair(dvr=0.5) == pair(far=(False, True)) == pair(daz=4.0) == [True, True]
    assert pair(dr=1.0, far=(True, True)) == [False, True]               # the far scan's range cell is 1.79 m
    assert pair(daz=2.0, far=(True, True)) == [True, True]               # and its azimuth cell 1.6 deg
    # the near scan's azimuth cell widens off the boresight: 3.2 deg at 0, 4.5 at 45, 12.3 at 60 deg (datasheet)
    assert np.allclose(azimuth_resolution_deg(np.radians([0.0, 45.0, 60.0, -52.5]), False), [3.2, 4.5, 12.3, 8.4])
    assert pair(daz=6.0, at=20.0) == [True, True] and pair(daz=6.0, at=50.0) == [False, True]


def test_radar_detail_of_the_real_scene_exact():
    # scene-0916's keyframes: 9 of 41 FRONT sweeps and 16 of all 205 at the 125 cap; the rows are the same for
    # every channel and the ratios of a dataroot against itself are 1 (differences 0 for the RCS rows)
    from realdata import REAL

    from labelgen.synth.stats import compare_radar_detail, radar_detail
    d = radar_detail(REAL, "v1.0-mini")
    assert d["RADAR_FRONT"]["sweeps"] == 41 and d["ALL"]["sweeps"] == 205
    assert d["RADAR_FRONT"]["cap"] == 9 / 41 and d["ALL"]["cap"] == 16 / 205
    assert abs(d["ALL"]["median_m"] - 39.35) < 0.01 and abs(d["ALL"]["beyond_60"] - 0.2598) < 1e-4
    assert len(d["ALL"]["hist"]) == 25 and abs(sum(d["ALL"]["hist"]) - 1.0) < 1e-9
    rows = compare_radar_detail(d, d)
    assert len({tuple(q for q, *_ in v) for v in rows.values()}) == 1
    for v in rows.values():
        for q, s, r, x in v:
            assert x == (0.0 if q.endswith("diff") else 1.0) or (math.isnan(s) and math.isnan(r)), q


def test_the_near_scan_loses_the_datasheets_gain_beyond_45_degrees():
    # two-way loss 0 within +-45 deg, 40 log10(70 / 20) = 21.8 dB at +-60 deg (the datasheet's near range 70 m
    # there, 20 m at 60 deg), linear in between; a pole (no RCS spread) 20 m away at 30 and at 55 deg: every
    # near-scan detection's SNR is the radar equation's less the elevation loss of its layer and the pattern loss
    # at its azimuth, exactly, and its reported RCS is the same at both bearings (the loss is not in the RCS)
    from labelgen.synth.radar import R_REF, RADAR_ELEV_DEG, _detections, near_pattern_loss_db
    from labelgen.synth.world import K_POLE
    loss = near_pattern_loss_db(np.radians([0.0, 45.0, 52.5, -60.0]))
    assert np.allclose(loss, [0.0, 0.0, 20.0 * math.log10(3.5), 40.0 * math.log10(3.5)], atol=1e-12)
    quiet = RadarModel(rcs_sd_scale=0.0, clutter_scale=0.0, ghost_scale=0.0)
    layers = 60.0 - elevation_loss_db(np.radians(RADAR_ELEV_DEG), False)
    rcs = {}
    for bearing in (30.0, 55.0):
        a = math.radians(bearing)
        boxes = np.asarray([box_row(20.0 * math.cos(a), 20.0 * math.sin(a), 0.0, 6.0, 0.22, 0.22, 0.0)], np.float64)
        n, q = 0, []
        for s in range(30):
            _, _, r, rc, snr, az, _, far = _detections(boxes, np.asarray([K_POLE]), np.zeros((1, 2)), _sensor(), 60.0,
                                                       np.random.default_rng(s), quiet)
            left = snr[~far] + near_pattern_loss_db(az[~far]) + 40.0 * np.log10(r[~far] / R_REF) - rc[~far]
            assert np.all(np.abs(left[:, None] - layers[None, :]).min(1) < 1e-9)
            if bearing == 55.0:
                assert np.all(near_pattern_loss_db(az[~far]) > 12.0)
            n += int((~far).sum())
            q += rc[~far].tolist()
        assert n >= 10
        rcs[bearing] = set(np.round(q, 9))
    assert rcs[55.0] == rcs[30.0] and len(rcs[30.0]) == 1


def test_cluster_neighbours_and_near_scan_azimuth_of_the_real_scene_exact():
    # scene-0916's keyframes, 0-30 m and 10-30 deg off the boresight: 173 of 2056 clusters have another of their
    # sweep within 0.4 m in range and 1 deg in azimuth, 399 within 3.2 deg; beyond 60 m at 45-61 deg none of 100
    from realdata import REAL

    from labelgen.synth.stats import cluster_neighbours
    d = cluster_neighbours(REAL, "v1.0-mini")
    assert d["0-30 m, 10-30 deg"] == (173 / 2056, 399 / 2056, 2056)
    assert d["60-300 m, 45-61 deg"] == (0.0, 0.0, 100) and len(d) == 9
    # the near scan off the boresight: the back radars' 82 keyframe sweeps hold 114 clusters at 55-60 deg, of
    # median RCS 10.5 dBsm at 10-40 m
    from labelgen.synth.stats import near_scan_azimuth
    back = near_scan_azimuth(REAL, "v1.0-mini")["BACK"]["55-60"]
    assert math.isclose(back[0], 114 / 82, rel_tol=1e-12) and back[2] == 10.5


def test_a_ghost_in_a_targets_resolution_cell_is_not_reported(monkeypatch):
    # a pole 20 m ahead and one ghost of it on its bearing, 1 dB weaker: 0.2 m behind it (inside its 0.39 m range
    # cell) the ghost is no cluster of its own; 5 m behind it, it is
    from labelgen.synth import radar
    from labelgen.synth.world import K_POLE
    boxes = np.asarray([box_row(20.0, 0.0, 0.0, 6.0, 0.22, 0.22, 0.0)], np.float64)
    quiet = RadarModel(rcs_sd_scale=0.0, clutter_scale=0.0)
    for behind, ghost_reported in ((0.2, False), (5.0, True)):
        monkeypatch.setattr(radar, "_ghosts", lambda r, rcs, key, rng, model, d=behind: (
            np.zeros(min(1, len(r)), np.int64), r[:1] + d, rcs[:1] - 1.0))
        seen = 0
        for s in range(10):
            r, _, _, b, _, src = radar.reported_clusters(boxes, np.asarray([K_POLE]), np.zeros((1, 2)), _sensor(),
                                                         60.0, np.random.default_rng(s), None, quiet)
            if (b == 0).any():
                seen += 1
                assert ((src == radar.SOURCE_GHOST).sum() == 1) == ghost_reported
        assert seen >= 3
