"""occ predict / map / render / export on a tiny synthetic dataroot (2 scenes of 2.5 s) and an
analytic mapping scene. The net is a random tiny U-Net saved in occnet.learn.train's checkpoint format:
these tests check plumbing and exact equalities, not accuracy."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers import dead_pid, holder, plant_temporaries, save_checkpoint, stop

from labelgen.build import BuildConfig, build_dataset
from labelgen.common.errors import ConfigError, StoreError
from labelgen.grid import FREE, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.raytrace import raytrace
from labelgen.store import open_store
from occnet.deploy.fusion import MapParams, Mapper, map_grid
from occnet.deploy.mapping import build_maps
from occnet.deploy.map_scores import map_iou
from occnet.deploy.pred_store import PRED_SCHEMA_VERSION, open_pred
from occnet.deploy.predict import predict

REPO = Path(__file__).resolve().parent.parent
VERSION = "v1.0-synth"
K = 3


def occ(*args, timeout=180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def error_line(res) -> str:
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr + res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) >= 1 and lines[-1].startswith("error:") and sum(ln.startswith("error:") for ln in lines) == 1, res.stderr
    return lines[-1]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from labelgen.synth import write_synth
    d = tmp_path_factory.mktemp("pred")
    root = write_synth(d / "root", scenes=2, seed=0, duration=2.5)
    store = d / "store.zarr"
    build_dataset(root, VERSION, store, BuildConfig(frames=(K,), stride=1, split_by="test"))
    ck = save_checkpoint(d / "best.pt", store)
    pred = d / "pred.zarr"
    predict(root, VERSION, pred, checkpoint=ck)
    return {"dir": d, "root": root, "store": store, "ck": ck, "pred": pred}


def test_predict_inputs_equal_the_build(world):
    s, p = open_store(world["store"]), open_pred(world["pred"])
    assert p.attrs["frames"] == K and p.attrs["scenes"] == s.attrs["scenes"]
    # same frames (target sweeps with stride 1), same order: scene, channel, time
    assert np.array_equal(p["frames/token"][:], s["frames/token"][:])
    assert np.array_equal(p["frames/pose"][:], s["frames/pose"][:])
    assert np.array_equal(p["inputs"][:], s[f"inputs/k{K}"][:])  # byte-equal network inputs
    assert np.array_equal(p["points/offsets"][:], s["points/offsets"][:])
    for f in ("xy", "sensor_xy", "age", "radar"):
        assert np.array_equal(p[f"points/{f}"][:], s[f"points/{f}"][:]), f
    q = p["probs"][:]
    assert q.dtype == np.uint8 and q.shape[1] == 3
    assert np.abs(q.astype(int).sum(1) - 255).max() <= 2  # quantised probabilities sum to 1 (+- rounding)


def test_predict_keyframes_with_two_workers_equals_a_keyframe_build(world, tmp_path):
    store = tmp_path / "kf.zarr"
    build_dataset(world["root"], VERSION, store, BuildConfig(frames=(K,), stride=1, split_by="test", sweeps="keyframes"))
    out = tmp_path / "pred.zarr"
    # K=3 keyframes (1.5 s) is not the net's 3-sweep window: refused unless allowed (test_window_mismatch)
    predict(world["root"], VERSION, out, checkpoint=world["ck"], sweeps="keyframes", workers=2,
            allow_window_mismatch=True)
    s, p = open_store(store), open_pred(out)
    assert p.attrs["input"]["sweeps"] == "keyframes" and p["inputs"].shape[0] == s["labels"].shape[0] > 0
    assert np.array_equal(p["frames/token"][:], s["frames/token"][:])
    assert np.array_equal(p["inputs"][:], s[f"inputs/k{K}"][:])


def test_a_radar_visibility_net_predicts_from_two_channels_made_from_the_window(world, tmp_path):
    import torch
    from occnet.deploy.pred_store import quantize
    from occnet.learn.inputs import stack_inputs
    from occnet.learn.model import load_model
    ck = save_checkpoint(tmp_path / "vis.pt", world["store"], inputs="radar+visibility")
    out = tmp_path / "pred.zarr"
    predict(world["root"], VERSION, out, checkpoint=ck)
    p = open_pred(out)
    assert p.attrs["net"]["inputs"] == "radar+visibility"
    x = p["inputs"][:]  # the streaming window's radar grid, byte-equal to the build's (test above)
    model, _ = load_model(ck)
    assert model.in_channels == 2
    with torch.no_grad():  # the second channel is the corridor of that grid, made as training makes it
        q = torch.softmax(model(torch.from_numpy(stack_inputs(x, "radar+visibility", GridSpec.from_dict(p.attrs["grid"]))).float()), 1)
    assert np.abs(p["probs"][:].astype(int) - quantize(q.numpy()).astype(int)).max() <= 1


def test_predict_reads_no_lidar(world, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(world["root"], root)
    gone = [f for f in root.rglob("*") if f.is_file() and "LIDAR_TOP" in f.name]
    assert gone
    for f in gone:
        f.unlink()
    out = tmp_path / "pred.zarr"
    predict(root, VERSION, out, checkpoint=world["ck"])
    a, b = open_pred(world["pred"]), open_pred(out)
    for name in ("probs", "inputs", "frames/token", "points/xy"):
        assert np.array_equal(a[name][:], b[name][:]), name


def test_predict_resumes_after_an_interrupt(world, tmp_path):
    out = tmp_path / "pred.zarr"

    def stop(name, n):
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        predict(world["root"], VERSION, out, checkpoint=world["ck"], on_scene=stop)
    assert not out.exists() and len(list((tmp_path / "pred.zarr.partial" / "scenes").glob("*.chunks"))) == 1
    seen = []
    predict(world["root"], VERSION, out, checkpoint=world["ck"], on_start=lambda total, done: seen.append(done))
    assert seen == [1] and not (tmp_path / "pred.zarr.partial").exists()
    a, b = open_pred(world["pred"]), open_pred(out)
    for name in ("probs", "inputs", "frames/scene", "points/offsets"):
        assert np.array_equal(a[name][:], b[name][:]), name
    with pytest.raises(StoreError, match="already exists"):
        predict(world["root"], VERSION, out, checkpoint=world["ck"])


@pytest.mark.slow
def test_predict_resumes_after_kill_9(world, tmp_path):
    import os
    import signal
    import time
    out = tmp_path / "pred.zarr"
    args = [sys.executable, "-m", "cli", "predict", "--dataroot", str(world["root"]), "--version", VERSION,
            "--checkpoint", str(world["ck"]), "--out", str(out)]
    staging = tmp_path / "pred.zarr.partial" / "scenes"
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while not (staging.is_dir() and any(staging.glob("*.chunks"))):
            assert proc.poll() is None and time.time() - t0 < 120, "predict ended before staging a scene"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    from labelgen.common.locks import lock_path
    assert lock_path(out).read_text().startswith(f"{proc.pid} ")  # the killed run's lock, left behind
    res = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not lock_path(out).exists()  # taken over (its pid gone), then released
    a, b = open_pred(world["pred"]), open_pred(out)
    for name in ("probs", "inputs", "frames/token", "points/xy"):
        assert np.array_equal(a[name][:], b[name][:]), name


@pytest.mark.slow
def test_onnx_export_parity_and_predict_without_torch(world, tmp_path):
    from occnet.deploy.export import export_onnx
    model = tmp_path / "model.onnx"
    r = export_onnx(world["ck"], model)
    assert r["n_frames"] > 0 and r["max_abs_diff"] <= 1e-4 and r["opset"] >= 17
    import onnx
    m = onnx.load(str(model))
    assert m.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch axis
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
    out = tmp_path / "pred_onnx.zarr"
    code = ("import sys; from cli import app\n"
            "try:\n    app(sys.argv[1:], standalone_mode=False)\n"
            "finally:\n    print('TORCH_LOADED' if 'torch' in sys.modules else 'NO_TORCH')\n")
    res = subprocess.run([sys.executable, "-c", code, "predict", "--dataroot", str(world["root"]), "--version", VERSION,
                          "--onnx", str(model), "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "NO_TORCH"
    a, b = open_pred(world["pred"]), open_pred(out)
    assert np.array_equal(a["inputs"][:], b["inputs"][:])
    assert np.abs(a["probs"][:].astype(int) - b["probs"][:].astype(int)).max() <= 1  # one quantisation step
    assert b.attrs["net"]["backend"] == "onnx"


def test_map_all_models_and_evaluate(world, tmp_path):
    out = tmp_path / "maps"
    s = build_maps(world["pred"], out, ("net", "delta", "gaussian", "raytrace"), MapParams(res=0.4, visibility="gated"),
                   store=world["store"])
    ev = json.loads((out / "map_eval.json").read_text())
    assert set(ev["models"]) == {"net", "delta", "gaussian", "raytrace"}
    for m, r in ev["models"].items():
        assert r["cells"] > 0 and (r["miou"] is None or 0.0 <= r["miou"] <= 1.0), m
    name = s and next(iter(s["scenes"]))
    z = np.load(out / name / "net.npz")
    assert z["logodds"].dtype == np.float32 and z["classes"].shape == z["logodds"].shape
    lo_min, lo_max = math.log(0.12 / 0.88), math.log(0.97 / 0.03)
    assert z["logodds"].min() >= lo_min - 1e-5 and z["logodds"].max() <= lo_max + 1e-5  # clamped
    assert (out / name / "reference.png").stat().st_size > 0
    # the reference map scored against itself is perfect
    ref = np.load(out / name / "reference.npz")["classes"]
    assert map_iou(ref, ref)["miou"] == 1.0
    from occnet.eval.map_report import report_section
    text = "\n".join(report_section(tmp_path))
    assert "## Map mIoU by sensor model" in text and all(f"| {m} |" in text for m in ev["models"])
    assert "| 40+ m |" in text and "maps/free_pr.png" in text and "visibility gated, blocker hard p_occ > 0.5, gated evidence free, the net's map free below P = 0.4;" in text
    assert all(f"| {m} | " in text.split("free precision at the Gaussian's recall")[1] for m in ev["models"])


def test_two_workers_write_the_same_maps_and_gate_table(world, tmp_path):
    """Scenes fused in parallel processes: every map file equals the serial run's byte for byte, the scores too
    (integer counts summed in scene order), and so does the gate's sweep; --workers 0 is refused in one line."""
    from occnet.deploy.gate import GATE_CANDIDATES, score_candidates
    from occnet.deploy.mapping import default_ism_params, scene_pool
    from occnet.deploy.pred_store import scene_slices
    assert len(scene_slices(open_pred(world["pred"]))) == 2
    runs = {}
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        build_maps(world["pred"], out, ("net", "gaussian", "raytrace"), MapParams(res=0.4, visibility="gated"),
                   store=world["store"], export=("ros",), workers=w)
        runs[w] = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file() and p.name != "maps.json"}
        s = json.loads((out / "maps.json").read_text())
        runs[w]["scenes"] = s["scenes"]
    assert runs[1].keys() == runs[2].keys() and len(runs[1]) > 10
    assert all(runs[1][k] == runs[2][k] for k in runs[1])
    params = MapParams(res=0.4)
    isms = {m: default_ism_params(m, params) for m in ("delta", "gaussian")}
    names = list(scene_slices(open_pred(world["pred"])))
    tables = []
    for w in (1, 2):
        with scene_pool(w, len(names), world["pred"], world["store"]) as pool:
            assert (pool is None) == (w == 1)
            tables.append(score_candidates(open_pred(world["pred"]), open_store(world["store"]), names, isms, params,
                                           GATE_CANDIDATES[:3], (0.2, 0.4), pool=pool))
    assert json.dumps(tables[0], sort_keys=True) == json.dumps(tables[1], sort_keys=True)
    line = error_line(occ("map", "--pred", world["pred"], "--out", tmp_path / "w0", "--workers", "0"))
    assert "workers 0" in line and not (tmp_path / "w0").exists()


