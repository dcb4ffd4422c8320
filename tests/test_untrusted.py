"""Untrusted inputs stay data: a checkpoint, an ONNX model or a staged .npz cannot run code, and names
from a dataroot or a store cannot write outside --out; every writer makes the parents of its --out.

A hostile file's pickle would create a marker file when unpickled; each entry point must refuse it
in one line with the marker absent. One tiny synthetic dataroot (1 scene of 1 s) and one tiny net
serve every test here."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from labelgen.common.errors import DataError, OccError, StoreError
from labelgen.names import MAX_NAME, check_name, check_relative, inside
from helpers import clone, save_checkpoint

REPO = Path(__file__).resolve().parent.parent

VERSION = "v1.0-synth"
K = 2


class _Run:
    """Unpickling calls exec, which creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


class _System:
    """Unpickling calls os.system."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def hostile_checkpoint(path: Path, marker: Path, how: str) -> Path:
    import torch
    if how == "torch-zip":  # torch.save's format, the payload beside real weights
        torch.save({"model": {"w": torch.zeros(2)}, "config": _Run(marker), "digest": None}, path)
    else:  # a bare pickle (protocol 2: torch's legacy reader reads its opcodes), calling os.system
        with open(path, "wb") as f:
            pickle.dump({"model": _System(marker)}, f, protocol=2)
    return path


def occ(*args, timeout=180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})


def cli(*args):
    from typer.testing import CliRunner
    import cli as cli_module
    return CliRunner().invoke(cli_module.app, [str(a) for a in args])


def one_error(res, *needles) -> str:
    """exit 2, no traceback, exactly one `error:` line (the last), holding every needle."""
    code = res.returncode if isinstance(res, subprocess.CompletedProcess) else res.exit_code
    err = res.stderr
    assert code == 2, (code, err[-2000:], getattr(res, "exception", None))
    assert "Traceback" not in err + res.stdout
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:") and sum(ln.startswith("error:") for ln in lines) == 1, err
    for n in needles:
        assert str(n) in lines[-1], (n, lines[-1])
    return lines[-1]


def files_under(d: Path) -> set:
    return {p.relative_to(d) for p in d.rglob("*")}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A dataroot, its store (K=2), a tiny random net saved as occ train saves it, its prediction store."""
    import torch
    from labelgen.build import BuildConfig, build_dataset
    from labelgen.store import open_store
    from labelgen.synth import write_synth
    from occnet.deploy.predict import predict
    d = tmp_path_factory.mktemp("untrusted")
    root = write_synth(d / "root", scenes=1, duration=1.0, seed=1)
    store = d / "store.zarr"
    build_dataset(root, VERSION, store, BuildConfig(frames=(K,), stride=2, split_by="test"))
    with torch.random.fork_rng():  # a module fixture runs outside conftest's per-test RNG restore
        ck = save_checkpoint(d / "net.pt", store, frames=K)
    a = open_store(store).attrs.asdict()
    pred = d / "pred.zarr"
    predict(root, VERSION, pred, checkpoint=ck, stride=4)
    return {"dir": d, "root": root, "store": store, "ck": ck, "pred": pred, "scene": a["scenes"][0]}


@pytest.fixture(scope="module")
def train_store(tmp_path_factory):
    from labelgen.fake_store import make_fake_store
    return make_fake_store(tmp_path_factory.mktemp("ts") / "store.zarr", n_frames=32, chunk=16)


# ---------------------------------------------------------------- checkpoints, ONNX models, staged .npz

