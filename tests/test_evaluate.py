"""Scoring against a hand-computed confusion matrix, result files, error messages, the frames sweep
and the report, end to end on tiny fake stores."""
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from rich.console import Console

from labelgen.fake_store import make_fake_store

from labelgen.grid import FREE, IGNORE, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.nuscenes_io import DataError
from occnet.eval import evaluate
from occnet.learn import metrics
from occnet.eval.report import write_report

F, O, U, X = FREE, OCCUPIED, UNOBSERVED, IGNORE
# 4 rows of 21.5 m (cell centres x = 10.75, 32.25, 53.75, 75.25 m) x 2 columns
G4 = GridSpec(x_min=0.0, x_max=86.0, y_min=-21.5, y_max=21.5, res=21.5)


@pytest.fixture(scope="module")
def store(fake_store):
    # 40 frames, scenes of 8: 3 train, 1 val, 1 test scene
    return fake_store("store.zarr", n_frames=40, chunk=16, seed=1)


def test_score_matches_hand_computed_confusion():
    labels = np.array([[[F, F], [O, U], [U, X], [F, O]],
                       [[O, X], [F, F], [U, U], [X, X]]], np.uint8)
    pred = np.array([[[F, O], [O, U], [F, O], [U, O]],
                     [[U, F], [F, O], [U, F], [O, O]]], np.uint8)
    s = evaluate.score(pred, labels, np.array([0, 3], np.uint8), ["A", "B", "C", "D"], G4)
    # rows true (free, occupied, unobserved), columns predicted; the 5 ignore cells are not counted
    want = np.array([[2, 2, 1],
                     [0, 2, 1],
                     [2, 0, 2]])
    np.testing.assert_array_equal(s["metrics"]["confusion"], want)
    # IoU = TP / (row + column - TP): free 2/(5+4-2), occupied 2/(3+4-2), unobserved 2/(4+4-2)
    assert s["metrics"]["iou"] == pytest.approx({"free": 2 / 7, "occupied": 2 / 5, "unobserved": 2 / 6})
    assert s["metrics"]["miou"] == pytest.approx((2 / 7 + 2 / 5 + 2 / 6) / 3)
    # frame 0 is channel A, frame 1 channel D
    np.testing.assert_array_equal(s["per_channel"]["A"]["confusion"], [[1, 1, 1], [0, 2, 0], [1, 0, 1]])
    np.testing.assert_array_equal(s["per_channel"]["D"]["confusion"], [[1, 1, 0], [0, 0, 1], [1, 0, 1]])
    assert s["per_channel"]["A"]["frames"] == 1 and set(s["per_channel"]) == {"A", "D"}
    # bands by cell-centre x: row 0 | rows 1, 2 | row 3
    assert list(s["per_range"]) == ["0-30", "30-60", "60-86"]
    np.testing.assert_array_equal(s["per_range"]["0-30"]["confusion"], [[1, 1, 0], [0, 0, 1], [0, 0, 0]])
    np.testing.assert_array_equal(s["per_range"]["60-86"]["confusion"], [[0, 0, 1], [0, 1, 0], [0, 0, 0]])
    total = sum(np.array(v["confusion"]) for v in s["per_range"].values())
    np.testing.assert_array_equal(total, want)



def test_range_bands_cover_a_grid_reaching_behind_the_sensor():
    # rows behind the sensor (x < 0) form a band of their own, so the totals still count every cell
    g = GridSpec(x_min=-4.0, x_max=40.0, y_min=-2.0, y_max=2.0, res=0.4)
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 3, (2,) + g.shape).astype(np.uint8)
    pred = rng.integers(0, 3, (2,) + g.shape).astype(np.uint8)
    s = evaluate.score(pred, labels, np.zeros(2, np.uint8), ["A"], g)
    assert list(s["per_range"]) == ["-4-0", "0-30", "30-40"] and s["per_range"]["-4-0"]["rows"] == [0, 10]
    np.testing.assert_array_equal(s["metrics"]["confusion"], metrics.confusion(pred, labels))


