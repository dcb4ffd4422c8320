"""Values a flag's type admits but its meaning does not (a zero count, a negative rate, an unknown device
or split, a video suffix no writer has): each is one `error:` line naming the flag, exit 2, before any
work. In this process, through typer's CliRunner (the wrapper a user meets)."""
from __future__ import annotations

import pytest
from helpers import one_line, save_checkpoint
from typer.testing import CliRunner

import cli


def invoke(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args])


@pytest.fixture(scope="module")
def store(fake_store):
    return fake_store(n_frames=24, frames=(3,))


# --width 100000 / --depth 20 ended in torch's allocation traceback; within memory they would make a
# checkpoint load_model refuses
@pytest.mark.parametrize("flag, value", [("--epochs", 0), ("--batch-size", 0), ("--lr", -1), ("--width", 0),
                                         ("--width", 100000), ("--depth", 20),
                                         ("--loader-workers", -1), ("--device", "gpu")])
def test_train_refuses_before_touching_out(store, tmp_path, flag, value):
    out = tmp_path / "run"
    one_line(invoke("train", "--store", store, "--frames", 3, "--out", out, flag, value), flag, value)
    assert not out.exists()


def test_distillation_settings_need_a_teacher(store, tmp_path):
    out = tmp_path / "run"
    for flag in ("--distill-weight", "--distill-temperature"):  # they would be ignored, and not recorded
        one_line(invoke("train", "--store", store, "--frames", 3, "--out", out, flag, 5), flag, "5", "--teacher")
    assert not out.exists()


def test_calibrate_fits_a_calibrated_checkpoint_again_only_with_overwrite(fake_store, tmp_path):
    store = fake_store(n_frames=40, frames=(3,))  # 5 scenes: one of them val
    (tmp_path / "run").mkdir()
    ck = save_checkpoint(tmp_path / "run" / "best.pt", store)
    args = ("calibrate", "--checkpoint", ck, "--store", store, "--max-frames", 4)
    assert invoke(*args).exit_code == 0
    before = ck.read_bytes()
    one_line(invoke(*args), "best.pt", "already calibrated", "--overwrite")
    assert ck.read_bytes() == before
    assert invoke(*args, "--overwrite").exit_code == 0


def test_calibrate_split_and_frames(store, tmp_path):
    (tmp_path / "run").mkdir()
    ck = save_checkpoint(tmp_path / "run" / "best.pt", store)
    one_line(invoke("calibrate", "--checkpoint", ck, "--store", store, "--split", "foo"), "--split", "foo")
    for n in (0, -1):
        one_line(invoke("calibrate", "--checkpoint", ck, "--store", store, "--max-frames", n), "--max-frames", n)
    assert not (tmp_path / "run" / "calibration.json").exists()


def test_counts_speeds_and_files(tmp_path):
    one_line(invoke("show-labels", "--dataroot", tmp_path / "nowhere", "--n-frames", 0,
                    "--out", tmp_path / "l.png"), "--n-frames", "0")
    one_line(invoke("show-labels", "--dataroot", tmp_path / "nowhere", "--frames", 0,
                    "--out", tmp_path / "l.png"), "--frames", "0")
    one_line(invoke("build-dataset", "--dataroot", tmp_path / "nowhere", "--out", tmp_path / "s.zarr",
                    "--max-speed", -1), "--max-speed", "-1")
    one_line(invoke("build-dataset", "--dataroot", tmp_path / "nowhere", "--out", tmp_path / "s.zarr",
                    "--min-ego-travel", -1), "--min-ego-travel", "-1")
    one_line(invoke("build-dataset", "--dataroot", tmp_path / "nowhere", "--out", tmp_path / "s.zarr",
                    "--stride", -1), "--stride", "-1", "or 0 for the largest K")
    one_line(invoke("show-labels", "--dataroot", tmp_path / "nowhere", "--out", tmp_path / "l.txt"), "--out", "l.txt",
             ".png")
    one_line(invoke("synth", "--out", tmp_path / "w", "--scenes", 1, "--stats", "--real", tmp_path / "nope"),
             "--real", "nope")
    one_line(invoke("render", "--pred", tmp_path / "p.zarr", "--out", tmp_path / "v.avi"), "--out", "v.avi")
    one_line(invoke("render", "--pred", tmp_path / "p.zarr", "--out", tmp_path / "v.gif", "--max-frames", 0),
             "--max-frames", "0")
    one_line(invoke("export", "--checkpoint", tmp_path / "x.pt", "--out", tmp_path / "m.onnx", "--max-frames", 0),
             "--max-frames", "0")
    one_line(invoke("predict", "--dataroot", tmp_path / "nowhere", "--checkpoint", tmp_path / "x.pt", "--out",
                    tmp_path / "p.zarr", "--batch-size", 0), "--batch-size", "0")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
