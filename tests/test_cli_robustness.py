"""Robustness sweep of the `occ` CLI, run as a user would: a subprocess per command.

Every command, given a missing path, a wrong --version, a corrupt file, an output folder it cannot
write, or interrupted mid-run, must end with a non-zero exit (2 for a user's mistake, 130 for an
interrupt), no traceback, one clear last line on stderr naming the path or flag, and no partial
output that looks finished.

Tiny data throughout: fake stores on a 64 x 16 grid, a 2-scene 2 s synthetic dataroot, and a
symlinked copy of the real nuScenes scene (read-only, ../shared/nuscenes-real) where one file at a
time is replaced by a corrupt copy.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers import NET, SMALL, clone, leftovers, occ, save_checkpoint, sigint_default, user_error
from labelgen.fake_store import make_fake_store
from realdata import REAL


REPO = Path(__file__).resolve().parent.parent
MINI = "v1.0-mini"
need_real = pytest.mark.real  # the real scene in ../shared is part of the test data


# ---------------------------------------------------------------- helpers

def start(env, *args, stderr):
    return subprocess.Popen([sys.executable, "-m", "cli", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=stderr, preexec_fn=sigint_default)


def wait_for(cond, proc, what, limit=60.0):
    t0 = time.time()
    while not cond():
        assert proc.poll() is None, f"the command ended (rc {proc.returncode}) before {what}"
        assert time.time() - t0 < limit, f"no {what} after {limit} s"
        time.sleep(0.01)


def signal_when(env, *args, when, what, sig=signal.SIGINT, stderr=subprocess.DEVNULL, limit=60.0, settle=0.0,
                timeout=60):
    """Start `occ args`, send `sig` once `when()` holds (and `settle` s more), wait for the exit."""
    proc = start(env, *args, stderr=stderr)
    try:
        wait_for(when, proc, what, limit=limit)
        time.sleep(settle)
        proc.send_signal(sig)
        proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc


def corrupt(link: Path, data: bytes) -> None:
    """Replace a symlinked file by a regular file holding data."""
    link.unlink()
    link.write_bytes(data)


# ---------------------------------------------------------------- fixtures (module scope: built once)

@pytest.fixture(scope="module")
def fake(fake_store) -> Path:
    """40 frames (24 train / 8 val / 8 test), K 1 and 20, small grid."""
    return fake_store("fake.zarr", n_frames=40, frames=(1, 20), grid=SMALL)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    from labelgen.synth import write_synth
    return write_synth(tmp_path_factory.mktemp("synth") / "root", scenes=2, duration=2.0)


@pytest.fixture()
def blocked(tmp_path) -> Path:
    """A path under which nothing can be written: a folder of mode 0o555, or, where chmod does not
    stop writes (root), a regular file (a folder cannot be made beneath it, whoever you are)."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        (d / "probe").touch()
    except PermissionError:
        yield d
        d.chmod(0o755)
        return
    (d / "probe").unlink()
    d.chmod(0o755)
    d.rmdir()
    d.write_text("a regular file, not a folder\n")
    yield d


# ---------------------------------------------------------------- missing paths

@pytest.mark.parametrize("cmd", ["build-dataset", "show-labels", "inspect", "train", "eval-store",
                                 "eval-checkpoint", "report-results", "report-store"])
def test_missing_path(env, fake, tmp_path, cmd):
    nope = tmp_path / "does-not-exist"
    args = {
        "build-dataset": ["build-dataset", "--dataroot", nope, "--out", tmp_path / "s.zarr"],
        "show-labels": ["show-labels", "--dataroot", nope, "--out", tmp_path / "l.png"],
        "inspect": ["inspect", "--store", nope],
        "train": ["train", "--store", nope, "--out", tmp_path / "run", "--epochs", 1, *NET],
        "eval-store": ["eval", "--store", nope, "--models", "raytrace", "--out", tmp_path / "res"],
        "eval-checkpoint": ["eval", "--store", fake, "--checkpoint", nope, "--out", tmp_path / "res"],
        "report-results": ["report", "--out", nope],
        "report-store": ["report", "--out", tmp_path, "--store", nope],
    }[cmd]
    user_error(occ(env, *args), nope)
    assert not nope.exists()
    assert not (tmp_path / "s.zarr").exists() and not (tmp_path / "l.png").exists()
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob("res/*.json"))