def test_a_net_is_not_scored_on_scenes_it_trained_on_nor_on_windows_of_another_span(tmp_path):
    from labelgen.common.errors import ConfigError
    from occnet.eval.evaluate import check_net_on_store
    store = make_fake_store(tmp_path / "s.zarr", n_frames=48, frames=(20,))  # 13.3 Hz frames
    g = zarr.open_group(str(store), mode="r+")
    g.attrs.update({"dataroot": str(tmp_path / "root"), "version": "v1.0-x"})
    test = g.attrs["split"]["test"]
    net = {"frames": 20, "store": str(tmp_path / "gone.zarr"),
           "store_identity": {"dataroot": str(tmp_path / "root"), "version": "v1.0-x", "build": {"sweeps": "all"},
                              "split": {"train": ["scene-x"] + test[:1], "val": [], "test": []}}}
    with pytest.raises(DataError, match=rf"ck.pt: the net was trained on {test[0]} of .*root \(its train split\), "
                                        r"which .*s.zarr's test split holds"):
        check_net_on_store(net, "ck.pt", store, g)
    other_root = {**net, "store_identity": {**net["store_identity"], "dataroot": str(tmp_path / "other")}}
    w = check_net_on_store(other_root, "ck.pt", store, g)  # names alone collide across worlds: scored
    assert w["train_window_s"] == pytest.approx(20 / 13) and w["input_window_s"] == pytest.approx(20 * 0.075)
    keyframe_net = {**other_root, "store_identity": {**other_root["store_identity"], "build": {"sweeps": "keyframes"}}}
    with pytest.raises(ConfigError, match=r"K=20 sweeps \(all\) of .*s.zarr span 1.50 s but the net was trained on "
                                          r"10.00 s windows .*--allow-window-mismatch"):
        check_net_on_store(keyframe_net, "ck.pt", store, g)
    assert check_net_on_store(keyframe_net, "ck.pt", store, g, allow_window_mismatch=True) is None

def test_ignore_cells_never_counted():
    labels = np.full((3,) + G4.shape, X, np.uint8)
    labels[0, 0, 0] = O
    for pred_value in (F, O, U):
        s = evaluate.score(np.full(labels.shape, pred_value, np.uint8), labels, np.zeros(3, np.uint8), ["A"], G4)
        assert np.array(s["metrics"]["confusion"]).sum() == 1


def test_evaluate_baselines_end_to_end(store, tmp_path):
    res_dir = tmp_path / "results"
    for name in evaluate.BASELINES:
        r = evaluate.evaluate_baseline(store, name, 20, res_dir, sigma_grid=((0.5, 1.5),))
        path = res_dir / f"{name}_k20.json"
        on_disk = json.loads(path.read_text())
        assert on_disk == r
        for key in ("name", "method", "K", "split", "n_frames", "store", "params", "metrics", "per_channel",
                    "per_range", "timing", "created"):
            assert key in on_disk, key
        assert on_disk["K"] == 20 and on_disk["n_frames"] == 8 and on_disk["store"]["schema_version"] == 2
        assert on_disk["store"]["grid"] == zarr.open_group(str(store), mode="r").attrs["grid"]
        cm = np.array(on_disk["metrics"]["confusion"])
        assert on_disk["metrics"]["miou"] == pytest.approx(metrics.miou(cm))  # recomputable from the file
        assert cm.sum() == sum(np.array(v["confusion"]).sum() for v in on_disk["per_range"].values())
        assert set(on_disk["per_range"]) == {"0-30", "30-60", "60-86"}
        assert not list(res_dir.glob("*.tmp*"))
    d = json.loads((res_dir / "delta_k20.json").read_text())
    p = d["params"]
    assert p["l_occ"] > 0 > p["l_free"] and p["tau_free"] <= 0 <= p["tau_occ"]
    assert p["t_free"] <= 0.5 <= p["t_occ"] and d["search"]["val_frames"] == 8 and d["search"]["table"]
    g = json.loads((res_dir / "gaussian_k20.json").read_text())
    assert g["params"]["sigma_r"] == 0.5 and g["params"]["sigma_theta_deg"] == 1.5
    # the ISMs must beat trivially predicting one class on this easy store: delta 0.68, gaussian 0.58 here,
    # the same on 1 and 2 numba threads (no torch, no float reduction across threads); 0.4 leaves room
    assert d["metrics"]["miou"] > 0.4 and g["metrics"]["miou"] > 0.4
    # overwrite guard, then overwrite
    with pytest.raises(DataError, match="delta_k20.json.*overwrite"):
        evaluate.evaluate_baseline(store, "delta", 20, res_dir)
    evaluate.evaluate_baseline(store, "raytrace", 20, res_dir, overwrite=True)


