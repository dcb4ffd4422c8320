"""labelgen.store_stats (label fractions per range band, coverage) and occnet.eval.real_report."""
from __future__ import annotations

import json

import numpy as np

import pytest

from labelgen.fake_store import make_fake_store
from labelgen.grid import DEFAULT_GRID, FREE, IGNORE, OCCUPIED, UNOBSERVED
from labelgen.store_stats import band_fractions, bands, coverage_rows
from labelgen.common.errors import StoreError
from labelgen.store import open_store


def test_band_rows_follow_cell_centres():
    got = {name: np.flatnonzero(rows) for name, rows in bands(DEFAULT_GRID)}
    # 0.4 m rows from x = 0: centres (r + 0.5) * 0.4, so row 74 (29.8 m) is the last below 30 m
    assert list(got) == ["0-30", "30-60", "60-86"]
    assert (got["0-30"][[0, -1]].tolist(), got["30-60"][[0, -1]].tolist(), got["60-86"][[0, -1]].tolist()) == \
        ([0, 74], [75, 149], [150, 214])


def test_band_fractions_exact():
    lab = np.full((2,) + DEFAULT_GRID.shape, IGNORE, np.uint8)
    lab[:, :75] = FREE
    lab[:, 75:150, :10] = OCCUPIED
    lab[:, 75:150, 10:] = UNOBSERVED
    lab[1, 150:] = FREE  # one of the two frames is free far out
    f = band_fractions(lab, DEFAULT_GRID)
    assert f["0-30"] == {"free": 1.0, "occupied": 0.0, "unobserved": 0.0, "ignore": 0.0}
    assert f["30-60"] == {"free": 0.0, "occupied": 0.2, "unobserved": 0.8, "ignore": 0.0}
    assert f["60-86"] == {"free": 0.5, "occupied": 0.0, "unobserved": 0.0, "ignore": 0.5}


def test_coverage_rows_percentiles_and_inside():
    def fr(free):
        return {"0-30": {"free": free, "occupied": 0.1, "unobserved": 1 - free - 0.1, "ignore": 0.0}}
    synth = {f"s{i}": fr(i / 10) for i in range(10)}  # free 0.0 .. 0.9
    rows = coverage_rows(synth, {"real": fr(0.5)})
    r = {x["class"]: x for x in rows}
    assert r["free"]["p_lo"] == pytest.approx(0.09) and r["free"]["p_hi"] == pytest.approx(0.81)
    assert r["free"]["inside"] and r["occupied"]["inside"]
    assert not coverage_rows(synth, {"real": fr(0.85)})[0]["inside"]


def test_verdict_states_both_questions_from_the_numbers():
    from occnet.eval.real_report import verdict

    def r(v):
        return {"miou": v}
    res = {"delta": {1: r(0.30), 3: r(0.33), 10: r(0.36)}, "gaussian": {1: r(0.31), 3: r(0.34), 10: r(0.35)},
           "raytrace": {1: r(0.10), 3: r(0.20), 10: r(0.25)}, "net": {1: r(0.32), 3: r(0.35), 10: r(0.30)}}
    lines = verdict(res, [1, 3, 10])
    assert lines[0] == "- K = 3: net 0.350 vs best baseline gaussian 0.340: **yes** (+0.010)."
    assert lines[1] == "- K = 10, where the best baseline (delta) peaks: net 0.300 vs best baseline delta 0.360: **no** (-0.060)."
    assert verdict({"delta": res["delta"]}, [1, 3, 10]) == ["Not answerable: baseline or net results are missing."]


def test_real_report_from_measured_results(tmp_path):
    from occnet.eval.evaluate import evaluate_baseline
    from occnet.eval.real_report import keyframe_period_s, write_real_report
    store = make_fake_store(tmp_path / "s.zarr", n_frames=40, frames=(1, 3))
    res = tmp_path / "res"
    got = {k: evaluate_baseline(store, "raytrace", k, res)["miou"] for k in (1, 3)}
    assert keyframe_period_s(store) == pytest.approx(0.075)  # the fake store's sweeps are 75 ms apart
    text = write_real_report(res, store, [1, 3]).read_text()
    assert f"| Ray trace | {got[1]:.3f} | {got[3]:.3f} |" in text
    assert "K=3 (0.2 s)" in text and "Not answerable" in text
    assert "**Ray trace, K=1 (0.1 s)**" in text and "| true \\ predicted | free | occupied | unobserved | cells |" in text
    assert "| Delta ISM | - | - |" in text  # a missing result is shown as missing, never filled in
    assert "Map mIoU by sensor model" not in text  # no `occ map --store` ran: no map section
    assert "## Times" not in text  # no stage ran through make real
    (res / "timings.jsonl").write_text(json.dumps({"stage": "train-keyframes-k1", "seconds": 30.0, "start": 0.0, "end": 30.0})
                                       + "\n" + json.dumps({"stage": "train-keyframes-k3", "seconds": 20.0, "start": 5.0, "end": 25.0}) + "\n")
    (res / "maps").mkdir()
    (res / "maps" / "map_eval.json").write_text(json.dumps({
        "K": 3, "scenes": ["fake"], "params": {"p_hit": 0.7, "p_miss": 0.4, "p_min": 0.12, "p_max": 0.97, "res": 0.2},
        "models": {"net": {"iou": {"free": 0.5, "occupied": 0.25}, "miou": 0.375, "cells": 123}}}))
    with pytest.raises(StoreError, match="REPORT.md: already exists; pass --overwrite"):
        write_real_report(res, store, [1, 3])
    text = write_real_report(res, store, [1, 3], overwrite=True).read_text()
    assert "## Map mIoU by sensor model" in text and "| net | 0.500 | 0.250 | **0.375** | — | — | — | 123 |" in text
    assert "| train-keyframes-k3 | 20.0 | 0.3 |" in text and "counted once) | 30.0 | 0.5 |" in text
    g = open_store(store)
    assert g["labels"].shape[0] == 40