@pytest.mark.parametrize("cmd", ["dataroot-version", "build-dataset"])
def test_a_file_where_a_dataroot_is_asked_for(env, tmp_path, cmd):
    """Said as a file, not as 'dataroot does not exist' / 'no such dataroot' (it exists)."""
    f = tmp_path / "scene.json"
    f.write_text("[]")
    out = ["--out", tmp_path / "s.zarr"] if cmd == "build-dataset" else []
    user_error(occ(env, cmd, "--dataroot", f, *out), f, "a file, expected a dataroot folder")
    assert not (tmp_path / "s.zarr").exists()


def test_a_folder_where_a_file_is_written(env, synth_root, tmp_path):
    """show-labels --out FOLDER --overwrite: the folder is named by its flag as what it is (it was
    '--dataroot ...: cannot write .../.FOLDER.tmp-...: is a directory', the temporary beside both), and kept."""
    d = tmp_path / "labels"
    (d / "keep").mkdir(parents=True)
    line = user_error(occ(env, "show-labels", "--dataroot", synth_root, "--out", d, "--overwrite", "--n-frames", 1,
                          "--frames", 1), strict=False)
    assert line == f"error: --out {d}: a folder, expected a file"
    assert (d / "keep").is_dir() and not leftovers(tmp_path)


def test_show_labels_more_frames_than_a_radar_has(env, synth_root, tmp_path):
    """--n-frames beyond a radar's target frames is refused before any work (100000 repeated panels took
    every byte of memory), naming how many there are."""
    from labelgen.nuscenes_io import NuScenesIndex
    sc = NuScenesIndex(synth_root, "v1.0-synth").scene("scene-0000")
    most = min(len(v) for v in sc.sweeps.values() if v) - 4  # from the 5th sweep on at --frames 5
    out = tmp_path / "l.png"
    args = ["show-labels", "--dataroot", synth_root, "--out", out, "--frames", 5]
    user_error(occ(env, *args, "--n-frames", 100000), "--n-frames 100000", f"expected at most {most}", "scene-0000")
    user_error(occ(env, *args, "--n-frames", most + 1), f"--n-frames {most + 1}", f"expected at most {most}")
    assert not out.exists()


@pytest.mark.parametrize("cmd", ["eval", "predict", "calibrate"])
def test_a_run_folder_where_a_checkpoint_is_asked_for(env, fake, tmp_path, cmd):
    """--checkpoint runs/NAME: a folder, and the best.pt in it named (it was 'checkpoint not found', or
    calibrate's 'cannot load checkpoint (IsADirectoryError: ...)')."""
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "best.pt", fake, frames=20)
    args = {"eval": ["eval", "--store", fake, "--out", tmp_path / "res"],
            "predict": ["predict", "--dataroot", tmp_path, "--out", tmp_path / "p.zarr"],
            "calibrate": ["calibrate", "--store", fake]}[cmd]
    user_error(occ(env, *args, "--checkpoint", run), f"{run}: a folder, expected a checkpoint file such as {run / 'best.pt'}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"] and sorted(p.name for p in run.iterdir()) == ["best.pt"]


# ---------------------------------------------------------------- wrong --version / schema

@need_real
@pytest.mark.parametrize("cmd", ["build-dataset", "show-labels"])
def test_wrong_version(env, tmp_path, cmd):
    out = ["--out", tmp_path / ("s.zarr" if cmd == "build-dataset" else "l.png")]
    line = user_error(occ(env, cmd, "--dataroot", REAL, "--version", "v1.0-trainval", *out))
    assert "v1.0-trainval" in line and "--version" in line and MINI in line  # what was asked, what is there
    assert not list(tmp_path.iterdir())


def test_bad_synth_version(env, tmp_path):
    user_error(occ(env, "synth", "--out", tmp_path / "root", "--version", "a/b", "--scenes", 1), "--version", "a/b")
    assert not list(tmp_path.iterdir())


def test_store_of_another_schema_version(env, fake, tmp_path):
    s = tmp_path / "other.zarr"
    shutil.copytree(fake, s)
    zarr.open_group(str(s), mode="r+").attrs["schema_version"] = 99
    user_error(occ(env, "inspect", "--store", s), s, "schema_version 99")


