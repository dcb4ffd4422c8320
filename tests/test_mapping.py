"""occnet/deploy/fusion.py, map_scores.py, map_output.py and occnet/learn/calibration.py on hand-made frames: exact, analytic checks.

Fusion: a frame with p_unobs = 1 leaves the map untouched; N identical frames saturate at the clamp
after exactly ceil(bound / per-frame update) frames; one frame's update is
ln((p_occ + p_unobs/2) / (p_free + p_unobs/2)); a frame touches only its footprint. Scores: the
four map scores on a 2 x 3 map counted by hand. ROS export: PGM + YAML read back by map_server's
rule give the classes and the origin. Calibration: a known temperature is recovered from logits
drawn from it; ECE of hand-made probabilities; a calibration fit for other weights is refused.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from labelgen.common.errors import StoreError
from labelgen.grid import FREE, OCCUPIED, UNOBSERVED, GridSpec
from occnet.deploy.fusion import MapParams, Mapper
from occnet.deploy.map_scores import add_counts, map_counts, map_scores
from occnet.deploy.map_output import read_ros_map, render_png, write_ros_map

SG = GridSpec(x_min=0.0, x_max=4.0, y_min=-2.0, y_max=2.0, res=1.0)   # 4 x 4 sensor cells
MG = GridSpec(x_min=-10.0, x_max=10.0, y_min=-10.0, y_max=10.0, res=1.0)
POSE = np.eye(4)
P = MapParams(res=1.0, visibility="none")  # the update rule itself; the gating has its own tests
L_HIT, L_MISS, L_MIN, L_MAX = P.logodds()


def probs(p_free, p_occ, p_unobs):
    """(3, 4, 4) uint8 * 255 frame, the same probabilities in every cell."""
    q = np.zeros((3,) + SG.shape, np.uint8)
    q[0], q[1], q[2] = round(p_free * 255), round(p_occ * 255), round(p_unobs * 255)
    return q


def footprint_cells(m: Mapper) -> np.ndarray:
    """The map cells under the sensor grid at POSE: x 0..4, y -2..2 -> rows 10..14, cols 8..12."""
    return m.lo[10:14, 8:12]


def test_unobserved_frame_leaves_the_map_untouched():
    m = Mapper(MG, SG, P, "probabilistic")
    m.add_probs(probs(0.2, 0.3, 0.5), POSE)
    before = m.lo.copy(), m.seen.copy()
    m.add_probs(probs(0.0, 0.0, 1.0), POSE)
    assert np.array_equal(m.lo, before[0]) and np.array_equal(m.seen, before[1])
    fresh = Mapper(MG, SG, P, "probabilistic")
    fresh.add_probs(probs(0.0, 0.0, 1.0), POSE)
    assert not fresh.lo.any() and not fresh.seen.any() and (fresh.classes() == UNOBSERVED).all()


def test_one_frame_update_is_the_expected_octomap_update():
    m = Mapper(MG, SG, P, "probabilistic")
    q = probs(0.2, 0.5, 0.3)
    m.add_probs(q, POSE)
    pf, po, pu = (float(q[i, 0, 0]) for i in (0, 1, 2))
    want = (po * L_HIT + pf * L_MISS) / (pf + po + pu)
    assert np.allclose(footprint_cells(m), want, atol=1e-6)
    assert np.count_nonzero(m.lo) == 16  # the footprint, nothing else


def test_one_hot_probabilities_fuse_exactly_as_classes():
    rng = np.random.default_rng(2)
    poses = []
    for k in range(6):
        a = rng.uniform(-np.pi, np.pi)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:2, 3] = rng.uniform(-4, 4, 2)
        poses.append(T)
    cls = rng.integers(0, 3, size=(6,) + SG.shape).astype(np.uint8)
    q = np.zeros((6, 3) + SG.shape, np.uint8)
    for c in range(3):
        q[:, c][cls == c] = 255
    a, b = Mapper(MG, SG, P, "probabilistic"), Mapper(MG, SG, P, "classes")
    for i in range(6):
        a.add_probs(q[i], poses[i])
        b.add(cls[i], poses[i])
    assert np.allclose(a.lo, b.lo, atol=1e-6) and np.array_equal(a.seen, b.seen)


def test_mixture_update_variant():
    pm = MapParams(res=1.0, net_update="mixture", visibility="none")
    m = Mapper(MG, SG, pm, "probabilistic")
    q = probs(0.2, 0.5, 0.3)
    m.add_probs(q, POSE)
    a, b, u = (float(q[i, 0, 0]) for i in (1, 0, 2))
    want = math.log((a + u / 2) / (b + u / 2))  # 255ths cancel
    assert L_MISS < want < L_HIT and np.allclose(footprint_cells(m), want, atol=1e-6)
    m2 = Mapper(MG, SG, pm, "probabilistic")
    m2.add_probs(probs(0.05, 0.95, 0.0), POSE)  # ln 19 = 2.9 > one hit: clipped to one OctoMap hit
    assert np.allclose(footprint_cells(m2), L_HIT, atol=1e-6)
    m3 = Mapper(MG, SG, pm, "probabilistic")
    m3.add_probs(probs(0.0, 0.0, 1.0), POSE)
    assert not m3.lo.any() and not m3.seen.any()


@pytest.mark.parametrize("frame,bound,step", [((0.0, 1.0, 0.0), "max", "hit"), ((1.0, 0.0, 0.0), "min", "miss")])
def test_identical_frames_saturate_at_the_clamp(frame, bound, step):
    b = L_MAX if bound == "max" else L_MIN
    d = L_HIT if step == "hit" else L_MISS
    n_sat = math.ceil(b / d)  # 0.97: 3.48 / 0.85 -> 5 frames; 0.12: -1.99 / -0.41 -> 5 frames
    m = Mapper(MG, SG, P, "probabilistic")
    for i in range(n_sat + 3):
        m.add_probs(probs(*frame), POSE)
        want = b if i + 1 >= n_sat else (i + 1) * d
        assert np.allclose(footprint_cells(m), want, atol=1e-5), i
    cls = m.classes()[10:14, 8:12]
    assert (cls == (OCCUPIED if bound == "max" else FREE)).all()


def test_probabilistic_map_classes_use_the_ros_thresholds():
    m = Mapper(MG, SG, P, "probabilistic")
    m.add_probs(probs(1.0, 0.0, 0.0), POSE)  # one full miss: P(occ) = 0.4 > free_thresh 0.196: not yet free
    assert (m.classes()[10:14, 8:12] == UNOBSERVED).all()
    for _ in range(3):  # four misses: logit -1.62 < logit 0.196 = -1.41
        m.add_probs(probs(1.0, 0.0, 0.0), POSE)
    assert (m.classes()[10:14, 8:12] == FREE).all()
    m = Mapper(MG, SG, P, "probabilistic")
    m.add_probs(probs(0.0, 1.0, 0.0), POSE)  # one hit 0.85 > logit 0.65 = 0.62
    assert (m.classes()[10:14, 8:12] == OCCUPIED).all()
    # classes fusion keeps the sign rule: one miss is free
    c = Mapper(MG, SG, P, "classes")
    c.add(np.zeros(SG.shape, np.uint8), POSE)
    assert (c.classes()[10:14, 8:12] == FREE).all() and np.allclose(footprint_cells(c), L_MISS)


def test_ism_logodds_frame_clipped_and_zero_untouched():
    m = Mapper(MG, SG, P, "probabilistic")
    d = np.zeros(SG.shape, np.float32)
    d[0, 0], d[1, 1], d[2, 2] = 5.0, -5.0, 0.3
    m.add_logodds(d, POSE)
    assert m.lo[10, 8] == pytest.approx(L_HIT) and m.lo[11, 9] == pytest.approx(L_MISS)
    assert m.lo[12, 10] == pytest.approx(0.3) and np.count_nonzero(m.lo) == 3 and m.seen.sum() == 3


def test_map_scores_by_hand():
    # ref:  F F O / U U O ; map: F O O / F U U
    ref = np.array([[FREE, FREE, OCCUPIED], [UNOBSERVED, UNOBSERVED, OCCUPIED]], np.uint8)
    pred = np.array([[FREE, OCCUPIED, OCCUPIED], [FREE, UNOBSERVED, UNOBSERVED]], np.uint8)
    mapped = (ref != UNOBSERVED) | (pred != UNOBSERVED)   # all but cell (1, 1)
    s = map_scores(map_counts(pred, ref, mapped))
    assert s["false_free_share"] == pytest.approx(1 / 2)   # map free: (0,0) ref free, (1,0) ref unobserved
    assert s["occupied_recall"] == pytest.approx(1 / 2)    # ref occupied (0,2) hit, (1,2) missed
    # two-class over ref-observed cells: free IoU 1/2 ((0,0) of {(0,0),(0,1)}), occupied IoU 1/3
    assert s["iou"]["free"] == pytest.approx(1 / 2) and s["iou"]["occupied"] == pytest.approx(1 / 3)
    assert s["miou"] == pytest.approx((1 / 2 + 1 / 3) / 2)
    # three-class over 5 mapped cells: free 1/3, occupied 1/3, unobserved 0 / 2 -> mean 2/9
    assert s["iou3"]["free"] == pytest.approx(1 / 3) and s["iou3"]["occupied"] == pytest.approx(1 / 3)
    assert s["iou3"]["unobserved"] == 0.0 and s["miou3"] == pytest.approx(2 / 9) and s["cells3"] == 5
    c = map_counts(pred, ref, mapped)
    assert map_scores(add_counts(c, c))["miou3"] == pytest.approx(2 / 9)  # counts add over scenes


def test_ros_export_round_trip_and_png(tmp_path):
    mg = GridSpec(x_min=-3.2, x_max=1.6, y_min=10.0, y_max=12.4, res=0.4)
    rng = np.random.default_rng(0)
    cls = rng.choice([FREE, OCCUPIED, UNOBSERVED], size=mg.shape).astype(np.uint8)
    pgm, yml = write_ros_map(cls, mg, tmp_path / "net")
    back, meta = read_ros_map(yml)
    assert np.array_equal(back, cls)
    assert meta["origin"] == [-3.2, 10.0, 0.0] and meta["resolution"] == 0.4 and meta["negate"] == 0
    assert meta["image"] == "net.pgm" and meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196
    raw = pgm.read_bytes()
    assert raw.startswith(b"P5\n%d %d\n255\n" % (mg.rows, mg.cols))  # width = x cells, height = y cells
    img = np.frombuffer(raw[-mg.rows * mg.cols:], np.uint8).reshape(mg.cols, mg.rows)
    # top-left pixel = the cell of highest y at lowest x; white free, black occupied, grey unknown
    assert img[0, 0] == {FREE: 254, OCCUPIED: 0, UNOBSERVED: 205}[int(cls[0, -1])]
    assert set(np.unique(img)) <= {0, 205, 254}
    import cv2
    png = cv2.imread(str(render_png(cls, tmp_path / "net.png", "scene: net")), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(png[:mg.cols, :mg.rows], img)  # the same pixels, a legend strip below


# ---------------------------------------------------------------- calibration

def test_temperature_recovered_and_ece():
    from occnet.learn.calibration import ece, fit_temperature, nll, softmax_t
    rng = np.random.default_rng(1)
    z = rng.normal(0, 3, size=(200_000, 3))
    t_true = 2.5
    p = softmax_t(z, t_true)
    y = (rng.random(len(z))[:, None] > np.cumsum(p, 1)).sum(1)  # labels drawn from softmax(z / 2.5)
    t = fit_temperature(z, y)
    assert t == pytest.approx(t_true, rel=0.03)
    assert nll(z, y, t) < nll(z, y, 1.0)
    assert ece(softmax_t(z, t), y)["ece"] < 0.01 < ece(softmax_t(z, 1.0), y)["ece"]
    # hand-made: two cells at confidence 0.9 (one right), two at 0.6 (both right): ECE = (2*0.4 + 2*0.4) / 4
    pr = np.array([[0.9, 0.05, 0.05], [0.9, 0.05, 0.05], [0.6, 0.3, 0.1], [0.6, 0.3, 0.1]])
    e = ece(pr, np.array([0, 1, 0, 0]))
    assert e["ece"] == pytest.approx(0.4) and sum(e["bins"]["count"]) == 4


def test_nll_is_the_mean_negative_log_softmax():
    from occnet.learn.calibration import nll
    # equal logits: -log(1/3) for any label and T; one dominant logit at T: log(1 + 2 e^(-d/T))
    assert nll(np.zeros((5, 3), np.float32), np.array([0, 1, 2, 0, 1]), 0.7) == pytest.approx(np.log(3), abs=1e-15)
    z = np.array([[4.0, 0.0, 0.0]], np.float32)
    assert nll(z, np.array([0]), 2.0) == pytest.approx(np.log1p(2 * np.exp(-2.0)), rel=1e-14)
    rng = np.random.default_rng(0)  # float32 or float64 logits: the numpy formula in float64
    z = rng.normal(0, 5, size=(1000, 3)).astype(np.float32)
    y = rng.integers(0, 3, 1000)
    zt = z.astype(np.float64) / 1.3
    ref = -(zt[np.arange(1000), y] - zt.max(1) - np.log(np.exp(zt - zt.max(1, keepdims=True)).sum(1))).mean()
    assert nll(z, y, 1.3) == pytest.approx(ref, rel=1e-13) == nll(z.astype(np.float64), y, 1.3)


def test_calibration_of_other_weights_is_refused(tmp_path):
    from occnet.learn.checkpoint import check_calibration, load_calibration_file
    f = tmp_path / "calibration.json"
    f.write_text(json.dumps({"calibration": {"temperature": 1.7, "checkpoint_digest": "ab" * 32}}))
    assert load_calibration_file(f, "ab" * 32)["temperature"] == 1.7
    with pytest.raises(StoreError, match=r"calibration\.json: calibration does not match its checkpoint") as e:
        load_calibration_file(f, "cd" * 32)
    assert "\n" not in str(e.value)
    with pytest.raises(StoreError, match="not an occ calibration"):
        check_calibration({"temperature": -1}, None, "x")


def test_footprint_kernel_equals_brute_force_inverse_mapping():
    """Each frame updates exactly the map cells whose centre falls into its sensor grid (the row-span
    shortcut drops no cell and adds none), for rotated and shifted poses."""
    rng = np.random.default_rng(3)
    sg = GridSpec(x_min=0.0, x_max=6.0, y_min=-1.5, y_max=1.5, res=0.5)
    mg = GridSpec(x_min=-8.0, x_max=8.0, y_min=-8.0, y_max=8.0, res=0.25)
    for a in list(rng.uniform(-np.pi, np.pi, 20)) + [0.0, np.pi / 2, -np.pi / 2, np.pi]:
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:2, 3] = rng.uniform(-3, 3, 2)
        m = Mapper(mg, sg, MapParams(res=0.25))
        m.add(np.zeros(sg.shape, np.uint8), T)  # every sensor cell FREE: one miss wherever it lands
        ii, jj = np.meshgrid(np.arange(mg.rows), np.arange(mg.cols), indexing="ij")
        g = np.stack([mg.x_min + (ii + 0.5) * mg.res, mg.y_min + (jj + 0.5) * mg.res], -1) - T[:2, 3]
        s = g @ T[:2, :2]  # R^T (g - t)
        r, c = np.floor((s[..., 0] - sg.x_min) / sg.res), np.floor((s[..., 1] - sg.y_min) / sg.res)
        inside = (r >= 0) & (r < sg.rows) & (c >= 0) & (c < sg.cols)
        assert np.array_equal(m.seen.astype(bool), inside), a


# ---------------------------------------------------------------- visibility-gated fusion and where free is claimed

def gated(**kw) -> MapParams:
    return MapParams(res=1.0, visibility="gated", **kw)


def test_gated_update_behind_a_return_keeps_only_the_occupied_part():
    # SG: 4 x 4 cells, the radar at (row 0, col 2); a wall of returns on sensor row 1 (x 1-2 m)
    clusters = np.zeros(SG.shape, np.uint8)
    clusters[1] = 1
    q = probs(0.6, 0.2, 0.2)
    m = Mapper(MG, SG, gated(blocker="hard", blocker_p_occ=0.5), "probabilistic")
    m.add_probs(q, POSE, clusters)
    pf, po, pu = (float(q[i, 0, 0]) for i in (0, 1, 2))
    s = pf + po + pu
    lo = footprint_cells(m)
    assert np.allclose(lo[0], (po * L_HIT + pf * L_MISS) / s, atol=1e-6)  # in front: the full update
    assert np.allclose(lo[1:], po * L_HIT / s, atol=1e-6)  # the returns and behind them: no free evidence


def test_gating_all_evidence_keeps_the_returns_and_nothing_behind_them():
    # the wall of test_gated_update_behind_a_return...: gated_evidence "all" also drops the occupied share
    # behind the returns (no ray reaches there), keeps it on the returns themselves, and in front the full update
    clusters = np.zeros(SG.shape, np.uint8)
    clusters[1] = 1
    q = probs(0.6, 0.2, 0.2)
    m = Mapper(MG, SG, gated(blocker="hard", blocker_p_occ=0.5, gated_evidence="all"), "probabilistic")
    m.add_probs(q, POSE, clusters)
    pf, po, pu = (float(q[i, 0, 0]) for i in (0, 1, 2))
    s = pf + po + pu
    lo = footprint_cells(m)
    assert np.allclose(lo[0], (po * L_HIT + pf * L_MISS) / s, atol=1e-6)
    assert np.allclose(lo[1], po * L_HIT / s, atol=1e-6) and np.all(lo[2:] == 0.0) and np.all(m.seen[12:14, 8:12] == 0)


def test_gated_soft_update_straight_ahead_by_hand():
    q = probs(0.6, 0.2, 0.2)  # p_occ 51 / 255 = 0.2 in every cell: transmittance 0.8 per cell in front
    m = Mapper(MG, SG, gated(blocker="soft"), "probabilistic")
    m.add_probs(q, POSE, np.zeros(SG.shape, np.uint8))
    pf, po, pu = (float(q[i, 0, 0]) for i in (0, 1, 2))
    s = pf + po + pu
    col = footprint_cells(m)[:, 2]  # the ray along x from the radar crosses one cell per row
    want = [(po * L_HIT + 0.8 ** r * pf * L_MISS) / s for r in range(4)]
    assert np.allclose(col, want, atol=1e-6)


def test_gated_equals_ungated_when_nothing_blocks_and_none_needs_no_clusters():
    rng = np.random.default_rng(5)
    q = np.zeros((5, 3) + SG.shape, np.uint8)
    q[:, 0] = rng.integers(0, 256, (5,) + SG.shape)
    q[:, 2] = 255 - q[:, 0]  # p_occ = 0: nothing blocks
    a, b = Mapper(MG, SG, gated(), "probabilistic"), Mapper(MG, SG, P, "probabilistic")
    for i in range(5):
        a.add_probs(q[i], POSE, np.zeros(SG.shape, np.uint8))
        b.add_probs(q[i], POSE)
    assert np.array_equal(a.lo, b.lo) and np.array_equal(a.seen, b.seen)
    with pytest.raises(ValueError, match="clusters"):
        Mapper(MG, SG, gated(), "probabilistic").add_probs(q[0], POSE)


def test_a_gated_map_is_free_below_its_own_threshold():
    # one full miss (-0.41): below logit 0.48 = -0.08, not below map_saver's logit 0.196 = -1.41
    q, clusters = probs(1.0, 0.0, 0.0), np.zeros(SG.shape, np.uint8)
    a, b = Mapper(MG, SG, gated(gated_free_thresh=0.48), "probabilistic"), Mapper(MG, SG, P, "probabilistic")
    a.add_probs(q, POSE, clusters)
    b.add_probs(q, POSE)
    assert np.array_equal(a.lo, b.lo) and a.gated and not b.gated
    assert set(np.unique(a.classes()[a.seen == 1])) == {FREE}
    assert set(np.unique(b.classes()[b.seen == 1])) == {UNOBSERVED}


def test_returns_the_map_already_holds_block_later_frames_without_a_return():
    """blocker "persistent": frame 1 returns from a wall on sensor row 2 (x 2-3 m): the returns' map has
    a hit there (logit 0.7 = 0.85 > logit 0.65) and misses in front. Frame 2 sees the same place with no
    return: the held wall blocks its free evidence behind it, not in front of it nor on it. The net's
    own p_occ (0.9 on row 2, no return) never blocks: a fresh map lets such a frame see everywhere.
    A later frame whose rays cross the wall's cells without a return clears them (one miss: 0.85 - 0.41)."""
    q = probs(0.6, 0.2, 0.2)
    pf, po, pu = (float(q[i, 0, 0]) for i in (0, 1, 2))
    s = pf + po + pu
    none, wall = np.zeros(SG.shape, np.uint8), np.zeros(SG.shape, np.uint8)
    wall[2] = 1
    m = Mapper(MG, SG, gated(blocker="persistent", blocker_p_occ=1.0), "probabilistic")
    m.add_probs(q, POSE, wall)
    assert np.allclose(m.returns_map()[10:14, 8:12], np.array([[L_MISS] * 4, [L_MISS] * 4, [L_HIT] * 4, [0] * 4]))
    assert np.array_equal(m.occupied_in_view(POSE), wall)
    before = footprint_cells(m).copy()
    m.add_probs(q, POSE, none)
    d = footprint_cells(m) - before
    assert np.allclose(d[:3], (po * L_HIT + pf * L_MISS) / s, atol=1e-6)  # in front and on the wall: seen
    assert np.allclose(d[3], po * L_HIT / s, atol=1e-6)  # behind the wall the returns' map holds: no free evidence
    assert not m.occupied_in_view(POSE).any()  # frame 2's rays crossed the wall's cells without a return
    strong = probs(0.05, 0.9, 0.05)
    fresh = Mapper(MG, SG, gated(blocker="persistent", blocker_p_occ=1.0), "probabilistic")
    fresh.add_probs(strong, POSE, none)
    fresh.add_probs(strong, POSE, none)
    pf, po, pu = (float(strong[i, 0, 0]) for i in (0, 1, 2))
    s = pf + po + pu
    assert np.allclose(footprint_cells(fresh), 2 * (po * L_HIT + pf * L_MISS) / s, atol=1e-6)
    # blocker_p_occ below the frame's p_occ: its own cells block too (the first row stops every ray)
    own = Mapper(MG, SG, gated(blocker="persistent", blocker_p_occ=0.5), "probabilistic")
    own.add_probs(strong, POSE, none)
    assert np.allclose(footprint_cells(own)[1:], po * L_HIT / s, atol=1e-6)