def test_render_writes_a_video(world, tmp_path):
    from occnet.deploy.render import render_scene
    r = render_scene(world["pred"], None, tmp_path / "drive.mp4", max_frames=4)
    import imageio.v2 as iio
    rd = iio.get_reader(r["path"])
    assert r["format"] == "mp4" and rd.count_frames() == 4 and rd.get_data(0).shape[0] % 16 == 0
    # the suffix picks the format; a .gif beside an .mp4 leaves the .mp4 as it was
    before = (tmp_path / "drive.mp4").read_bytes()
    r = render_scene(world["pred"], None, tmp_path / "drive.gif", max_frames=2)
    assert r == {**r, "path": str(tmp_path / "drive.gif"), "format": "gif", "frames": 2}
    assert iio.get_reader(r["path"]).get_length() == 2 and (tmp_path / "drive.mp4").read_bytes() == before
    for bad, name in (("drive.avi", "^out "), ("x.gif", "^max_frames 0")):
        with pytest.raises(ConfigError, match=name):
            render_scene(world["pred"], None, tmp_path / bad, max_frames=0 if bad == "x.gif" else 1)


# ---------------------------------------------------------------- bad input: one line, exit 2, nothing written

@pytest.mark.slow
def test_bad_inputs(world, tmp_path):
    bad_ck = tmp_path / "bad.pt"
    bad_ck.write_bytes(b"not a checkpoint")
    out = tmp_path / "p.zarr"
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", bad_ck, "--out", out))
    assert str(bad_ck) in line and "cannot load checkpoint" in line and not out.exists()
    bad_onnx = tmp_path / "bad.onnx"
    bad_onnx.write_bytes(b"\x00garbage")
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--onnx", bad_onnx, "--out", out))
    assert str(bad_onnx) in line and "not an ONNX model" in line and not out.exists()
    # a dataset store where a prediction store is expected
    line = error_line(occ("map", "--pred", world["store"], "--out", tmp_path / "maps"))
    assert "not a prediction store" in line and not (tmp_path / "maps").exists()
    # a checkpoint for another K than the store it is verified on
    ck5 = save_checkpoint(tmp_path / "k5.pt", world["store"], frames=5)
    line = error_line(occ("export", "--checkpoint", ck5, "--out", tmp_path / "m.onnx", "--store", world["store"]))
    assert "K=5" in line and not (tmp_path / "m.onnx").exists()
    # a partial prediction of another net is not resumed with this one
    part = tmp_path / "q.zarr.partial"
    (part / "scenes").mkdir(parents=True)
    (part / "predict.json").write_text(json.dumps({"net": {"frames": 5}}))
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", world["ck"],
                          "--out", tmp_path / "q.zarr"))
    assert "another net" in line