def _entry(name, world, train_store, evil, tmp):
    """Call entry point `name` with checkpoint `evil` the way its command does."""
    from rich.console import Console
    import io
    quiet = Console(file=io.StringIO())
    if name == "load_checkpoint":
        from occnet.learn.checkpoint import load_checkpoint
        load_checkpoint(evil)
    elif name == "eval":
        from occnet.eval.evaluate import evaluate_checkpoint
        evaluate_checkpoint(world["store"], evil, out=tmp / "results")
    elif name == "eval-frames-sweep":
        from occnet.eval.evaluate import frames_sweep
        frames_sweep(world["store"], [K], {K: evil}, out=tmp / "results")
    elif name == "predict":
        from occnet.deploy.predict import predict
        predict(world["root"], VERSION, tmp / "p.zarr", checkpoint=evil)
    elif name == "export":
        from occnet.deploy.export import export_onnx
        export_onnx(evil, tmp / "m.onnx", store=world["store"])
    elif name == "train-init":
        from helpers import run_training
        run_training(train_store, frames=1, out=tmp / "run", epochs=1, width=4, depth=2, batch_size=8, init=evil,
              console=quiet)
    elif name == "train-resume":
        from helpers import run_training
        (tmp / "run").mkdir()
        shutil.copy(evil, tmp / "run" / "last.pt")
        run_training(train_store, frames=1, out=tmp / "run", epochs=1, width=4, depth=2, batch_size=8, resume=True,
              console=quiet)
    elif name == "bench-backend":  # bench/predict.py and bench/transfer.py load through these
        from occnet.deploy.backends import load_backend
        load_backend(checkpoint=evil)
    else:
        raise AssertionError(name)


ENTRIES = ["load_checkpoint", "eval", "eval-frames-sweep", "predict", "export", "train-init", "train-resume",
           "bench-backend"]


@pytest.mark.parametrize("how", ["torch-zip", "raw-pickle"])
@pytest.mark.parametrize("entry", ENTRIES)
def test_hostile_checkpoint_runs_nothing(world, train_store, tmp_path, entry, how):
    marker = tmp_path / "marker"
    evil = hostile_checkpoint(tmp_path / "evil.pt", marker, how)
    with pytest.raises(OccError) as e:
        _entry(entry, world, train_store, evil, tmp_path)
    assert not marker.exists()
    msg = str(e.value)
    assert "\n" not in msg and "refused" in msg and ("last.pt" if entry == "train-resume" else "evil.pt") in msg, msg
    assert ("exec" if how == "torch-zip" else "system") in msg, msg


def test_hostile_checkpoint_through_the_cli(world, tmp_path):
    """As a shell runs it: exit 2, one line, the marker absent."""
    marker = tmp_path / "marker"
    evil = hostile_checkpoint(tmp_path / "evil.pt", marker, "torch-zip")
    one_error(occ("eval", "--store", world["store"], "--checkpoint", evil, "--out", tmp_path / "r"), evil, "refused")
    one_error(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", evil,
                  "--out", tmp_path / "p.zarr"), evil, "refused")
    assert not marker.exists() and not (tmp_path / "p.zarr").exists()


def test_checkpoint_of_occ_train_still_loads(train_store, tmp_path):
    """What occ train writes (numpy's RNG state, torch's version) loads as data, and resumes."""
    import io
    from rich.console import Console
    from occnet.learn.checkpoint import load_checkpoint
    from helpers import run_training
    kw = dict(frames=1, out=tmp_path / "run", width=2, depth=1, batch_size=8, console=Console(file=io.StringIO()))
    run_training(train_store, epochs=1, **kw)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["epoch"] == 1 and ck["rng"]["numpy"][1].dtype == np.uint32 and type(ck["config"]["torch"]) is str
    assert run_training(train_store, epochs=2, resume=True, **kw)["epochs_done"] == 2


@pytest.mark.parametrize("bad,needs", [({"width": 10 ** 7}, "width"), ({"depth": "3"}, "depth"),
                                       ({"evil": 1}, "'evil'")])
def test_checkpoint_model_record_is_checked(world, tmp_path, bad, needs):
    """A model record asking for a huge or odd net is refused before the net is built."""
    from occnet.learn.checkpoint import load_checkpoint, save_checkpoint
    from occnet.learn.model import load_model
    ck = load_checkpoint(world["ck"])
    p = save_checkpoint({**ck, "config": {**ck["config"], "model": {**ck["config"]["model"], **bad}}}, tmp_path / "c.pt")
    with pytest.raises(StoreError, match=needs):
        load_model(p)


def test_hostile_onnx_file_runs_nothing(tmp_path):
    """A pickle given as --onnx is not a model; ONNX metadata is JSON, read as data."""
    import onnx
    from onnx import TensorProto, helper
    from occnet.deploy.backends import ONNX_FORMAT, OnnxBackend
    marker = tmp_path / "marker"
    evil = hostile_checkpoint(tmp_path / "evil.onnx", marker, "raw-pickle")
    with pytest.raises(StoreError, match="not an ONNX model"):
        OnnxBackend(evil)
    assert not marker.exists()
    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in (("occ_format", ONNX_FORMAT), ("occ_config", "{'frames': 1}")):
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, tmp_path / "m.onnx")
    with pytest.raises(StoreError, match="occ_config is not an occ net config"):
        OnnxBackend(tmp_path / "m.onnx")