def test_baseline_is_deterministic(store, tmp_path):
    a = evaluate.evaluate_baseline(store, "delta", 1, tmp_path / "a")
    b = evaluate.evaluate_baseline(store, "delta", 1, tmp_path / "b")
    assert a["metrics"] == b["metrics"] and a["params"] == b["params"]


def test_data_errors(store, tmp_path):
    with pytest.raises(DataError, match=r"no inputs/k5 .*\[1, 20\]"):
        evaluate.evaluate_baseline(store, "raytrace", 5, tmp_path)
    with pytest.raises(DataError, match="no such store; run occ build-dataset first"):
        evaluate.evaluate_baseline(tmp_path / "nope.zarr", "raytrace", 20, tmp_path)
    with pytest.raises(DataError, match="unknown"):
        evaluate.evaluate_baseline(store, "beam", 20, tmp_path)
    inc = make_fake_store(tmp_path / "inc.zarr", n_frames=16, complete=False)
    with pytest.raises(DataError, match="unfinished"):
        evaluate.evaluate_baseline(inc, "raytrace", 20, tmp_path)
    with pytest.raises(DataError, match="checkpoint not found"):
        evaluate.evaluate_checkpoint(store, tmp_path / "missing.pt", tmp_path)
    with pytest.raises(DataError, match="frames sweep: no K"):
        evaluate.frames_sweep(store, [], None, tmp_path)
    with pytest.raises(DataError, match=r"K \[7\]"):
        evaluate.frames_sweep(store, [1, 7], None, tmp_path)


def test_report_with_baselines_only(store, tmp_path):
    res_dir = tmp_path / "results"
    sw = evaluate.frames_sweep(store, [1, 20], None, res_dir)
    assert set(sw["raytrace"]) == {"1", "20"} and sw["net"] == {} and sw["ism"]["K"] == 20
    assert (res_dir / "frames_curve.png").stat().st_size > 0 and (res_dir / "frames_sweep.json").exists()
    assert {p.name for p in res_dir.glob("*_k*.json")} == {"raytrace_k1.json", "raytrace_k20.json",
                                                           "delta_k20.json", "gaussian_k20.json"}
    evaluate.frames_sweep(store, [1, 20], None, res_dir)  # the second call reuses the result files
    # scripts/timed.py lines; a rerun stage counts once (the last), a cut-off line is skipped
    (res_dir / "timings.jsonl").write_text(json.dumps({"stage": "build-dataset", "seconds": 99.0}) + "\n"
                                           + json.dumps({"stage": "build-dataset", "seconds": 12.5}) + "\n"
                                           + json.dumps({"stage": "train-k20", "seconds": 60.0}) + "\n" + '{"stage": "ev')
    out = write_report(res_dir, store=store)
    text = out.read_text()
    assert out == res_dir / "REPORT.md"
    for s in ("| Delta ISM | 20 |", "| Gaussian ISM | 20 |", "| Ray trace | 20 |", "0.439", "0.349",
              "| Occupancy net | — | not evaluated", "Missing: Occupancy net", "frames_curve.png", "panels.png",
              "Per radar channel", "Per range band", "| test |", "| build-dataset | 12.5 | 0.2 |",
              "| **total** | 72.5 | 1.2 |", "real nuScenes"):
        assert s in text, s
    assert (res_dir / "panels.png").stat().st_size > 0
    # the report finds the store from the result files, and renders without one too
    assert "panels.png" in write_report(res_dir, overwrite=True).read_text()
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "delta_k20.json").write_text((res_dir / "delta_k20.json").read_text().replace(str(Path(store).resolve()), "/gone"))
    text = write_report(bare).read_text()
    assert "No store available" in text and "| Ray trace | — | not evaluated" in text