def test_the_maps_occupied_cells_seen_from_a_turned_frame():
    # the radar at (5, -3) looking along global +y: sensor x is global y, sensor y is global -x
    pose = np.eye(4)
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    pose[:2, 3] = [5.0, -3.0]
    m = Mapper(MG, SG, gated(blocker="persistent"), "probabilistic")
    m.returns_map()[15, 9] = 1.0  # the map cell x 5-6, y -1..0: global (5.5, -0.5) -> sensor (2.5, -0.5) -> cell (2, 1)
    m.returns_map()[15, 10] = 0.5  # below logit 0.65 = 0.62: not occupied
    want = np.zeros(SG.shape, np.uint8)
    want[2, 1] = 1
    assert np.array_equal(m.occupied_in_view(pose), want)


def test_bad_visibility_parameters():
    from labelgen.common.errors import ConfigError
    for kw in ({"visibility": "maybe"}, {"blocker": "fuzzy"}, {"blocker": "persistant"}, {"blocker_p_occ": 1.5}, {"gated_free_thresh": 0.6},
               {"gated_evidence": "some"}):
        with pytest.raises(ConfigError):
            MapParams(**kw)


def test_distance_bands_and_free_pr_curve_by_hand():
    from occnet.deploy.fusion import map_classes
    from occnet.deploy.map_scores import (claim_counts, claim_scores, pr_thresholds, precision_at_recall,
                                          track_distance)
    mg = GridSpec(x_min=0.0, x_max=50.0, y_min=0.0, y_max=10.0, res=10.0)  # 5 x 1 cells of 10 m
    dist = track_distance(mg, np.array([[5.0, 5.0]]))  # the track: cell 0's centre
    assert dist[:, 0].tolist() == [0.0, 10.0, 20.0, 30.0, 40.0]
    pm = MapParams(res=10.0)
    lo = np.array([[-1.9], [-1.0], [-1.5], [-1.6], [-1.45]], np.float32)
    seen = np.ones(lo.shape, np.uint8)
    pred = map_classes(lo, seen, *pm.thresholds())  # free below logit 0.196 = -1.41: F U F F F
    ref = np.array([[FREE], [FREE], [UNOBSERVED], [FREE], [OCCUPIED]], np.uint8)
    t = pr_thresholds(pm)
    c = claim_counts(pred, ref, dist, lo, seen, t)
    s = claim_scores(add_counts(None, c), t)
    b = s["bands"]
    assert b["0-10"] == {"map_free": 1, "false_free_share": 0.0, "free_recall": 1.0, "ref_free": 1, "ref_unobserved": 0}
    assert b["10-20"] == {"map_free": 0, "false_free_share": None, "free_recall": 0.0, "ref_free": 1, "ref_unobserved": 0}
    assert b["20-40"] == {"map_free": 2, "false_free_share": 0.5, "free_recall": 1.0, "ref_free": 1, "ref_unobserved": 1}
    assert b["40+"] == {"map_free": 1, "false_free_share": 1.0, "free_recall": None, "ref_free": 0, "ref_unobserved": 0}
    pr = s["free_pr"]
    k = pr["thresholds"].index(pm.thresholds()[0])  # the map's own threshold is on the curve
    assert pr["precision"][k] == 0.5 and pr["recall"][k] == pytest.approx(2 / 3)
    assert pr["precision"][-1] == 0.6 and pr["recall"][-1] == 1.0  # every seen cell called free
    assert precision_at_recall(pr, 1.0) == 0.6
    assert precision_at_recall(pr, 0.5) == 1.0  # thresholds in (-1.6, -1.5]: cells 0 and 3 only
    assert precision_at_recall(pr, None) is None
    s2 = claim_scores(add_counts(c, c), t)  # counts add over scenes
    assert s2["bands"]["20-40"]["false_free_share"] == 0.5 and s2["free_pr"]["precision"] == pr["precision"]