@pytest.mark.parametrize("reader", ["predict-staged", "build-staged"])
def test_hostile_staged_npz_runs_nothing(world, tmp_path, reader):
    """A staged scene holding a pickled object array is refused (allow_pickle=False), never unpickled."""
    from labelgen.build import BuildConfig, _load_staged
    from labelgen.grid import GridSpec
    from occnet.deploy.pred_store import write_pred_store
    marker = tmp_path / "marker"
    npz = tmp_path / "00000.npz"
    arr = np.empty(1, object)
    arr[0] = _Run(marker)
    np.savez(npz, channel=arr, labels=arr, offsets=np.zeros(2, np.int64))
    with pytest.raises(StoreError, match="00000.npz"):
        if reader == "predict-staged":
            write_pred_store(tmp_path / "s.zarr", [npz], {}, GridSpec())
        else:
            _load_staged(npz, 0, 0, BuildConfig(frames=(K,)))
    assert not marker.exists()


def test_no_pickle_reader_outside_the_loader():
    """torch.load only in occnet/learn/checkpoint.py, never weights_only=False; every np.load without pickle."""
    bad = []
    files = [REPO / "cli.py", *REPO.glob("labelgen/**/*.py"), *REPO.glob("occnet/**/*.py"), *REPO.glob("bench/*.py"),
             *REPO.glob("scripts/*.py")]
    assert REPO / "occnet/learn/checkpoint.py" in files and REPO / "occnet/deploy/backends.py" in files  # every room
    for f in files:
        for i, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if ("torch.load(" in code and f.name != "checkpoint.py") or "weights_only=False" in code \
                    or "pickle.load" in code or ("np.load(" in code and "allow_pickle=False" not in code):
                bad.append(f"{f.relative_to(REPO)}:{i}: {line.strip()}")
    assert bad == []


# ---------------------------------------------------------------- names

@pytest.mark.parametrize("value", ["scene-0916", "RADAR_FRONT", "0123456789abcdef0123456789abcdef", "scène 1",
                                   "n015-2018+0800.pcd", "x" * MAX_NAME])
def test_plain_names_pass(value):
    assert check_name(value, "t") == value


@pytest.mark.parametrize("value,why", [("", "empty"), (" ", "empty"), ("..", "'..'"), (".", "starts with '.'"),
                                       ("a/b", "separator"), ("a\\b", "separator"), ("../../escaped", "separator"),
                                       ("a..b", "'..'"), (".hidden", "starts with '.'"), ("a\x00b", "control"),
                                       ("a\nb", "control"), ("a\u2028b", "control"), ("x" * (MAX_NAME + 1), "101"),
                                       (42, "int")])
def test_names_refused(value, why):
    with pytest.raises(DataError) as e:
        check_name(value, "scene.json: record 'x' name")
    msg = str(e.value)
    assert msg.startswith("scene.json: record 'x' name is ") and why in msg and "\n" not in msg, msg


def test_inside_and_relative(tmp_path):
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)
    os.symlink(tmp_path, out / "link")
    assert inside(out, out / "a" / "x") == out / "a" / "x"
    for p in (out / ".." / "x", out / "link" / "x", tmp_path / "x"):
        with pytest.raises(DataError, match="outside"):
            inside(out, p)
    assert check_relative("samples/RADAR_FRONT/x.pcd", "f") == "samples/RADAR_FRONT/x.pcd"
    for v in ("/etc/passwd", "../x.pcd", "samples/../../x", "samples//x", ""):
        with pytest.raises(DataError, match="relative to the dataroot"):
            check_relative(v, "f")


def _edit(root: Path, table: str, key: str, value, pick=lambda recs: 0) -> Path:
    p = root / VERSION / f"{table}.json"
    recs = json.loads(p.read_text())
    recs[pick(recs)][key] = value
    p.unlink()  # a hard link to the module's dataroot: never write through it
    p.write_text(json.dumps(recs))
    return p


def _radar_sensor(recs):
    return next(i for i, r in enumerate(recs) if r["channel"].startswith("RADAR"))