def test_wall_time_counts_stages_run_side_by_side_once(tmp_path):
    from occnet.eval.timings import read_timings, times_section, wall_seconds
    line = lambda stage, a, b: json.dumps({"stage": stage, "seconds": b - a, "start": a, "end": b}) + "\n"
    # synth 0-10, two trainings side by side 10-40 and 12-50, eval 50-55 after a 5 s gap: covered 10 + 40 + 5
    (tmp_path / "timings.jsonl").write_text(line("synth", 100.0, 110.0) + line("train-k1", 110.0, 140.0)
                                            + line("train-k5", 112.0, 150.0) + line("eval", 155.0, 160.0))
    assert wall_seconds(tmp_path) == 55.0 and sum(s for _, s in read_timings(tmp_path)) == 83.0
    text = "\n".join(times_section(tmp_path))
    assert "| sum of the stages | 83.0 | 1.4 |" in text and "counted once) | 55.0 | 0.9 |" in text
    # one line without an interval (an older scripts/timed.py): the plain sum, as before
    with open(tmp_path / "timings.jsonl", "a") as f:
        f.write(json.dumps({"stage": "render", "seconds": 2.0}) + "\n")
    assert wall_seconds(tmp_path) is None and "| **total** | 85.0 | 1.4 |" in "\n".join(times_section(tmp_path))


def test_checkpoint_evaluation_and_report(store, tmp_path):
    from helpers import run_training
    run = tmp_path / "runs" / "k20"
    run_training(store, frames=20, out=run, epochs=1, batch_size=8, width=4, depth=2, device="cpu",
          console=Console(file=io.StringIO()))
    res_dir = tmp_path / "results"
    r = evaluate.evaluate_checkpoint(store, run / "best.pt", res_dir, device="cpu")
    on_disk = json.loads((res_dir / "net_k20.json").read_text())
    assert on_disk == r and r["K"] == 20 and len(r["checkpoint"]["sha256"]) == 64
    assert r["checkpoint"]["sha256"] == evaluate.sha256_file(run / "best.pt")
    with pytest.raises(DataError, match="net_k20.json.*overwrite"):
        evaluate.evaluate_checkpoint(store, run / "best.pt", res_dir, device="cpu")
    # a store with another grid is refused
    other = make_fake_store(tmp_path / "other.zarr", n_frames=16,
                            grid=GridSpec(x_min=0.0, x_max=43.2, y_min=-10.0, y_max=10.0, res=0.4))
    with pytest.raises(DataError, match="grid"):
        evaluate.evaluate_checkpoint(other, run / "best.pt", tmp_path / "o", device="cpu")
    evaluate.evaluate_baseline(store, "delta", 20, res_dir)
    sw = evaluate.frames_sweep(store, [20], {20: run / "best.pt"}, res_dir)
    assert sw["net"] and sw["reference"]["method"] == "net"
    text = write_report(res_dir, store=store, runs=tmp_path / "runs", overwrite=True).read_text()
    assert "| Occupancy net | 20 |" in text and "training.png" in text and "Missing:" not in text
    assert (res_dir / "training.png").exists()