def test_a_classes_maps_own_threshold_is_on_its_free_pr_curve():
    # a classes map calls FREE l < 0: its curve holds t = 0, where precision and recall are the map's own
    from occnet.deploy.fusion import map_classes
    from occnet.deploy.map_scores import claim_counts, claim_scores, pr_thresholds, track_distance
    mg = GridSpec(x_min=0.0, x_max=30.0, y_min=0.0, y_max=10.0, res=10.0)
    dist = track_distance(mg, np.array([[5.0, 5.0]]))
    pm = MapParams(res=10.0)
    lo = np.array([[-0.3], [0.0], [-0.01]], np.float32)  # l = 0 is seen but not FREE
    seen = np.ones(lo.shape, np.uint8)
    pred = map_classes(lo, seen)
    ref = np.array([[FREE], [FREE], [OCCUPIED]], np.uint8)
    t = pr_thresholds(pm, "classes")
    assert 0.0 in t.tolist() and pm.thresholds()[0] not in t.tolist()
    pr = claim_scores(add_counts(None, claim_counts(pred, ref, dist, lo, seen, t)), t)["free_pr"]
    k = pr["thresholds"].index(0.0)
    assert pr["precision"][k] == 0.5 and pr["recall"][k] == 0.5  # cells 0 and 2 free, cell 0 right
    assert 0.0 not in pr_thresholds(pm).tolist()  # a probabilistic map's curve: its own thresholds instead

