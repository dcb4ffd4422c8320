"""The visibility gate's operating point (occnet/deploy/gate.py): the choice rule by hand, gate.json read back."""
from __future__ import annotations

import json

import pytest

from labelgen.common.errors import DataError
from occnet.deploy.gate import (FREE_THRESH_GRID, GATE_CANDIDATES, PRECISION, bar_scores, load_gate_params, meets_bar,
                                select_operating_point, shortfall, slacks, worst_shortfall, worst_slack)

GAUSS = {"false_free_share": 0.20, "occupied_recall": 0.40, "miou": 0.30}


def row(ff, rec, miou):
    return {"false_free_share": ff, "occupied_recall": rec, "miou": miou}


def test_the_largest_margin_among_the_points_that_meet_the_gaussian_bar():
    rows = [row(0.10, 0.50, 0.40), row(0.15, 0.45, 0.45), row(0.30, 0.90, 0.60), row(0.20, 0.40, 0.44)]
    # rows 0, 1, 3 meet it (row 3 exactly: "at or below", "at or above"); row 2 has the best mIoU but too much false free
    assert [shortfall(r, GAUSS) for r in rows] == [0.0, 0.0, pytest.approx(0.10), 0.0]
    # margins (false free, occupied recall, mIoU): row 0 0.10 on every term, row 1 0.05 on two, row 3 none
    assert slacks(rows[0], GAUSS) == pytest.approx([0.10, 0.10, 0.10])
    assert slacks(rows[1], GAUSS) == pytest.approx([0.05, 0.05, 0.15])
    assert [worst_slack(r, GAUSS) for r in rows] == pytest.approx([0.10, 0.05, -0.10, 0.0])
    assert select_operating_point(rows, GAUSS) == 0  # row 1's better mIoU sits 0.05 from the false-free bar
    assert select_operating_point(rows[1:], GAUSS) == 0  # 0.05 inside the bar beats row 3 on its edge


def test_equal_margins_fall_to_the_best_miou():
    rows = [row(0.10, 0.50, 0.40), row(0.10, 0.50, 0.55), row(0.10, 0.55, 0.50)]
    assert [worst_slack(r, GAUSS) for r in rows] == pytest.approx([0.10, 0.10, 0.10])
    assert select_operating_point(rows, GAUSS) == 1


def test_none_meets_the_bar_the_nearest_wins_then_the_miou():
    rows = [row(0.30, 0.90, 0.60), row(0.25, 0.38, 0.30), row(0.21, 0.35, 0.50), row(0.5, 0.5, None)]
    # shortfalls 0.10, 0.05 + 0.02, 0.01 + 0.05, 0.30 + 0.30: row 2 is nearest, then row 1
    assert [shortfall(r, GAUSS) for r in rows] == pytest.approx([0.10, 0.07, 0.06, 0.60])
    assert select_operating_point(rows, GAUSS) == 2
    assert select_operating_point(rows[:2], GAUSS) == 1
    # a map with no free cell claims no false free space but misses the mIoU bar (a None miou is the worst)
    assert shortfall(row(None, 0.5, 0.1), GAUSS) == pytest.approx(0.2)
    assert shortfall(row(None, 0.5, 0.35), GAUSS) == 0.0
    assert select_operating_point([row(0.5, 0.5, 0.2), row(None, 0.5, 0.1), row(None, 0.5, None)], GAUSS) == 1
    with pytest.raises(ValueError):
        select_operating_point([], GAUSS)