def test_pred_store_of_another_schema(world, tmp_path):
    other = tmp_path / "other.zarr"
    shutil.copytree(world["pred"], other)
    zarr.open_group(str(other), mode="r+").attrs["pred_schema_version"] = 99
    with pytest.raises(StoreError, match=f"pred_schema_version 99, expected {PRED_SCHEMA_VERSION}"):
        open_pred(other)
    with pytest.raises(StoreError, match="pred_schema_version 99"):
        build_maps(other, tmp_path / "maps")
    assert not (tmp_path / "maps").exists()


def test_missing_radar_channel(world, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(world["root"], root, symlinks=True)
    t = root / VERSION
    cs = {c["token"]: c for c in json.loads((t / "calibrated_sensor.json").read_text())}
    sensors = {s["token"]: s["channel"] for s in json.loads((t / "sensor.json").read_text())}
    sd = json.loads((t / "sample_data.json").read_text())
    kept = [r for r in sd if sensors[cs[r["calibrated_sensor_token"]]["sensor_token"]] != "RADAR_BACK_LEFT"]
    assert len(kept) < len(sd)
    (t / "sample_data.json").write_text(json.dumps(kept))
    out = tmp_path / "p.zarr"
    line = error_line(occ("predict", "--dataroot", root, "--version", VERSION, "--checkpoint", world["ck"], "--out", out))
    assert "RADAR_BACK_LEFT" in line and not out.exists() and not (tmp_path / "p.zarr.partial").exists()


# ---------------------------------------------------------------- integrity (pred schema 2): checksums, manifest, verify

def _pred_chunk(store: Path, array: str, coords) -> Path:
    from labelgen.store import chunk_file
    return chunk_file(store, zarr.open_group(str(store), mode="r")[array], coords)


def _damage(f: Path, how: str) -> None:
    if how == "missing":
        f.unlink()
    elif how == "truncated":
        f.write_bytes(f.read_bytes()[:-7])
    else:  # one flipped bit, same size: only the checksum can tell
        b = bytearray(f.read_bytes())
        b[len(b) // 2] ^= 1 << 3
        f.write_bytes(bytes(b))


def test_pred_store_checksummed_with_a_manifest_and_verified(world):
    from labelgen.store import chunk_file
    g = open_pred(world["pred"])
    man = g.attrs["manifest"]
    arrays = {n: a for n, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}
    assert sorted(man) == sorted(arrays) and g.attrs["pred_schema_version"] == PRED_SCHEMA_VERSION == 2
    assert g["probs"].nchunks >= 2  # the damage tests below hit the second chunk
    for name, a in arrays.items():
        assert [type(c).__name__ for c in a.compressors][-1] == "Crc32cCodec", name
        assert len(man[name]) == a.nchunks  # all-fill chunks are written too
        for c, size in zip(np.ndindex(*a.cdata_shape), man[name]):
            assert chunk_file(world["pred"], a, c).stat().st_size == size
    res = occ("verify", "--store", world["pred"])
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"{world['pred']}: ok, {len(arrays)} arrays, {sum(map(len, man.values()))} chunks" in res.stdout


@pytest.mark.parametrize("how", ["missing", "truncated", "flipped"])
def test_verify_names_the_damaged_pred_chunk(world, tmp_path, how):
    s = tmp_path / "p.zarr"
    shutil.copytree(world["pred"], s)
    _damage(_pred_chunk(s, "probs", (1, 0, 0, 0)), how)  # rows 64-127
    res = occ("verify", "--store", s)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]
    damaged = [ln for ln in res.stderr.splitlines() if ln.startswith("damaged:")]
    assert len(damaged) == 1, res.stderr
    assert "array probs chunk c/1/0/0/0 (rows 64-127)" in damaged[0]
    assert {"missing": "missing", "truncated": "bytes, the manifest says", "flipped": "checksum mismatch"}[how] in damaged[0]
    assert "1 problem, 1 of" in res.stderr.splitlines()[-1] and "occ predict --overwrite" in res.stderr.splitlines()[-1]


def test_map_and_render_refuse_a_damaged_pred_store(world, tmp_path):
    """A missing or cut chunk is found by the manifest on open (a missing one would read back as
    zeros); a flipped bit by the crc32c of the read, through labelgen.store.read_array."""
    from occnet.deploy.render import render_scene
    s = tmp_path / "p.zarr"
    shutil.copytree(world["pred"], s)
    f = _pred_chunk(s, "probs", (0, 0, 0, 0))
    good = f.read_bytes()
    f.unlink()
    line = error_line(occ("map", "--pred", s, "--out", tmp_path / "maps"))
    assert f"{s}: array probs chunk c/0/0/0/0 (rows 0-63) is missing" in line
    assert "damaged" in line and "rerun `occ predict` with --overwrite" in line and not (tmp_path / "maps").exists()
    f.write_bytes(good[:-7])
    with pytest.raises(StoreError, match=r"probs chunk c/0/0/0/0 \(rows 0-63\) is \d+ bytes, the manifest says"):
        render_scene(s, None, tmp_path / "drive.mp4", max_frames=2)
    b = bytearray(good)
    b[len(b) // 2] ^= 1 << 3
    f.write_bytes(bytes(b))
    open_pred(s)  # same size: the open check passes, the read fails its checksum
    with pytest.raises(StoreError, match=r"a chunk of probs cannot be decoded.*checksum.*damaged"):
        build_maps(s, tmp_path / "maps2", ("net",))
    with pytest.raises(StoreError, match=r"a chunk of probs cannot be decoded"):
        render_scene(s, None, tmp_path / "drive.mp4", max_frames=2)
    assert not (tmp_path / "drive.mp4").exists()


def test_pred_schema_1_says_how_to_rewrite(world, tmp_path):
    s = tmp_path / "old.zarr"
    shutil.copytree(world["pred"], s)
    zarr.open_group(str(s), mode="r+").attrs["pred_schema_version"] = 1
    for args in (["map", "--pred", s, "--out", tmp_path / "maps"], ["verify", "--store", s]):
        line = error_line(occ(*args))
        assert f"{s}: pred_schema_version 1, expected {PRED_SCHEMA_VERSION}" in line
        assert "rerun `occ predict` with --overwrite" in line


# ---------------------------------------------------------------- writer lock and stale temporaries

@pytest.fixture()
def lock_env(tmp_path, monkeypatch):
    locks = tmp_path / "locks"  # this test's own lock folder (as tests/test_reliability.py)
    monkeypatch.setenv("OCC_LOCK_DIR", str(locks))
    return {**os.environ, "OCC_LOCK_DIR": str(locks), "OMP_NUM_THREADS": "1"}


def test_second_predict_into_the_same_out_exits_2(world, lock_env, tmp_path):
    out = tmp_path / "p.zarr"
    h = holder(lock_env, out)  # a live process holding out's writer lock, as a running predict does
    try:
        res = subprocess.run([sys.executable, "-m", "cli", "predict", "--dataroot", str(world["root"]), "--version",
                              VERSION, "--checkpoint", str(world["ck"]), "--out", str(out)], cwd=REPO, env=lock_env,
                             capture_output=True, text=True, timeout=180)
        line = error_line(res)
        assert str(out) in line and f"being written by process {h.pid}" in line
        assert not out.exists() and not (tmp_path / "p.zarr.partial").exists()
    finally:
        stop(h)


def test_predict_rerun_removes_its_killed_runs_temporaries(world, lock_env, tmp_path):
    """Temporaries of dead writers go (a half-staged scene, a half-written run record, a half-moved old
    store); a live writer's, another output's and plain files stay. A dead pid's lock file is taken over."""
    from labelgen.common.locks import lock_path
    out = tmp_path / "p.zarr"
    staging = tmp_path / "p.zarr.partial" / "scenes"
    live = subprocess.Popen(["sleep", "60"])
    try:
        dead = dead_pid()
        in_staging = plant_temporaries(staging, "00000.chunks", live.pid, dead)
        record = plant_temporaries(staging.parent, "predict.json", live.pid, dead)
        beside = plant_temporaries(tmp_path, "p.zarr", live.pid, dead)
        lock_path(out).parent.mkdir(parents=True, exist_ok=True)
        lock_path(out).write_text(f"{dead} {out}\n")  # left by a killed predict
        seen = []

        def at_start(total, done):  # after the cleanup, before any work (the .partial goes once the store is in place)
            assert not in_staging["dead"].exists() and not in_staging["other"].exists()  # staging is this run's alone
            assert in_staging["live"].exists() and in_staging["plain"].exists()
            for made in (record, beside):
                assert not made["dead"].exists()
                assert made["live"].exists() and made["other"].exists() and made["plain"].exists()
            seen.append(done)
        first = open_store(world["store"]).attrs["scenes"][0]
        predict(world["root"], VERSION, out, checkpoint=world["ck"], scenes=[first], on_start=at_start)
        assert seen == [0] and open_pred(out).attrs["scenes"] == [first] and not lock_path(out).exists()
        assert beside["live"].exists() and beside["other"].exists() and beside["plain"].exists()
    finally:
        stop(live)


# ---------------------------------------------------------------- analytic scene: the mapper on a perfect sensor

WALL_X = (35.0, 36.4)       # m, global; spans y in [-15, 15]
PILLAR, PILLAR_R = np.array([20.0, 0.0]), 1.5


def _poses(n=26):
    """A weaving ego: x 0 -> 10 m, y = 0.5 sin(x), heading along the path; sensor = ego frame."""
    out = []
    for x in np.linspace(0.0, 10.0, n):
        y, dy = 0.5 * math.sin(x), 0.5 * math.cos(x)
        h = math.atan2(dy, 1.0)
        p = np.eye(4)
        p[:2, :2] = [[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]]
        p[:2, 3] = (x, y)
        out.append(p)
    return np.array(out)


def _world_obstacle(gxy):
    wall = (gxy[..., 0] >= WALL_X[0]) & (gxy[..., 0] <= WALL_X[1]) & (np.abs(gxy[..., 1]) <= 15)
    return wall | (np.hypot(gxy[..., 0] - PILLAR[0], gxy[..., 1] - PILLAR[1]) <= PILLAR_R)


def _seg_dist(p, a, b):
    """Distance of point p (2,) to segments a (N, 2) -> b (M, 2) (all pairs) -> (N, M)."""
    d = b[None] - a[:, None]
    t = np.clip(((p - a[:, None]) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(a[:, None] + t[..., None] * d - p, axis=-1)


def test_reference_map_of_an_analytic_scene():
    sgrid = GridSpec(0.0, 40.0, -12.0, 12.0, 0.4)
    poses = _poses()
    xs, ys = sgrid.cell_centers()
    frames = []
    for p in poses:  # the perfect sensor: obstacles at cell centres, labelgen's ray trace from the sensor
        gxy = np.stack([xs, ys], -1) @ p[:2, :2].T + p[:2, 3]
        frames.append(raytrace(_world_obstacle(gxy).astype(np.uint8), sgrid.origin_cell()))
    mgrid = map_grid(poses, sgrid, 0.2)
    m = Mapper(mgrid, sgrid, MapParams(res=0.2))
    for f, p in zip(frames, poses):
        m.add(f, p)
    cls = m.classes()
    cx, cy = mgrid.cell_centers()
    # wall: its inside by more than half a sensor cell's diagonal, away from the pillar's shadow on it
    wall = (cx >= WALL_X[0] + 0.3) & (cx <= WALL_X[1] - 0.3) & (np.abs(cy) >= 4) & (np.abs(cy) <= 8)
    # road in front: between the path and the pillar, clear of the pillar
    road = (cx >= 12) & (cx <= 17) & (np.abs(cy) <= 4)
    # shadow: cells whose line of sight from every pose crosses the pillar shrunk by 0.6 m (rasterisation)
    ego = poses[:, :2, 3]
    cand = (cx > PILLAR[0] + PILLAR_R) & (cx < WALL_X[0] - 0.5) & (np.abs(cy) < 4)
    pts = np.stack([cx[cand], cy[cand]], -1)
    shadowed = (_seg_dist(PILLAR, ego, pts) < PILLAR_R - 0.6).all(0)
    shadow = np.zeros_like(cand)
    shadow[np.flatnonzero(cand.ravel())[shadowed] // cand.shape[1], np.flatnonzero(cand.ravel())[shadowed] % cand.shape[1]] = True
    for name, region, want in (("wall", wall, OCCUPIED), ("road", road, FREE), ("shadow", shadow, UNOBSERVED)):
        assert region.sum() >= 50, name
        assert (cls[region] == want).mean() >= 0.95, (name, (cls[region] == want).mean())


@pytest.mark.slow
def test_onnx_int8_export_reports_test_miou_and_predicts(world, tmp_path):
    from occnet.deploy.export import export_onnx
    from occnet.deploy.backends import OnnxBackend
    store = tmp_path / "split.zarr"  # one train scene to calibrate on, one test scene to score
    build_dataset(world["root"], VERSION, store, BuildConfig(frames=(K,), stride=1, val_fraction=0.0, test_fraction=0.5))
    model = tmp_path / "int8.onnx"
    r = export_onnx(world["ck"], model, store=store, quantize="int8")
    assert r["quantize"] == "int8" and r["calibration_frames"] > 0 and r["miou_frames"] > 0
    assert 0.0 <= r["miou_int8"] <= 1.0 and r["miou_change"] == r["miou_int8"] - r["miou_float32"]
    from occnet.deploy.export import onnx_miou, verification_inputs  # its one pass scores as a pass of its own
    xt, lt = verification_inputs(store, K, OnnxBackend(model).grid, max_frames=None, labels=True, fallback=False)
    assert onnx_miou(OnnxBackend(model), xt, lt) == r["miou_int8"] and len(xt) == r["miou_frames"]
    ob = OnnxBackend(model, threads=1)
    assert ob.identity["quantize"] == "int8"
    assert any(n.op_type == "QuantizeLinear" for n in __import__("onnx").load(str(model)).graph.node)
    out = tmp_path / "pred.zarr"
    predict(world["root"], VERSION, out, onnx=model)
    assert np.array_equal(open_pred(out)["inputs"][:], open_pred(world["pred"])["inputs"][:])
    # the test store of the fixture has no train split: calibrating there is refused, not done on the test frames
    with pytest.raises(ConfigError, match="no train or val frames to calibrate int8"):
        export_onnx(world["ck"], tmp_path / "x.onnx", store=world["store"], quantize="int8")
    with pytest.raises(ConfigError, match="^quantize 'int4'"):
        export_onnx(world["ck"], tmp_path / "y.onnx", quantize="int4")


# ---------------------------------------------------------------- fusion, calibration, ROS maps, windows

def test_streaming_fusion_equals_batch_classes_fusion(world, tmp_path):
    """build_maps fuses frame by frame as they come (fuse_stream); with --fusion classes its maps are
    exactly the batch fusion of every frame's class grid in time order."""
    from occnet.deploy.fusion import fuse, time_order
    from occnet.deploy.mapping import scene_classes
    from occnet.deploy.pred_store import scene_slices
    out = tmp_path / "maps"
    models = ("net", "delta", "gaussian", "raytrace")
    build_maps(world["pred"], out, models, MapParams(res=0.4), fusion="classes")
    g = open_pred(world["pred"])
    sgrid = GridSpec.from_dict(g.attrs["grid"])
    for name, rows in scene_slices(g).items():
        poses = g["frames/pose"][rows]
        order = time_order(g["frames/timestamp"][rows], g["frames/channel"][rows])
        mg = map_grid(poses, sgrid, 0.4)
        for m in models:
            batch = fuse(scene_classes(g, rows, m)[order], poses[order], mg, sgrid, MapParams(res=0.4))
            z = np.load(out / name / f"{m}.npz")
            assert np.array_equal(z["logodds"], batch.lo) and np.array_equal(z["classes"], batch.classes()), (name, m)
    # --scenes N: the first N scenes of the prediction store, the same maps
    first = next(iter(scene_slices(g)))
    build_maps(world["pred"], tmp_path / "one", ("net",), MapParams(res=0.4), fusion="classes", scenes=1)
    assert sorted(p.name for p in (tmp_path / "one").iterdir() if p.is_dir()) == [first]
    assert np.array_equal(np.load(tmp_path / "one" / first / "net.npz")["logodds"], np.load(out / first / "net.npz")["logodds"])


def test_probabilistic_maps_scores_and_ros_export(world, tmp_path):
    from occnet.deploy.mapping import fusion_benchmark
    from occnet.deploy.map_output import read_ros_map
    out = tmp_path / "maps"
    s = build_maps(world["pred"], out, ("net", "gaussian", "raytrace"), MapParams(res=0.4, visibility="gated"), store=world["store"],
                   export=("ros",))
    assert s["fusion"] == "probabilistic"
    ev = json.loads((out / "map_eval.json").read_text())
    for m, r in ev["models"].items():
        for key in ("miou", "false_free_share", "occupied_recall", "miou3"):
            assert key in r and (r[key] is None or 0.0 <= r[key] <= 1.0), (m, key)
        assert r["cells3"] >= r["cells"] or r["cells3"] > 0
    name = next(iter(s["scenes"]))
    for m in ("net", "gaussian", "raytrace", "reference"):
        z = np.load(out / name / f"{m}.npz")
        cls, meta = read_ros_map(out / name / f"{m}.yaml")
        assert np.array_equal(cls, z["classes"]), m
        x0, y0, res = z["grid"]
        assert meta["origin"] == [x0, y0, 0.0] and meta["resolution"] == res
    b = fusion_benchmark(world["pred"], "net", "probabilistic")
    assert b["frames"] > 0 and b["frames_per_s"] > 0 and b["visibility"] == "none"
    for m, r in ev["models"].items():  # where the free space is claimed: bands and the free PR curve
        assert set(r["bands"]) == {"0-10", "10-20", "20-40", "40+"}, m
        assert sum(v["map_free"] for v in r["bands"].values()) == r["map_free_cells"], m
        assert len(r["free_pr"]["precision"]) == len(r["free_pr"]["thresholds"]) == len(r["free_pr"]["recall"])
    assert (out / "free_pr.png").stat().st_size > 0


def test_gated_net_map_claims_a_subset_of_the_ungated_free_space(world, tmp_path):
    """Gating only scales p_free down, so every update is at least the ungated one and (the clamp being
    monotone) every gated log-odds is at least the ungated: its free cells (below gated_free_thresh) are
    a subset of the ungated map's cells below that threshold, its occupied cells a superset; the
    baselines' maps do not change."""
    outs = {}
    for vis in ("gated", "none"):
        outs[vis] = tmp_path / vis
        build_maps(world["pred"], outs[vis], ("net", "gaussian", "raytrace"), MapParams(res=0.4, visibility=vis),
                   store=world["store"])
    for name in json.loads((outs["none"] / "maps.json").read_text())["scenes"]:
        g, n = (np.load(outs[v] / name / "net.npz") for v in ("gated", "none"))
        assert (g["logodds"] >= n["logodds"]).all() and (g["logodds"] > n["logodds"]).any()
        assert not ((g["classes"] == FREE) & ~(n["logodds"] < MapParams().thresholds(gated=True)[0])).any()
        assert not ((n["classes"] == OCCUPIED) & (g["classes"] != OCCUPIED)).any()
        for m in ("gaussian", "raytrace"):
            a, b = (np.load(outs[v] / name / f"{m}.npz") for v in ("gated", "none"))
            assert a["logodds"].tobytes() == b["logodds"].tobytes(), m


def test_map_bad_inputs_one_line(world, tmp_path):
    from labelgen.common.errors import DataError
    # a prediction store of another grid than the reference store
    other = tmp_path / "other.zarr"
    shutil.copytree(world["pred"], other)
    gr = dict(open_pred(other).attrs["grid"])
    gr["x_max"] = gr["x_max"] + 2 * gr["res"]
    zarr.open_group(str(other), mode="r+").attrs["grid"] = gr
    with pytest.raises(StoreError, match=r"probs is \(\d+, \d+\) cells per frame but the store's grid") as e:
        build_maps(other, tmp_path / "m1")
    assert "\n" not in str(e.value) and not (tmp_path / "m1").exists()
    # ISM parameters chosen for another K
    f = tmp_path / "delta_k7.json"
    f.write_text(json.dumps({"K": 7, "params": {"ism": "delta", "l_occ": 1.0, "l_free": -0.5, "tau_occ": 0.1,
                                                "tau_free": -0.1, "sigma_r": None, "sigma_theta_deg": None}}))
    with pytest.raises(DataError, match=r"chosen for K=7, not the K=3") as e:
        build_maps(world["pred"], tmp_path / "m2", ("delta",), ism_params=f)
    assert "\n" not in str(e.value)
    line = error_line(occ("map", "--pred", world["pred"], "--out", tmp_path / "m3", "--models", "delta", "--ism-params", f))
    assert "K=7" in line and not (tmp_path / "m3" / "maps.json").exists()


def test_window_mismatch_refused_in_one_line(world, tmp_path):
    out = tmp_path / "p.zarr"
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", world["ck"],
                          "--sweeps", "keyframes", "--out", out))
    assert "K=3 sweeps (keyframes)" in line and "--allow-window-mismatch" in line and "2x" in line
    assert "--window" not in line  # no such flag (the line began '--window: K=3 ...')
    assert not out.exists()


@pytest.mark.slow
def test_calibrate_split_reports_only_and_refuses_an_existing_out(world, tmp_path):
    """occ calibrate --store S --split test (was --evaluate-on S): ECE of the checkpoint's temperature,
    nothing fit; its --out is replaced only with --overwrite; --split needs --store."""
    from occnet.learn.calibration import calibrate
    from labelgen.fake_store import make_fake_store
    store = make_fake_store(tmp_path / "f.zarr", n_frames=60, frames=(K,), grid=GridSpec.from_dict(
        open_store(world["store"]).attrs["grid"]))
    (tmp_path / "run").mkdir()
    ck = save_checkpoint(tmp_path / "run" / "best.pt", store)
    calibrate(ck, max_frames=8, max_cells=50_000)
    before = ck.read_bytes()
    out = tmp_path / "cal" / "k_test"
    args = ("calibrate", "--checkpoint", ck, "--store", store, "--split", "test", "--out", out, "--max-frames", 8)
    res = occ(*args)
    assert res.returncode == 0, res.stderr[-2000:]
    assert out.with_suffix(".json").exists() and out.with_suffix(".png").stat().st_size > 0 and ck.read_bytes() == before
    line = error_line(occ(*args))
    assert str(out.with_suffix(".json")) in line and "--overwrite" in line
    assert occ(*args, "--overwrite").returncode == 0
    assert "pass --store" in error_line(occ("calibrate", "--checkpoint", ck, "--split", "test"))
    assert "--store STORE --split SPLIT" in error_line(occ("calibrate", "--checkpoint", ck, "--evaluate-on", store))


@pytest.mark.slow
def test_calibrate_checkpoint_onnx_and_mismatch(world, tmp_path):
    import torch
    from occnet.learn.calibration import calibrate
    from occnet.learn.checkpoint import save_checkpoint as save_ck
    from occnet.deploy.export import export_onnx
    from labelgen.fake_store import make_fake_store
    from occnet.deploy.backends import OnnxBackend, TorchBackend
    store = make_fake_store(tmp_path / "f.zarr", n_frames=60, frames=(K,), grid=GridSpec.from_dict(
        open_store(world["store"]).attrs["grid"]))
    (tmp_path / "run").mkdir()
    ck = save_checkpoint(tmp_path / "run" / "best.pt", store)
    (tmp_path / "run" / "config.json").write_text(json.dumps({"frames": K}))
    r = calibrate(ck, max_frames=8, max_cells=50_000)
    t = r["calibration"]["temperature"]
    assert t > 0 and r["calibration"]["fit_split"] == "val" and r["calibration"]["nll_after"] <= r["calibration"]["nll_before"]
    assert "test" in r["ece"] and (tmp_path / "run" / "reliability.png").stat().st_size > 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["calibration"]["temperature"] == t
    raw = torch.load(ck, map_location="cpu", weights_only=True)  # a plain dict: loads without pickled code
    assert raw["calibration"]["temperature"] == t
    tb = TorchBackend(ck, device="cpu")
    x = open_store(store)[f"inputs/k{K}"][:4]
    with torch.no_grad():
        z = tb.model(torch.from_numpy(x).float().unsqueeze(1))
    assert np.allclose(tb.probs(x), torch.softmax(z / t, 1).numpy(), atol=1e-6)
    onnx_path = tmp_path / "m.onnx"
    export_onnx(ck, onnx_path, store=store, max_frames=8)
    ob = OnnxBackend(onnx_path)
    assert ob.temperature == pytest.approx(t) and np.abs(ob.probs(x) - tb.probs(x)).max() < 1e-4
    # a calibration.json of other weights, and a checkpoint whose calibration is not its own
    ck2 = save_checkpoint(tmp_path / "other.pt", store, seed=1)
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint", ck2,
                          "--calibration", tmp_path / "run" / "calibration.json", "--out", tmp_path / "p.zarr"))
    assert "calibration does not match its checkpoint" in line and "calibration.json" in line
    bad = torch.load(ck, map_location="cpu", weights_only=True)
    bad["calibration"]["checkpoint_digest"] = "0" * 64
    save_ck({k: v for k, v in bad.items() if k != "digest"}, tmp_path / "bad.pt")
    line = error_line(occ("predict", "--dataroot", world["root"], "--version", VERSION, "--checkpoint",
                          tmp_path / "bad.pt", "--out", tmp_path / "p.zarr"))
    assert "calibration does not match its checkpoint" in line and not (tmp_path / "p.zarr").exists()


def test_map_reads_the_val_chosen_gate_and_refuses_a_bad_one(world, tmp_path):
    gate = {"visibility": "gated", "blocker": "hard", "blocker_p_occ": 0.9, "gated_evidence": "all", "gated_free_thresh": 0.3}
    f = tmp_path / "gate.json"
    f.write_text(json.dumps({"gate": gate}))
    out = tmp_path / "maps"
    r = occ("map", "--pred", world["pred"], "--out", out, "--res", 0.4, "--visibility", "gated", "--gate-params", f)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "maps.json").read_text())
    assert {k: s["params"][k] for k in gate} == gate and s["gate_params"] == str(f)
    lib = tmp_path / "lib"
    build_maps(world["pred"], lib, ("net",), MapParams(res=0.4, **gate))
    for name in s["scenes"]:
        a, b = (np.load(d / name / "net.npz") for d in (out, lib))
        assert np.array_equal(a["logodds"], b["logodds"]) and np.array_equal(a["classes"], b["classes"]), name
    f.write_text('{"gate": {"visibility": "gated", "blocker": "hard"')
    line = error_line(occ("map", "--pred", world["pred"], "--out", tmp_path / "m2", "--visibility", "gated",
                          "--gate-params", f))
    assert "gate.json" in line and str(f) in line and not (tmp_path / "m2" / "maps.json").exists()
    with pytest.raises(ConfigError, match="only with --visibility gated"):
        build_maps(world["pred"], tmp_path / "m3", ("net",), MapParams(res=0.4), gate_params=tmp_path / "lib")