def test_a_prediction_store_where_a_dataset_store_is_asked_for(env, fake, tmp_path):
    s = tmp_path / "pred.zarr"  # a dataset store's bytes with a prediction store's kind: named, not a schema mismatch
    shutil.copytree(fake, s)
    zarr.open_group(str(s), mode="r+").attrs["kind"] = "occ-pred"
    line = user_error(occ(env, "inspect", "--store", s), s, "kind 'occ-pred'")
    assert "build-dataset" in line and "schema_version" not in line


# ---------------------------------------------------------------- corrupt files

@need_real
def test_truncated_json_table(env, tmp_path):
    root = clone(REAL, tmp_path / "root", link=os.symlink)
    table = root / MINI / "sample_data.json"
    corrupt(table, table.read_bytes()[: len(table.read_bytes()) // 2])
    for cmd, out in (("build-dataset", tmp_path / "s.zarr"), ("show-labels", tmp_path / "l.png")):
        line = user_error(occ(env, cmd, "--dataroot", root, "--version", MINI, "--out", out), table)
        assert "JSON" in line
        assert not out.exists()


@need_real
def test_corrupt_radar_pcd(env, tmp_path):
    root = clone(REAL, tmp_path / "root", link=os.symlink)
    pcd = sorted((root / "samples" / "RADAR_FRONT").iterdir())[2]
    data = pcd.read_bytes()
    corrupt(pcd, data[:1000])  # header intact, points cut short (~4.7 kB of records follow it)
    out = tmp_path / "s.zarr"
    line = user_error(occ(env, "build-dataset", "--dataroot", root, "--version", MINI, "--out", out, "--frames", 1),
                      pcd, strict=False)
    assert "truncated" in line
    assert not out.exists()  # a .partial folder (the staging area) may stay; no store
    corrupt(pcd, b"not a point cloud\n")
    line = user_error(occ(env, "show-labels", "--dataroot", root, "--version", MINI, "--out", tmp_path / "l.png",
                          "--n-frames", 1, "--frames", 1), pcd)
    assert "PCD" in line and not (tmp_path / "l.png").exists()


def _damage(fake: Path, tmp_path: Path, how: str) -> Path:
    s = tmp_path / f"{how}.zarr"
    shutil.copytree(fake, s)
    if how == "no-array-meta":
        (s / "labels" / "zarr.json").unlink()
    elif how == "garbled-array-meta":
        (s / "frames" / "split" / "zarr.json").write_text('{"zarr_format": 3, "node_ty')
    elif how == "garbled-root-meta":
        (s / "zarr.json").write_bytes((s / "zarr.json").read_bytes()[:40])
    elif how == "garbage-chunk":
        chunk = next(p for p in sorted((s / "labels").rglob("*")) if p.is_file() and p.name != "zarr.json")
        chunk.write_bytes(np.random.default_rng(0).bytes(64))
    elif how == "truncated-chunk":
        chunk = next(p for p in sorted((s / "inputs" / "k20").rglob("*")) if p.is_file() and p.name != "zarr.json")
        chunk.write_bytes(chunk.read_bytes()[:20])
    return s


@pytest.mark.parametrize("how,cmd", [("no-array-meta", "inspect"), ("no-array-meta", "train"),
                                     ("no-array-meta", "eval"), ("garbled-array-meta", "inspect"),
                                     ("garbled-root-meta", "eval"), ("garbage-chunk", "inspect"),
                                     ("truncated-chunk", "eval")])
def test_corrupt_store(env, fake, tmp_path, how, cmd):
    s = _damage(fake, tmp_path, how)
    args = {"inspect": ["inspect", "--store", s],
            "train": ["train", "--store", s, "--out", tmp_path / "run", "--epochs", 1, *NET],
            "eval": ["eval", "--store", s, "--models", "raytrace", "--frames", 20, "--out", tmp_path / "res"]}[cmd]
    line = user_error(occ(env, *args), s)
    assert ("damaged" in line or "not a Zarr store" in line), line
    assert not (tmp_path / "run" / "last.pt").exists() and not list(tmp_path.glob("res/*"))


def test_corrupt_chunk_while_training(env, fake, tmp_path):
    """The chunk is read once training has started: the error is still the one last line, and
    the run folder holds no checkpoint."""
    s = _damage(fake, tmp_path, "garbage-chunk")
    run = tmp_path / "run"
    user_error(occ(env, "train", "--store", s, "--out", run, "--epochs", 1, *NET), s, "damaged", strict=False)
    assert not (run / "last.pt").exists() and not (run / "best.pt").exists() and not leftovers(run)


@pytest.mark.slow
def test_corrupt_checkpoint(env, fake, tmp_path):
    bad = tmp_path / "best.pt"
    bad.write_bytes(np.random.default_rng(1).bytes(4096))
    user_error(occ(env, "eval", "--store", fake, "--checkpoint", bad, "--out", tmp_path / "res"), bad)
    assert not list(tmp_path.glob("res/*"))
    # a run whose last.pt is garbage: --resume says so in one line
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(bad, run / "last.pt")
    user_error(occ(env, "train", "--store", fake, "--out", run, "--epochs", 2, "--resume", *NET),
               run / "last.pt", "--overwrite")


# ---------------------------------------------------------------- an output folder that cannot be written

@pytest.mark.parametrize("cmd", ["synth", "build-dataset", "show-labels", "train", "eval", "report"])
def test_unwritable_output(env, fake, blocked, cmd):
    if cmd in ("build-dataset", "show-labels"):
        assert (REAL / MINI).is_dir(), f"the real nuScenes scene is expected at {REAL}"
    args, out = {
        "synth": (["synth", "--scenes", 1, "--duration", 1.0, "--out"], blocked / "root"),
        "build-dataset": (["build-dataset", "--dataroot", REAL, "--version", MINI, "--frames", 1, "--out"], blocked / "s.zarr"),
        "show-labels": (["show-labels", "--dataroot", REAL, "--version", MINI, "--n-frames", 1, "--frames", 1, "--out"],
                        blocked / "l.png"),
        "train": (["train", "--store", fake, "--epochs", 1, *NET, "--out"], blocked / "run"),
        "eval": (["eval", "--store", fake, "--models", "raytrace", "--frames", 20, "--out"], blocked / "res"),
        "report": (["report", "--store", fake, "--out"], blocked),
    }[cmd]
    line = user_error(occ(env, *args, out), blocked)
    assert "--out" in line
    if blocked.is_dir():
        assert not out.exists() or (cmd == "report" and not (out / "REPORT.md").exists())
        assert not [p for p in blocked.iterdir()], "something was written into the read-only folder"


def test_path_error_line_names_the_flag(tmp_path):
    """What a permission error (not reproducible as root) turns into: one line with flag and path."""
    import cli
    e = PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "ro" / "s.zarr.partial"))
    line = cli._path_error(e, cli.build_dataset, {"dataroot": tmp_path / "root", "out": tmp_path / "ro" / "s.zarr"})
    assert line == f"--out {tmp_path / 'ro' / 's.zarr'}: cannot write {tmp_path / 'ro' / 's.zarr.partial'}: permission denied"
    # an OSError that is not about a path the user can fix is not swallowed
    assert cli._path_error(OSError(errno.EIO, "Input/output error", str(tmp_path)), cli.build_dataset, {}) is None
    assert cli._path_error(FileExistsError(errno.EEXIST, "File exists", str(tmp_path)), cli.build_dataset, {}) is None