def test_radar_stats_exact_on_a_hand_made_frame(tmp_path):
    import zarr
    from labelgen.store_stats import radar_stats
    grid = DEFAULT_GRID
    lab = np.full((1,) + grid.shape, FREE, np.uint8)
    lab[0, 100:102, :] = OCCUPIED  # a wall 40 m ahead, 2 rows x 50 columns
    lab[0, 102:, :] = UNOBSERVED
    # target sweep (age 0): 2 clusters on the wall, 1 in free space, 1 outside the grid;
    # previous sweep (age 1): one 0.3 m from the first wall cluster, one far from everything
    xy = np.array([[40.1, 0.1], [40.3, 5.0], [10.0, -3.0], [120.0, 0.0], [40.4, 0.1], [70.0, 8.0]], np.float32)
    age = np.array([0, 0, 0, 0, 1, 1], np.uint8)
    rcs = np.array([10.0, 0.0, -5.0, 3.0, 8.0, 1.0], np.float32)
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    for name, a in (("labels", lab), ("points/offsets", np.array([0, 6], np.int64)), ("points/xy", xy),
                    ("points/age", age), ("points/rcs", rcs)):
        g.create_array(name, data=a)
    s = radar_stats(g, grid)
    assert s["frames"] == 1 and s["points"] == 3
    assert s["in_class"] == {"free": pytest.approx(1 / 3), "occupied": pytest.approx(2 / 3), "unobserved": 0.0, "ignore": 0.0}
    assert s["per_cell"]["free"] == pytest.approx(1 / (100 * 50)) and s["per_cell"]["occupied"] == pytest.approx(2 / 100)
    assert s["occ_hit"] == pytest.approx(2 / 100)
    assert s["persist"] == pytest.approx(1 / 3) and s["nn_median_m"] == pytest.approx(0.3, abs=1e-5)
    assert s["rcs_mean"] == pytest.approx(5 / 3)  # the age-0 clusters inside the grid


def test_band_table_every_method_every_k_exact():
    from occnet.eval.real_report import band_table

    def r(*bands):
        return {"miou": 0.0, "per_range": {b: {"miou": v} for b, v in zip(("0-30", "30-60", "60-86"), bands)}}
    res = {"delta": {1: r(0.30, 0.30, 0.29), 3: r(0.35, 0.31, 0.289)},
           "gaussian": {1: r(0.39, 0.32, 0.27), 3: r(0.388, 0.317, 0.269)},
           "raytrace": {1: r(0.10, 0.10, 0.10)},
           "net": {1: r(0.49, 0.39, 0.29), 3: r(0.491, 0.386, 0.239)}}
    t = band_table(res, [1, 3])
    assert t[0] == "| band (m) | method | K=1 | K=3 |"
    assert "| 0-30 | Ray trace | 0.100 | - |" in t            # a missing result stays missing
    assert "| 60-86 | Occupancy net | **0.290** | 0.239 |" in t  # best of the band and K in bold
    assert "| 60-86 | Delta ISM | **0.290** | **0.289** |" in t  # a tie is bold for each holder
    assert "| 60-86 | net >= every baseline | yes (+0.000) | no (-0.050) |" in t
    assert "| 0-30 | net >= every baseline | yes (+0.100) | yes (+0.103) |" in t
    assert len(t) == 2 + 3 * 5
    assert band_table({"net": {1: {"miou": 0.1}}}, [1]) == ["No result file holds per-range scores."]


def test_real_report_shows_per_band_results(tmp_path):
    from occnet.eval.evaluate import evaluate_baseline
    from occnet.eval.real_report import write_real_report
    store = make_fake_store(tmp_path / "s.zarr", n_frames=40, frames=(1, 3))
    res = tmp_path / "res"
    got = {k: evaluate_baseline(store, "raytrace", k, res) for k in (1, 3)}
    text = write_real_report(res, store, [1, 3]).read_text()
    assert "## mIoU per range band on the real scene" in text
    for band, v in got[1]["per_range"].items():
        assert f"| {band} | Ray trace | **{v['miou']:.3f}** | **{got[3]['per_range'][band]['miou']:.3f}** |" in text