def test_ordering_checks_report_each_paper_finding():
    from occnet.eval.report import ordering_checks

    def r(method, k, miou):
        return {method: {k: {"method": method, "K": k, "metrics": {"miou": miou}}}}
    res = {**r("delta", 20, 0.47), **r("raytrace", 20, 0.40)}
    res["raytrace"][1] = {"method": "raytrace", "K": 1, "metrics": {"miou": 0.33}}
    res["net"] = {20: {"method": "net", "K": 20, "metrics": {"miou": 0.57}},
                  1: {"method": "net", "K": 1, "metrics": {"miou": 0.45}}}
    got = {claim: ok for claim, ok, _ in ordering_checks(res)}
    assert got == {"occupancy net beats ray tracing on the same input": True,
                   "ray tracing beats the best classic ISM": False,
                   "the net with K=1 beats ray tracing with K=1": True,
                   "the net with K=1 beats ray tracing with any K": True}
    assert all(ok is None for _, ok, _ in ordering_checks({}))


def test_ism_params_from_earlier_results(store, tmp_path):
    tuned = evaluate.evaluate_baseline(store, "delta", 20, tmp_path / "a")
    reused = evaluate.evaluate_baseline(store, "delta", 20, tmp_path / "b", ism_params=tmp_path / "a")
    keys = ("l_occ", "l_free", "tau_occ", "tau_free")
    assert {k: reused["params"][k] for k in keys} == {k: tuned["params"][k] for k in keys}
    assert reused["metrics"] == tuned["metrics"] and reused["search"]["params_from"] == str(tmp_path / "a")
    # parameters no search on this store would choose are applied as given, not searched again
    off = json.loads((tmp_path / "a" / "delta_k20.json").read_text())
    off["params"].update(tau_occ=50.0, tau_free=-50.0)  # log-odds no cell reaches: everything unobserved
    (tmp_path / "off").mkdir()
    (tmp_path / "off" / "delta_k20.json").write_text(json.dumps(off))
    given = evaluate.evaluate_baseline(store, "delta", 20, tmp_path / "d", ism_params=tmp_path / "off")
    assert given["params"]["tau_occ"] == 50.0 and given["params"]["tau_free"] == -50.0
    cm = np.array(given["metrics"]["confusion"])
    assert cm[:, 0].sum() == cm[:, 1].sum() == 0 and given["metrics"]["miou"] != tuned["metrics"]["miou"]
    with pytest.raises(DataError, match="no such result file"):
        evaluate.evaluate_baseline(store, "gaussian", 20, tmp_path / "c", ism_params=tmp_path / "a")


def test_report_draws_panels_from_results_without_evaluating(store, tmp_path, monkeypatch):
    import subprocess
    from occnet.learn.data import decode_codes
    res_dir = tmp_path / "results"
    evaluate.evaluate_baseline(store, "delta", 20, res_dir)
    r = json.loads((res_dir / "delta_k20.json").read_text())
    frames, pred = r["panels"]["frames"], decode_codes(r["panels"]["pred"])
    g = zarr.open_group(str(store), mode="r")
    test_idx = evaluate.split_indices(g, "test")
    assert frames and set(frames) <= set(test_idx.tolist()) and pred.shape == (len(frames), 215, 50)
    p = evaluate.load_ism_params(res_dir, "delta", 20)
    assert np.array_equal(pred, evaluate.ism_predict(g, np.array(frames), GridSpec.from_dict(g.attrs["grid"]), 20, p))

    def no_evaluation(*a, **k):
        raise AssertionError("the report evaluated")
    monkeypatch.setattr(evaluate, "ism_predict", no_evaluation)
    monkeypatch.setattr(evaluate.baselines, "ism_evidence", no_evaluation)
    text = write_report(res_dir, store=store, overwrite=True).read_text()
    assert "![panels](panels.png)" in text and (res_dir / "panels.png").stat().st_size > 0
    # report and figures do not import evaluate: no circle
    code = "import sys, occnet.eval.report; sys.exit('occnet.eval.evaluate' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_results_of_a_rebuilt_store_are_not_reused(tmp_path):
    # same path, scene names and frame counts, other content (another world): a result of the first
    # build is refused rather than reused, and recomputed with overwrite
    path, res_dir = tmp_path / "store.zarr", tmp_path / "results"
    make_fake_store(path, n_frames=40, chunk=16, seed=1)
    first = evaluate.frames_sweep(path, [1], None, res_dir)["raytrace"]
    import shutil
    shutil.rmtree(path)
    make_fake_store(path, n_frames=40, chunk=16, seed=2)
    with pytest.raises(DataError, match="another store"):
        evaluate.frames_sweep(path, [1], None, res_dir)
    again = evaluate.frames_sweep(path, [1], None, res_dir, overwrite=True)["raytrace"]
    rerun = evaluate.evaluate_baseline(path, "raytrace", 1, tmp_path / "fresh")["metrics"]["miou"]
    assert again["1"] == pytest.approx(rerun) and first != again