@pytest.mark.parametrize("args, names", [
    (["train", "--epochs", "abc"], ["occ train", "--epochs", "'abc'", "occ train --help"]),
    (["train", "--epochs=x"], ["--epochs", "'x'"]),
    (["train", "--epoch", "3"], ["No such option: --epoch", "--epochs"]),
    (["synth", "--scenes", "x"], ["occ synth", "--scenes", "'x'"]),
    (["nosuch"], ["No such command 'nosuch'", "occ --help"]),
])
def test_a_bad_flag_or_value_is_one_line(env, args, names):
    # click's usage block (Usage / Try / Error) is one line naming the command, the flag and the value given
    user_error(occ(env, *args), *names)


# ---------------------------------------------------------------- interrupted runs

def test_sigint_train(env, fake, tmp_path):
    run, err = tmp_path / "run", tmp_path / "stderr"
    with open(err, "w") as fh:  # SIGINT 0.3 s into epoch 2
        proc = signal_when(env, "train", "--store", fake, "--out", run, "--epochs", 50, *NET, stderr=fh,
                           when=lambda: "epoch 1/50" in err.read_text(), what="epoch 1 finished", limit=90, settle=0.3)
    text = err.read_text()
    assert proc.returncode == 130, text[-3000:]
    assert "Traceback" not in text
    last = [ln for ln in text.splitlines() if ln.strip()][-1]
    assert "interrupted" in last and "--resume" in last, text[-2000:]
    assert not leftovers(run) and not (run / "best.pt.tmp").exists() and not (run / "last.pt.tmp").exists()
    import torch
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)  # whole and loadable
    done = ck["epoch"]
    assert done >= 1 and ck["metrics"]["epoch"] == done
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["epoch"] for ln in lines][:done] == list(range(1, done + 1))
    # it resumes from there and finishes
    res = occ(env, "train", "--store", fake, "--out", run, "--epochs", done + 1, "--resume", *NET)
    assert res.returncode == 0, res.stderr[-3000:]
    assert torch.load(run / "last.pt", map_location="cpu", weights_only=False)["epoch"] == done + 1