def test_occ_map_gates_the_net_by_default_and_classes_fusion_has_nothing_to_gate(world, tmp_path):
    """`occ map` without --visibility: the gated map at MapParams' gate (make all's K = 20 net's val choice),
    equal to build_maps with visibility "gated"; --fusion classes records visibility none."""
    out = tmp_path / "maps"
    r = occ("map", "--pred", world["pred"], "--out", out, "--res", 0.4)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "maps.json").read_text())
    gate = {"visibility": "gated", "blocker": "hard", "blocker_p_occ": 0.5, "gated_evidence": "free",
            "gated_free_thresh": 0.4}
    assert {k: s["params"][k] for k in gate} == gate
    lib, plain = tmp_path / "lib", tmp_path / "plain"
    build_maps(world["pred"], lib, ("net",), MapParams(res=0.4, visibility="gated"))
    build_maps(world["pred"], plain, ("net",), MapParams(res=0.4))
    name = s["scenes"] and next(iter(s["scenes"]))
    a, b, c = (np.load(d / name / "net.npz") for d in (out, lib, plain))
    assert np.array_equal(a["logodds"], b["logodds"]) and not np.array_equal(a["logodds"], c["logodds"])
    r = occ("map", "--pred", world["pred"], "--out", tmp_path / "cls", "--res", 0.4, "--fusion", "classes")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((tmp_path / "cls" / "maps.json").read_text())["params"]["visibility"] == "none"