def test_run_checks_every_argument_before_any_work(store, tmp_path):
    from labelgen.common.errors import ConfigError
    res = tmp_path / "res"
    with pytest.raises(ConfigError, match="nothing to evaluate"):
        evaluate.run(store, [], out=res)
    with pytest.raises(ConfigError, match="one net has one K") as e:
        evaluate.run(store, ["net"], frames=[1, 20], checkpoint=tmp_path / "x.pt", out=res)
    assert e.value.param == "checkpoint"
    with pytest.raises(ConfigError, match="--models has no net") as e:
        evaluate.run(store, ["raytrace"], checkpoint=tmp_path / "x.pt", out=res)
    assert e.value.param == "checkpoint"
    with pytest.raises(DataError, match=r"runs/k5/best.pt: checkpoint not found"):
        evaluate.run(store, ["raytrace", "net"], frames=[5], runs=tmp_path / "runs", out=res)  # the net is found in runs/k{K}
    assert not res.exists()  # nothing was evaluated


def test_run_evaluates_models_in_order_with_the_net_from_runs(store, tmp_path):
    from helpers import run_training
    runs = tmp_path / "runs"
    run_training(store, frames=20, out=runs / "k20", epochs=1, batch_size=8, width=4, depth=2, device="cpu",
          console=Console(file=io.StringIO()))
    done = evaluate.run(store, ["raytrace", "net"], frames=[20], runs=runs, out=tmp_path / "res", device="cpu")
    assert [r["name"] for r in done] == ["raytrace_k20", "net_k20"]
    assert done[1]["checkpoint"]["path"] == str((runs / "k20" / "best.pt").resolve())
    assert sorted(p.name for p in (tmp_path / "res").glob("*.json")) == ["net_k20.json", "raytrace_k20.json"]
    # a checkpoint brings its K; another --frames is refused rather than ignored
    ck = runs / "k20" / "best.pt"
    assert [r["name"] for r in evaluate.run(store, ["net"], checkpoint=ck, out=tmp_path / "r2", device="cpu")] == ["net_k20"]
    from labelgen.common.errors import ConfigError
    with pytest.raises(ConfigError, match="trained with K=20, not --frames 1"):
        evaluate.run(store, ["net"], frames=[1], checkpoint=ck, out=tmp_path / "r3")


def test_model_names_take_the_baseline_and_models_flags():
    from labelgen.common.errors import ConfigError
    assert evaluate.model_names(baseline="delta") == ["delta"]
    assert evaluate.model_names(baseline="raytrace,delta") == ["delta", "raytrace"]
    assert evaluate.model_names(baseline="all") == ["delta", "gaussian", "raytrace"]
    assert evaluate.model_names(baseline="delta", checkpoint="x.pt") == ["delta", "net"]
    assert evaluate.model_names(models="all") == ["delta", "gaussian", "raytrace", "net"]
    assert evaluate.model_names() == []
    for bad in ("net", "", "delta,foo"):
        with pytest.raises(ConfigError, match="^baseline ") as e:
            evaluate.model_names(baseline=bad)
        assert e.value.param == "baseline"