def _has_files(folder: Path) -> bool:
    try:
        return any(p.is_file() for p in folder.rglob("*"))
    except OSError:  # renamed away meanwhile
        return False


@pytest.mark.slow
def test_sigkill_synth(env, tmp_path):
    out = tmp_path / "root"
    cmd = ["synth", "--out", out, "--scenes", 3, "--duration", 2.0]
    proc = signal_when(env, *cmd, sig=signal.SIGKILL, timeout=30, what="synth started writing",
                       when=lambda: any(p.name.startswith(".root.tmp-") and _has_files(p / "samples")
                                        for p in tmp_path.iterdir()))
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()  # only the hidden temporary folder beside it
    assert all(p.name.startswith(".root.tmp-") for p in tmp_path.iterdir())
    res = occ(env, *cmd)
    assert res.returncode == 0, res.stderr[-3000:]
    scenes = json.loads((out / "v1.0-synth" / "scene.json").read_text())
    assert len(scenes) == 3


def test_sigterm_unwinds_as_an_interrupt(env, tmp_path):
    """SIGTERM (a kill, `timeout`, a job scheduler's stop) takes the interrupt's path: one line, exit 143,
    and the atomic write's temporary folder removed, where SIGKILL leaves it for the next run to clear."""
    out, err = tmp_path / "root", tmp_path / "stderr"
    with open(err, "w") as fh:
        proc = signal_when(env, "synth", "--out", out, "--scenes", 3, "--duration", 2.0, sig=signal.SIGTERM, timeout=30,
                           stderr=fh, what="synth started writing",
                           when=lambda: any(p.name.startswith(".root.tmp-") and _has_files(p / "samples")
                                            for p in tmp_path.iterdir()))
    text = err.read_text()
    assert proc.returncode == 143, text[-3000:]
    assert "Traceback" not in text and "interrupted" in [ln for ln in text.splitlines() if ln.strip()][-1], text[-2000:]
    assert not out.exists() and not any(p.name.startswith(".root.tmp-") for p in tmp_path.iterdir())


@pytest.mark.slow
def test_sigkill_build_dataset(env, synth_root, tmp_path):
    out = tmp_path / "s.zarr"
    staging = tmp_path / "s.zarr.partial" / "scenes"
    cmd = ["build-dataset", "--dataroot", synth_root, "--out", out, "--frames", 1, "--split-by", "test"]
    proc = signal_when(env, *cmd, sig=signal.SIGKILL, timeout=30, what="a scene was staged",
                       when=lambda: staging.is_dir() and any(p.name.endswith((".npz", ".excluded.json"))
                                                            for p in staging.iterdir()))
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists() and staging.is_dir()  # no store at --out, the staging area is kept
    res = occ(env, *cmd)
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (tmp_path / "s.zarr.partial").exists()
    from labelgen.store import open_store
    assert open_store(out).attrs["complete"] is True
    user_error(occ(env, *cmd), out, "--overwrite")  # a finished store is not rebuilt silently