def test_map_refuses_a_cell_size_too_fine_before_writing(world, tmp_path):
    """--res 1e-6 asked numpy for a map of 10^13 cells (a MemoryError traceback); now one line naming --res and
    the least cell size that fits, before --out is made."""
    out = tmp_path / "m"
    line = error_line(occ("map", "--pred", world["pred"], "--out", out, "--res", 1e-6))
    assert line.startswith("error: --res 1e-06: the map of ") and "expected a cell size of at least" in line, line
    assert not out.exists()


def test_the_gate_is_chosen_on_val_scenes_only(world, tmp_path):
    """--choose-gate refuses test scenes; on a val split its gate.json holds the row the criterion picks and
    the maps it writes are those of that gate (gate.json read back by --gate-params gives the same maps)."""
    from occnet.deploy.gate import FREE_THRESH_GRID, GATE_CANDIDATES, GATE_FIELDS, select_operating_point, worst_slack
    with pytest.raises(StoreError, match="not in the val split"):
        build_maps(world["pred"], tmp_path / "m0", ("net",), MapParams(res=0.4), store=world["store"], choose_gate=True)
    store = tmp_path / "split.zarr"
    build_dataset(world["root"], VERSION, store, BuildConfig(frames=(K,), stride=1, val_fraction=0.45, test_fraction=0.45))
    pred = tmp_path / "val.zarr"
    predict(world["root"], VERSION, pred, checkpoint=world["ck"], scenes=open_store(store).attrs["split"]["val"])
    out = tmp_path / "val-maps"
    s = build_maps(pred, out, ("net", "gaussian"), MapParams(res=0.4), store=store, choose_gate=True)
    gj = json.loads((out / "gate.json").read_text())
    i = select_operating_point(gj["rows"], gj["bar"])
    assert gj["bar"]["miou"] == max(gj["baselines"][b]["miou"] for b in ("delta", "gaussian", "raytrace"))
    assert gj["chosen"] == gj["rows"][i] and len(gj["rows"]) == len(GATE_CANDIDATES) * len(FREE_THRESH_GRID)
    assert [r["slack"] for r in gj["rows"]] == [worst_slack(r, gj["bar"]) for r in gj["rows"]]
    assert {k: gj["gate"][k] for k in GATE_FIELDS[1:]} == {k: gj["rows"][i][k] for k in GATE_FIELDS[1:]}
    assert gj["meets_bar"] == (round(gj["rows"][i]["shortfall"], 12) == 0.0)
    assert all((r["shortfall"] == 0.0) == (r["slack"] >= 0.0) for r in gj["rows"])
    assert {k: s["params"][k] for k in GATE_FIELDS} == gj["gate"]
    ev = json.loads((out / "map_eval.json").read_text())["models"]["net"]
    assert ev["miou"] == pytest.approx(gj["chosen"]["miou"]) and ev["false_free_share"] == pytest.approx(gj["chosen"]["false_free_share"])
    again = tmp_path / "again"  # the maps --choose-gate writes are those a fusion at its gate.json makes
    build_maps(pred, again, ("net", "gaussian"), MapParams(res=0.4, visibility="gated"), store=store, gate_params=out)
    for name in s["scenes"]:
        for m in ("net", "gaussian", "reference"):
            a, b = (np.load(d / name / f"{m}.npz") for d in (out, again))
            assert np.array_equal(a["logodds"], b["logodds"]) and np.array_equal(a["classes"], b["classes"]), (name, m)