NAME_EDITS = {"scene-name": ("scene", "name", "../../escaped", None),
              "scene-name-deep": ("scene", "name", "../" * 12 + "tmp/escaped", None),
              "channel": ("sensor", "channel", "../../RADAR_FRONT", _radar_sensor),
              "token": ("sample_data", "token", "../../t", None),
              "scene-token-nul": ("scene", "token", "ab\x00cd", None)}


@pytest.mark.parametrize("cmd", ["build-dataset", "predict", "show-labels"])
@pytest.mark.parametrize("edit", list(NAME_EDITS))
def test_dataroot_names_that_escape_are_refused(world, tmp_path, cmd, edit):
    table, key, value, pick = NAME_EDITS[edit]
    work = tmp_path / "w"
    root = clone(world["root"], work / "root")
    named = _edit(root, table, key, value, pick or (lambda recs: 0))
    before = files_under(tmp_path)
    out = work / "o" / "a" / ("l.png" if cmd == "show-labels" else "b")
    args = {"build-dataset": ["build-dataset", "--frames", K, "--out", out],
            "predict": ["predict", "--checkpoint", world["ck"], "--out", out],
            "show-labels": ["show-labels", "--out", out]}[cmd]
    res = cli(*args[:1], "--dataroot", root, "--version", VERSION, *args[1:])
    one_error(res, named, "not a plain name", key)
    assert files_under(tmp_path) - before <= {Path("w/o"), Path("w/o/a")}  # at most --out's parents, nothing else


@pytest.mark.parametrize("cmd", ["map", "render"])
@pytest.mark.parametrize("name", ["../../escaped", "a/b", "..", "x\x00y"])
def test_pred_store_names_that_escape_are_refused(world, tmp_path, cmd, name):
    pred = tmp_path / "pred.zarr"
    shutil.copytree(world["pred"], pred)
    zarr.open_group(str(pred), mode="r+").attrs["scenes"] = [name]
    out = tmp_path / "maps" / "a" / "b" if cmd == "map" else tmp_path / "v" / "d.mp4"
    before = files_under(tmp_path)
    res = cli(cmd, "--pred", pred, "--out", out)
    one_error(res, pred, "attribute scenes[0]", "not a plain name")
    assert files_under(tmp_path) == before


def test_map_refuses_a_scene_folder_that_leads_outside(world, tmp_path):
    """The last check before a write: out/<scene> resolved must stay in --out (here a symlink leads out)."""
    from occnet.deploy.mapping import build_maps
    out = tmp_path / "maps"
    out.mkdir()
    os.symlink(tmp_path, out / world["scene"])
    with pytest.raises(StoreError, match="outside"):
        build_maps(world["pred"], out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]


# ---------------------------------------------------------------- writers make the parents of --out

def test_writers_create_missing_parents(world, tmp_path):
    new = tmp_path / "new" / "dir"
    r = cli("render", "--pred", world["pred"], "--out", new / "d.mp4", "--max-frames", 2)
    assert r.exit_code == 0 and any((new).glob("d.*")), r.stderr
    r = cli("map", "--pred", world["pred"], "--out", new / "maps")
    assert r.exit_code == 0 and (new / "maps" / world["scene"] / "net.png").exists(), r.stderr
    r = cli("show-labels", "--dataroot", world["root"], "--version", VERSION, "--out", new / "l.png", "--n-frames", 1)
    assert r.exit_code == 0 and (new / "l.png").exists(), r.stderr
    r = cli("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", world["ck"],
            "--out", new / "p.zarr", "--stride", 8)
    assert r.exit_code == 0 and (new / "p.zarr").exists(), r.stderr
    r = cli("synth", "--out", new / "s", "--scenes", 1, "--duration", 0.5)
    assert r.exit_code == 0 and (new / "s" / VERSION / "scene.json").exists(), r.stderr
    from occnet.deploy.export import export_onnx
    export_onnx(world["ck"], new / "e" / "m.onnx", store=world["store"], max_frames=4)
    assert (new / "e" / "m.onnx").exists()


def test_writer_refuses_a_parent_that_is_a_file(world, tmp_path):
    (tmp_path / "f").write_text("")
    one_error(cli("render", "--pred", world["pred"], "--out", tmp_path / "f" / "d.mp4"), "--out", "is a file")