def test_every_scene_excluded_leaves_no_partial_build(env, synth_root, tmp_path):
    """Every scene excluded (--min-ego-travel beyond every drive): one line with each scene's reason, and no
    partial folder, so the corrected command is not refused as 'an unfinished build with other parameters'."""
    out = tmp_path / "s.zarr"
    cmd = ["build-dataset", "--dataroot", synth_root, "--out", out, "--frames", 1, "--split-by", "test"]
    user_error(occ(env, *cmd, "--min-ego-travel", 1e6), synth_root, "every selected scene was excluded (scene-0000: ",
               "scene-0001: ", "nothing was written", strict=False)
    assert not out.exists() and not (tmp_path / "s.zarr.partial").exists()
    res = occ(env, *cmd)
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.mark.slow
def test_sigint_eval(env, tmp_path):
    # default grid: the Gaussian ISM's grid search takes long enough to be interrupted in
    store = make_fake_store(tmp_path / "fake.zarr", n_frames=40, frames=(20,))
    res_dir, err = tmp_path / "res", tmp_path / "stderr"
    with open(err, "w") as fh:
        proc = signal_when(env, "eval", "--store", store, "--models", "delta,gaussian,raytrace", "--frames", 20, "--out", res_dir,
                           stderr=fh, when=lambda: (res_dir / "delta_k20.json").exists(), what="delta_k20.json written",
                           limit=90)
    text = err.read_text()
    assert proc.returncode == 130, text[-3000:]
    assert "Traceback" not in text and "interrupted" in text.splitlines()[-1]
    assert not leftovers(res_dir)
    for f in res_dir.glob("*.json"):  # whatever is there is whole
        assert "miou" in json.loads(f.read_text()), f
    assert not (res_dir / "raytrace_k20.json").exists()


_PENDING_ZARR_READ = """
import asyncio, sys
import typer
import zarr.core.sync as zs
from cli import user_errors

@user_errors
def interrupted_mid_read():
    asyncio.run_coroutine_threadsafe(zs._runner(asyncio.sleep(100)), zs._get_loop())
    raise KeyboardInterrupt

try:
    interrupted_mid_read()
except typer.Exit as e:
    sys.exit(e.exit_code)
"""


def test_interrupt_during_a_zarr_read_ends_on_one_line(env):
    """Ctrl-C while Zarr's I/O loop still holds a read: the pending task Python reports at exit
    ("Task was destroyed but it is pending!") must not follow the interrupt line."""
    proc = subprocess.run([sys.executable, "-c", _PENDING_ZARR_READ], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines() == ["interrupted; finished work is kept, rerun the same command to resume"]


_WRAPPED_INTERRUPT = """
import sys
import typer
from cli import Terminated, user_errors

@user_errors
def interrupted_in_numba():  # as Python reports a signal handler's exception raised inside a numba call
    try:
        raise Terminated()
    except Terminated as e:
        try:
            raise SystemError("<function _numba_unpickle> returned a result with an exception set") from e
        except SystemError as f:
            raise SystemError("CPUDispatcher(<function cast_rays>) returned a result with an exception set") from f

try:
    interrupted_in_numba()
except typer.Exit as e:
    sys.exit(e.exit_code)
"""


def test_an_interrupt_wrapped_in_system_errors_ends_on_one_line(env):
    """A signal whose handler raises inside a numba call reaches the command as SystemError chained to the
    interrupt: the interrupt's line and exit code (143 for SIGTERM), no traceback."""
    proc = subprocess.run([sys.executable, "-c", _WRAPPED_INTERRUPT], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 143, proc.stderr
    assert proc.stderr.strip().splitlines() == ["interrupted; finished work is kept, rerun the same command to resume"]


def test_interrupted_result_write_leaves_nothing(tmp_path, monkeypatch):
    """An interrupt between writing the temporary file and the rename: neither a half-written
    result nor the temporary file is left."""
    from occnet.eval import evaluate

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(evaluate.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        evaluate.write_json_atomic(tmp_path / "raytrace_k20.json", {"miou": 0.5})
    assert list(tmp_path.iterdir()) == []