def _scores(miou, ff, rec, prec):
    return {"iou": {"free": 0.5, "occupied": 0.5}, "miou": miou, "false_free_share": ff, "occupied_recall": rec,
            "free_precision_at_gaussian_recall": prec, "cells": 10, "free_recall": 0.5,
            "bands": {"0-10": {"ref_free": 1000, "ref_unobserved": 0, "map_free": 900, "false_free_share": 0.1,
                               "free_recall": 0.9}}}


def test_the_report_scores_the_gated_map_against_each_bar(tmp_path):
    """bar_rows: false free <= the Gaussian's, occupied recall and precision >= it, mIoU > the best baseline's
    (ray trace here); the gated section reads maps-gated and names the val split's gate from gate_dir."""
    from occnet.eval.map_report import bar_rows, report_section
    base = {"delta": _scores(0.40, 0.30, 0.20, 0.60), "gaussian": _scores(0.45, 0.35, 0.50, 0.65),
            "raytrace": _scores(0.55, 0.40, 0.10, 0.70)}
    rows = bar_rows(_scores(0.55, 0.35, 0.49, 0.66), base)
    assert rows[2:6] == ["| false-free share <= | 0.350 | 0.350 (gaussian) | yes |",
                         "| occupied recall >= | 0.490 | 0.500 (gaussian) | **no** |",
                         "| map mIoU > | 0.550 | 0.550 (raytrace) | **no** |",
                         "| free precision at the Gaussian's recall >= | 0.660 | 0.650 (gaussian) | yes |"]
    assert bar_rows(_scores(0.6, 0.1, 0.9, 0.9), {"delta": base["delta"]}) == []  # no Gaussian map: no bar
    params = {"p_hit": 0.7, "p_miss": 0.4, "p_min": 0.12, "p_max": 0.97, "res": 0.2}
    # map_eval.json's scenes: scene name -> that scene's scores, which differ between the two runs
    ev = {"K": 3, "fusion": "probabilistic", "params": params, "scenes": {"s": {"net": {"miou": 0.5}}},
          "models": {"net": _scores(0.5, 0.5, 0.6, 0.5), **base}}
    gated = {**ev, "params": {**params, "visibility": "gated", "blocker": "hard", "blocker_p_occ": 0.5,
                              "gated_evidence": "free", "gated_free_thresh": 0.4},
             "scenes": {"s": {"net": {"miou": 0.6}}},
             "models": {"net": _scores(0.6, 0.2, 0.7, 0.8), "gaussian": base["gaussian"]}}
    for d, e in (("maps", ev), ("maps-gated", gated)):
        (tmp_path / "r" / d).mkdir(parents=True)
        (tmp_path / "r" / d / "map_eval.json").write_text(json.dumps(e))
    (tmp_path / "g" / "maps-val").mkdir(parents=True)
    gate = {"visibility": "gated", "blocker": "hard", "blocker_p_occ": 0.5, "gated_evidence": "free",
            "gated_free_thresh": 0.4}
    (tmp_path / "g" / "maps-val" / "gate.json").write_text(json.dumps(
        {"gate": gate, "scenes": ["v1", "v2"], "meets_bar": False, "chosen": {"shortfall": 0.0123}}))
    text = "\n".join(report_section(tmp_path / "r", tmp_path / "g"))
    ungated, gated_text = text.split("### The net's map with the visibility gate")
    assert "| false-free share <= | 0.500 | 0.350 (gaussian) | **no** |" in ungated
    assert ("blocker hard (p_occ > 0.5), gated evidence free, free below P = 0.4: the choice of the val split "
            "(v1, v2), which missed the val bar (shortfall 0.012)") in gated_text
    assert all(f"| {b} | {v} | 0.{w} (gaussian) | yes |" in gated_text for b, v, w in (
        ("false-free share <=", "0.200", "350"), ("occupied recall >=", "0.700", "500"),
        ("free precision at the Gaussian's recall >=", "0.800", "650")))
    assert "| map mIoU > | 0.600 | 0.550 (raytrace) | yes |" in gated_text
    assert "| net (gated): free, false share, recall | gaussian: free, false share, recall |" in gated_text
    (tmp_path / "g" / "maps-val" / "gate.json").write_text(json.dumps(  # met: its margin is named
        {"gate": gate, "scenes": ["v1"], "meets_bar": True, "chosen": {"shortfall": 0.0, "slack": 0.0766}}))
    assert "(v1), which met the val bar, by 0.077 on its tightest term" in "\n".join(
        report_section(tmp_path / "r", tmp_path / "g"))
    # a gate.json of other parameters, or not a gate.json: the gate is named by its parameters alone
    for other in (json.dumps({"gate": {**gate, "gated_free_thresh": 0.3}}), "[1, 2", "[]"):
        (tmp_path / "g" / "maps-val" / "gate.json").write_text(other)
        t = "\n".join(report_section(tmp_path / "r", tmp_path / "g"))
        assert "free below P = 0.4 (occnet/deploy/gate.py)." in t and "choice of the val split" not in t
    # maps of other scenes: the bars from the gated run's own baselines (its Gaussian map alone here)
    (tmp_path / "r" / "maps-gated" / "map_eval.json").write_text(json.dumps({**gated, "scenes": {"t": {}}}))
    t = "\n".join(report_section(tmp_path / "r", tmp_path / "g"))
    assert "| map mIoU > | 0.600 | 0.450 (gaussian) | yes |" in t.split("### The net's map with the visibility gate")[1]
    (tmp_path / "r" / "maps-gated" / "map_eval.json").unlink()  # the ungated maps alone: no gated section
    t = "\n".join(report_section(tmp_path / "r", tmp_path / "g"))
    assert "| false-free share <= | 0.500 |" in t and "### The net's map with" not in t