def test_the_inference_bench_clocks_functions_that_predict_calls():
    # bench/predict.py's stage clock wraps each STAGES function in the module where predict's call finds it; a function
    # that moved module stops the bench with an AttributeError (as once after a merge)
    code = ("import importlib, bench.predict as b\n"
            "for name, where in b.STAGES.items():\n"
            "    for mod, attr in where:\n"
            "        mod, _, cls = mod.partition(':')\n"
            "        owner = importlib.import_module(mod)\n"
            "        owner = getattr(owner, cls) if cls else owner\n"
            "        assert callable(getattr(owner, attr, None)), (name, mod, cls, attr)\n"
            "print(sum(len(w) for w in b.STAGES.values()))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout) == 13  # every stage was checked


def test_occ_export_writes_float32_by_default(world, tmp_path):
    # the default preset's depthwise convs run slower in onnxruntime's int8 than in float32: float32 unless asked
    onnx = pytest.importorskip("onnx")
    model = tmp_path / "m.onnx"
    res = occ("export", "--checkpoint", world["ck"], "--out", model, "--store", world["store"])
    assert res.returncode == 0, res.stderr[-2000:]
    text = res.stdout + res.stderr  # the report line goes to the console (stderr)
    assert "int8" not in text and "max abs probability difference" in text
    assert not any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in onnx.load(str(model)).graph.node)