def test_equal_shortfalls_short_of_the_bar_fall_to_the_margin_then_the_miou():
    # each 0.05 short: row 0 all on false free, rows 1 and 2 0.02 of it and 0.03 of occupied recall (the same
    # sum to 1e-12, not to the last bit); rows 1 and 2 are nearer the bar on their worst term, row 2 has the mIoU
    rows = [row(0.25, 0.40, 0.30), row(0.22, 0.37, 0.30), row(0.22, 0.37, 0.40)]
    assert [shortfall(r, GAUSS) for r in rows] == pytest.approx([0.05, 0.05, 0.05])
    assert [worst_slack(r, GAUSS) for r in rows] == pytest.approx([-0.05, -0.03, -0.03])
    assert select_operating_point(rows, GAUSS) == 2
    assert select_operating_point(rows[:2], GAUSS) == 1
    assert select_operating_point([rows[1], rows[1]], GAUSS) == 0  # a full tie: the first in the table


def test_a_scenes_margin_outweighs_a_wider_pooled_one():
    g = GAUSS | {"scenes": [row(0.20, 0.40, 0.30), row(0.20, 0.40, 0.30)]}
    # both meet the bar everywhere; row 0 is 0.15 inside it pooled but 0.02 in its first scene, row 1 0.08 everywhere
    rows = [row(0.05, 0.55, 0.45) | {"scenes": [row(0.18, 0.55, 0.45), row(0.05, 0.55, 0.45)]},
            row(0.12, 0.50, 0.40) | {"scenes": [row(0.12, 0.50, 0.40), row(0.12, 0.50, 0.40)]}]
    assert [worst_shortfall(r, g) for r in rows] == [0.0, 0.0]
    assert [worst_slack(r, g) for r in rows] == pytest.approx([0.02, 0.08])
    assert select_operating_point(rows, g) == 1
    assert select_operating_point(rows, GAUSS) == 0  # pooled alone, row 0's margin is the wider


def test_the_precision_term_is_pooled_only():
    g = GAUSS | {PRECISION: 0.70, "scenes": [GAUSS | {PRECISION: 0.70}]}
    # the scene's own precision (0.10) is not read, even where the bar's scene carries one
    r = row(0.10, 0.50, 0.40) | {PRECISION: 0.75, "scenes": [row(0.10, 0.50, 0.40) | {PRECISION: 0.10}]}
    assert worst_shortfall(r, g) == 0.0 and worst_slack(r, g) == pytest.approx(0.05)
    # a pooled row without a precision reaches no precision: 0, as a curve that never reaches the recall
    assert shortfall(row(0.10, 0.50, 0.40), g) == pytest.approx(0.70)
    assert shortfall(row(0.10, 0.50, 0.40), g, precision=False) == 0.0
    assert meets_bar({"shortfall": 1e-17}) and not meets_bar({"shortfall": 1e-9})


def test_every_blocker_rule_is_swept():
    assert len(set(GATE_CANDIDATES)) == len(GATE_CANDIDATES) == 14
    assert {b for b, _, _ in GATE_CANDIDATES} == {"hard", "soft", "return", "max", "persistent"}
    assert ("persistent", 1.0, "free") in GATE_CANDIDATES and ("max", 1.0, "free") in GATE_CANDIDATES
    assert len(FREE_THRESH_GRID) == len(set(FREE_THRESH_GRID)) and max(FREE_THRESH_GRID) == 0.5


def test_the_bar_holds_in_every_val_scene_not_only_pooled():
    g = GAUSS | {"scenes": [row(0.10, 0.40, 0.3), row(0.30, 0.40, 0.3)]}
    # pooled both rows meet the bar; row 0 misses it in the first scene by 0.05 of false free, row 1 nowhere
    rows = [row(0.15, 0.5, 0.50) | {"scenes": [row(0.15, 0.5, 0.5), row(0.15, 0.5, 0.5)]},
            row(0.18, 0.5, 0.45) | {"scenes": [row(0.08, 0.5, 0.4), row(0.28, 0.5, 0.5)]}]
    assert worst_shortfall(rows[0], g) == pytest.approx(0.05) and worst_shortfall(rows[1], g) == 0.0
    assert select_operating_point(rows, g) == 1
    assert select_operating_point(rows, GAUSS) == 0  # without per-scene scores: the pooled bar alone
    # the margin is the worst scene's too: row 1 is 0.02 inside the bar in its first scene and pooled
    assert worst_slack(rows[1], g) == pytest.approx(0.02) and worst_slack(rows[0], GAUSS) == pytest.approx(0.05)


def test_free_precision_below_the_gaussians_at_its_recall_is_a_shortfall_too():
    g = GAUSS | {"free_precision_at_gaussian_recall": 0.70}
    p = "free_precision_at_gaussian_recall"
    rows = [row(0.10, 0.50, 0.60) | {p: 0.65}, row(0.10, 0.50, 0.40) | {p: 0.72}, row(0.10, 0.50, 0.70) | {p: None}]
    # row 0 falls 0.05 short of the precision, row 1 meets it, row 2's curve never reaches the Gaussian's recall
    assert [shortfall(r, g) for r in rows] == [pytest.approx(0.05), 0.0, pytest.approx(0.70)]
    assert select_operating_point(rows, g) == 1
    assert select_operating_point(rows, GAUSS) == 2  # a bar without the precision: equal margins, the best mIoU


def test_the_miou_bar_is_the_best_baselines_pooled_and_in_each_scene():
    """Issue #32's done-when asks a map mIoU above every baseline's: the bar's mIoU is the best of Delta,
    Gaussian and ray trace, scene by scene too; its false free and occupied recall stay the Gaussian's."""
    gauss = GAUSS | {"scenes": [row(0.10, 0.40, 0.30), row(0.30, 0.40, 0.30)]}
    base = {"delta": row(0.5, 0.1, 0.25) | {"scenes": [row(0.5, 0.1, 0.35), row(0.5, 0.1, 0.20)]},
            "gaussian": gauss,
            "raytrace": row(0.6, 0.1, 0.33) | {"scenes": [row(0.6, 0.1, 0.20), row(0.6, 0.1, 0.40)]}}
    bar = bar_scores(gauss, base)
    assert (bar["miou"], bar["miou_of"]) == (0.33, "raytrace")
    assert [(s["miou"], s["miou_of"]) for s in bar["scenes"]] == [(0.35, "delta"), (0.40, "raytrace")]
    assert (bar["false_free_share"], bar["occupied_recall"]) == (0.20, 0.40)
    assert [s["false_free_share"] for s in bar["scenes"]] == [0.10, 0.30]
    # a map at the Gaussian's mIoU 0.32 in each scene meets the Gaussian's bar but not ray trace's
    r = row(0.15, 0.5, 0.32) | {"scenes": [row(0.05, 0.5, 0.32), row(0.25, 0.5, 0.32)]}
    assert worst_shortfall(r, gauss) == 0.0
    assert shortfall(r, bar) == pytest.approx(0.01) and worst_shortfall(r, bar) == pytest.approx(0.08)


def test_gate_json_read_back_and_bad_files_in_one_line(tmp_path):
    gate = {"visibility": "gated", "blocker": "hard", "blocker_p_occ": 0.9, "gated_evidence": "all",
            "gated_free_thresh": 0.3}
    (tmp_path / "gate.json").write_text(json.dumps({"gate": gate, "rows": []}))
    assert load_gate_params(tmp_path) == gate == load_gate_params(tmp_path / "gate.json")
    bad = {"garbled": "{not json", "no gate": json.dumps({"rows": []}),
           "a blocker": json.dumps({"gate": gate | {"blocker": "fuzzy"}}),
           "a threshold": json.dumps({"gate": gate | {"gated_free_thresh": 0.9}})}
    for what, text in bad.items():
        f = tmp_path / f"{what}.json"
        f.write_text(text)
        with pytest.raises(DataError, match="not a gate.json") as e:
            load_gate_params(f)
        assert "\n" not in str(e.value) and str(f) in str(e.value), what
    with pytest.raises(DataError, match="no such file"):
        load_gate_params(tmp_path / "missing.json")
