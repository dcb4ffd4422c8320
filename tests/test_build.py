"""labelgen.build / labelgen.store / `occ build-dataset` on the real scene-0916 and on a 3-scene dataroot.

The 3-scene dataroot is cut from scene-0916: three overlapping windows of 15 keyframes, each a
scene of its own with new tokens (scene, sample, sample_data, sample_annotation, instance), the
sensor files symlinked. Builds with several scenes exercise the split, worker-count determinism
and resume after a real SIGKILL of the CLI.
"""
from __future__ import annotations

import hashlib
from collections import Counter
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from labelgen.build import BuildConfig, assign_split, build_dataset, validate_config
from labelgen.common.errors import ConfigError
from labelgen.grid import DEFAULT_GRID, LABEL_CODES, RADAR_CHANNELS
from labelgen.lidar_gt import LabelParams, aggregate_scene, label_frame
from labelgen.nuscenes_io import DataError, NuScenesIndex, read_radar
from labelgen.radar_input import RadarParams, keep_mask, rasterize
from labelgen.store import SCHEMA_VERSION, open_store, token_str
from realdata import REAL

REPO = Path(__file__).resolve().parent.parent
VERSION = "v1.0-mini"
SCENE = "scene-0916"
H, W = DEFAULT_GRID.shape



# ---------------------------------------------------------------- helpers

def occ(*args, timeout=120, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=env)


def error_line(res: subprocess.CompletedProcess) -> str:
    """The CLI's user error: exit 2, no traceback, one line `error: ...` last on stderr."""
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    errs = [ln for ln in lines if ln.startswith("error:")]
    assert len(errs) == 1 and lines[-1] == errs[0], res.stderr
    return errs[0]


def store_arrays(path) -> dict:
    g = zarr.open_group(str(path), mode="r")
    return {name: a[...] for name, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}


def assert_stores_equal(a, b):
    xa, xb = store_arrays(a), store_arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and xa[k].shape == xb[k].shape, k
        assert np.array_equal(xa[k], xb[k]), k
    assert zarr.open_group(str(a), mode="r").attrs.asdict() == zarr.open_group(str(b), mode="r").attrs.asdict()


def tree_digest(path: Path) -> dict:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def real_index():
    return NuScenesIndex(REAL, VERSION)


@pytest.fixture(scope="module")
def real_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "store.zarr"
    cfg = BuildConfig(frames=(1, 5, 20), split_by="test")
    summary = build_dataset(REAL, VERSION, out, cfg)
    return out, cfg, summary


# ---------------------------------------------------------------- schema

EXPECTED_ARRAYS = {
    "labels": ((H, W), "uint8"), "inputs/k1": ((H, W), "uint8"), "inputs/k5": ((H, W), "uint8"),
    "inputs/k20": ((H, W), "uint8"), "frames/scene": ((), "int32"), "frames/channel": ((), "uint8"),
    "frames/token": ((32,), "uint8"), "frames/timestamp": ((), "int64"), "frames/split": ((), "uint8"),
    "frames/pose": ((4, 4), "float64"), "points/xy": ((2,), "float32"), "points/sensor_xy": ((2,), "float32"),
    "points/rcs": ((), "float32"), "points/v": ((2,), "float32"), "points/age": ((), "uint8"),
    "points/radar": ((), "uint8"),
}


def test_store_schema(real_store):
    out, cfg, summary = real_store
    g = open_store(out)
    arrays = {n: a for n, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}
    assert sorted(arrays) == sorted(list(EXPECTED_ARRAYS) + ["points/offsets"])
    a = g.attrs.asdict()
    n, m = a["n_frames"], a["n_points"]
    assert n == 10 == summary["frames"]        # 41 keyframes per radar, windows of 20: targets 19 and 39
    assert m > 0
    for name, (tail, dt) in EXPECTED_ARRAYS.items():
        arr = arrays[name]
        lead = m if name.startswith("points/") else n
        assert arr.shape == (lead, *tail) and arr.dtype == np.dtype(dt), name
    assert arrays["points/offsets"].shape == (n + 1,) and arrays["points/offsets"].dtype == np.int64
    for name in ("labels", "inputs/k1", "inputs/k5", "inputs/k20"):
        assert arrays[name].chunks == (64, H, W)
        assert "zstd" in str(arrays[name].compressors[0].cname)
    assert set(a) >= {"schema_version", "grid", "label_codes", "class_names", "frames", "stride", "channels", "scenes",
                      "split", "split_mode", "seed", "excluded", "labelgen", "radar_input", "dataroot", "version",
                      "package_version", "complete"}
    assert a["schema_version"] == SCHEMA_VERSION == 2
    assert a["grid"] == DEFAULT_GRID.to_dict() and a["grid"] == {"x_min": 0.0, "x_max": 86.0, "y_min": -10.0,
                                                                 "y_max": 10.0, "res": 0.4}
    assert a["label_codes"] == LABEL_CODES == {"free": 0, "occupied": 1, "unobserved": 2, "ignore": 255}
    assert a["class_names"] == ["free", "occupied", "unobserved"]
    assert a["frames"] == [1, 5, 20] and a["stride"] == 20
    assert a["channels"] == list(RADAR_CHANNELS)
    assert a["scenes"] == [SCENE]
    assert a["split"] == {"train": [], "val": [], "test": [SCENE]} and a["split_mode"] == "test"
    assert a["seed"] == 0 and a["excluded"] == {}
    assert a["labelgen"] == LabelParams().to_dict()
    assert a["radar_input"] == {**RadarParams().to_dict(), "input_radars": "self"}
    assert a["dataroot"] == str(REAL.resolve()) and a["version"] == VERSION
    assert a["complete"] is True
    assert not Path(str(out) + ".partial").exists()       # staging is cleaned up


def test_store_frames_match_the_scene(real_store, real_index):
    out, cfg, _ = real_store
    g = open_store(out)
    scene = real_index.scene(SCENE)
    chan, tok, ts, pose = (g[f"frames/{k}"][:] for k in ("channel", "token", "timestamp", "pose"))
    assert chan.tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]     # scene, channel, time order
    assert (g["frames/scene"][:] == 0).all() and (g["frames/split"][:] == 2).all()
    for f in range(10):
        sw = scene.sweeps[RADAR_CHANNELS[chan[f]]][[19, 39][f % 2]]
        assert token_str(tok[f]) == sw.token and ts[f] == sw.timestamp
        assert np.array_equal(pose[f], sw.sensor_to_global)


def test_store_labels_equal_label_frame(real_store, real_index):
    out, _, _ = real_store
    g = open_store(out)
    agg = aggregate_scene(real_index.scene(SCENE))
    labels, pose = g["labels"][:], g["frames/pose"][:]
    for f in range(len(labels)):
        assert np.array_equal(labels[f], label_frame(agg, pose[f])), f
    codes = set(np.unique(labels).tolist())
    assert codes == {0, 1, 2, 255}


def test_points_offsets_and_inputs(real_store, real_index):
    out, _, _ = real_store
    g = open_store(out)
    off = g["points/offsets"][:]
    xy, age, radar, sxy = (g[f"points/{k}"][:] for k in ("xy", "age", "radar", "sensor_xy"))
    chan = g["frames/channel"][:]
    assert off[0] == 0 and (np.diff(off) >= 0).all() and off[-1] == len(xy) == g.attrs["n_points"]
    scene = real_index.scene(SCENE)
    for f in range(len(off) - 1):
        a, b = off[f], off[f + 1]
        assert b > a
        ag = age[a:b]
        assert (ag < 20).all() and (np.diff(ag.astype(int)) <= 0).all()      # oldest sweep first
        assert (radar[a:b] == chan[f]).all()                                   # input_radars self
        for k in (1, 5, 20):
            assert np.array_equal(g[f"inputs/k{k}"][f], rasterize(xy[a:b][ag < k])), (f, k)
        # the target sweep's own clusters: filtered, untouched, at the sensor origin
        sw = scene.sweeps[RADAR_CHANNELS[chan[f]]][[19, 39][f % 2]]
        raw = read_radar(sw.path)
        own = raw[keep_mask(raw, RadarParams())]
        np.testing.assert_allclose(xy[a:b][ag == 0], own[:, :2], atol=1e-5)
        np.testing.assert_allclose(sxy[a:b][ag == 0], 0.0, atol=1e-5)
        # older sweeps were seen from where the radar was then: behind the target sensor (ego drives forward)
    k1, k5, k20 = (g[f"inputs/k{k}"][:] for k in (1, 5, 20))
    assert (k1 <= k5).all() and (k5 <= k20).all() and k1.sum() < k5.sum() < k20.sum()
    assert set(np.unique(k20).tolist()) <= {0, 1}


def test_every_k_shares_frames_and_labels(real_store, tmp_path):
    out, _, _ = real_store
    single = tmp_path / "k20.zarr"
    build_dataset(REAL, VERSION, single, BuildConfig(frames=(20,), split_by="test"))
    a, b = store_arrays(out), store_arrays(single)
    assert sorted(b) == sorted(k for k in a if k not in ("inputs/k1", "inputs/k5"))
    for k in b:
        assert np.array_equal(a[k], b[k]), k
    ga = zarr.open_group(str(out), mode="r")
    assert [n for n, x in ga.members() if isinstance(x, zarr.Array)] == ["labels"]   # one labels array


def test_input_radars_all(real_store, tmp_path):
    out, _, _ = real_store
    allr = tmp_path / "all.zarr"
    build_dataset(REAL, VERSION, allr, BuildConfig(frames=(1, 5, 20), split_by="test", input_radars="all"))
    gs, ga = open_store(out), open_store(allr)
    assert ga.attrs["radar_input"]["input_radars"] == "all"
    assert np.array_equal(gs["labels"][:], ga["labels"][:])
    assert np.array_equal(gs["frames/token"][:], ga["frames/token"][:])
    os_, oa = gs["points/offsets"][:], ga["points/offsets"][:]
    assert (np.diff(oa) >= np.diff(os_)).all() and oa[-1] > os_[-1]
    chan = ga["frames/channel"][:]
    xs, xa = gs["points/xy"][:], ga["points/xy"][:]
    ags, aga, ra = gs["points/age"][:], ga["points/age"][:], ga["points/radar"][:]
    for f in range(len(chan)):
        s, a = slice(os_[f], os_[f + 1]), slice(oa[f], oa[f + 1])
        assert len(set(ra[a].tolist())) > 1                       # other radars contribute
        assert (np.diff(aga[a].astype(int)) <= 0).all() and (aga[a] < 20).all()
        own = ra[a] == chan[f]                                    # the target radar's points are the self points
        key = lambda xy, ag: sorted(map(tuple, np.column_stack([ag, xy]).round(4).tolist()))
        assert key(xa[a][own], aga[a][own]) == key(xs[s], ags[s])
        for k in (1, 5, 20):
            assert np.array_equal(ga[f"inputs/k{k}"][f], rasterize(xa[a][aga[a] < k]))
            assert (gs[f"inputs/k{k}"][f] <= ga[f"inputs/k{k}"][f]).all()


# ---------------------------------------------------------------- split

def test_assign_split_random_80_5_15():
    names = [f"scene-{i:04d}" for i in range(100)]
    cfg = BuildConfig(split_by="random", seed=0)
    s = assign_split(names, cfg)
    assert {k: len(v) for k, v in s.items()} == {"train": 80, "val": 5, "test": 15}
    assert s == assign_split(names, cfg) == assign_split(list(names), BuildConfig(split_by="random", seed=0))
    allv = s["train"] + s["val"] + s["test"]
    assert sorted(allv) == names and len(set(allv)) == 100               # disjoint, covers all
    for v in s.values():
        assert v == [n for n in names if n in set(v)]                     # store (input) order
    other = assign_split(names, BuildConfig(split_by="random", seed=1))
    assert other != s and {k: len(v) for k, v in other.items()} == {"train": 80, "val": 5, "test": 15}
    assert assign_split(names, BuildConfig(split_by="random", seed=0, val_fraction=0.1, test_fraction=0.2))["test"] != []


def test_split_fractions():
    names = [f"s{i}" for i in range(30)]
    s = assign_split(names, BuildConfig(split_by="random", seed=0, val_fraction=0.1, test_fraction=0.3))
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (18, 3, 9)
    for bad, param, needle in (({"val_fraction": -0.1}, "val_fraction", "^val_fraction -0.1"),
                               ({"test_fraction": 1.0}, "test_fraction", "^test_fraction 1.0"),
                               ({"val_fraction": 0.5, "test_fraction": 0.5}, "val_fraction", "sum below 1")):
        with pytest.raises(ConfigError, match=needle) as e:
            validate_config(BuildConfig(**bad))
        assert e.value.param == param


@pytest.mark.parametrize("n, sizes", [(3, (1, 1, 1)), (20, (16, 1, 3)), (40, (32, 2, 6)), (1, (1, 0, 0))])
def test_assign_split_small(n, sizes):
    names = [f"s{i}" for i in range(n)]
    s = assign_split(names, BuildConfig(split_by="random", seed=3))
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == sizes
    assert sorted(s["train"] + s["val"] + s["test"]) == sorted(names)


def test_stratified_split_gives_each_stratum_its_share():
    # 12 streets, 6 lots, 2 plazas: test 0.3 (6 scenes) holds 3.6 / 1.8 / 0.6 by share -> 4 / 2 / 0 or
    # 3 / 2 / 1 by largest remainders; val 0.1 (2 scenes) 1.2 / 0.6 / 0.2 -> 1 / 1 / 0
    names = [f"s{i:02d}" for i in range(20)]
    strata = {n: "street" if i < 12 else "lot" if i < 18 else "plaza" for i, n in enumerate(names)}
    plazas_in_test = set()
    for seed in range(8):
        cfg = BuildConfig(split_by="random", seed=seed, val_fraction=0.1, test_fraction=0.3)
        s = assign_split(names, cfg, strata=strata)
        count = {k: Counter(strata[n] for n in v) for k, v in s.items()}
        assert (len(s["train"]), len(s["val"]), len(s["test"])) == (12, 2, 6)
        assert count["val"] == {"street": 1, "lot": 1}
        assert count["test"]["lot"] == 2 and count["test"]["street"] in (3, 4)
        assert count["test"]["street"] + count["test"].get("plaza", 0) == 4
        plazas_in_test.add(count["test"].get("plaza", 0))
        assert sorted(s["train"] + s["val"] + s["test"]) == names
        assert s == assign_split(names, cfg, strata=dict(reversed(strata.items())))  # seeded, not by dict order
        # one stratum, or --no-stratify: the unstratified split, scene for scene
        plain = assign_split(names, cfg)
        assert assign_split(names, cfg, strata={n: "x" for n in names}) == plain
        assert assign_split(names, BuildConfig(split_by="random", seed=seed, val_fraction=0.1, test_fraction=0.3,
                                               stratify=False), strata=strata) == plain
    assert plazas_in_test == {0, 1}  # the street's and the plaza's equal remainders (0.6) tie: the seed decides


def test_stratified_split_where_a_stratum_has_no_room_left():
    # three single-scene strata, one test and one val scene: equal quotas (1/3) tie, the seed picks test's
    # stratum, and val, with no room left there, goes to another
    names, tests = ["a0", "b0", "c0"], set()
    for seed in range(8):
        s = assign_split(names, BuildConfig(split_by="random", seed=seed, val_fraction=0.34, test_fraction=0.34),
                         strata={n: n[0] for n in names})
        assert (len(s["train"]), len(s["val"]), len(s["test"])) == (1, 1, 1)
        tests.add(s["test"][0])
    assert len(tests) > 1


def test_official_split_draws_its_val_within_strata():
    names = [f"b{i}" for i in range(6)] + [f"s{i}" for i in range(6)] + ["t0", "t1"]
    official = {"train": set(names[:12]), "val": {"t0", "t1"}}
    strata = {n: "boston-seaport" if n[0] == "b" else "singapore-onenorth" for n in names}
    for seed in range(4):
        s = assign_split(names, BuildConfig(split_by="official", seed=seed, val_fraction=0.2), official, strata)
        assert s["test"] == ["t0", "t1"] and Counter(strata[n] for n in s["val"]) == {"boston-seaport": 1,
                                                                                      "singapore-onenorth": 1}
        assert sorted(s["train"] + s["val"]) == sorted(names[:12])


def test_assign_split_test_and_official():
    names = ["a", "b", "c", "d"]
    assert assign_split(names, BuildConfig(split_by="test")) == {"train": [], "val": [], "test": names}
    with pytest.raises(ConfigError, match="^split_by official"):
        assign_split(names, BuildConfig(split_by="official"), None)
    s = assign_split(names, BuildConfig(split_by="official"), {"train": {"a", "b", "c"}, "val": {"d"}})
    assert s["test"] == ["d"] and len(s["val"]) == 1 and sorted(s["train"] + s["val"]) == ["a", "b", "c"]
    with pytest.raises(ConfigError, match="^split_by official"):
        assign_split(names, BuildConfig(split_by="official"), {"train": {"x"}, "val": {"y"}})
    with pytest.raises(ConfigError, match="^split_by official: 1 scene.s. in neither official list .c."):
        assign_split(names, BuildConfig(split_by="official"), {"train": {"a", "b"}, "val": {"d"}})


# ---------------------------------------------------------------- a 3-scene dataroot

WINDOWS = {"scene-a": range(0, 15), "scene-b": range(8, 23), "scene-c": range(16, 31)}


def _tok(tag: str, token: str) -> str:
    return hashlib.md5(f"{tag}:{token}".encode()).hexdigest()


def make_multi_dataroot(dst: Path) -> Path:
    """Three scenes cut from scene-0916 (windows of keyframes), new tokens, sensor files symlinked."""
    src = REAL / VERSION
    t = {p.stem: json.loads(p.read_text()) for p in src.glob("*.json")}
    (dst / VERSION).mkdir(parents=True)
    (dst / "samples").symlink_to(REAL / "samples")
    if (REAL / "maps").exists():
        (dst / "maps").symlink_to(REAL / "maps")
    samples = sorted(t["sample"], key=lambda s: s["timestamp"])
    out = {k: [] for k in ("scene", "sample", "sample_data", "sample_annotation", "instance")}
    for name, win in WINDOWS.items():
        keep = [samples[i] for i in win]
        keep_tok = {s["token"] for s in keep}
        m = lambda tok: _tok(name, tok) if tok else ""
        scene_tok = _tok(name, "scene")
        for i, s in enumerate(keep):
            out["sample"].append({**s, "token": m(s["token"]), "scene_token": scene_tok,
                                  "prev": m(keep[i - 1]["token"]) if i else "",
                                  "next": m(keep[i + 1]["token"]) if i + 1 < len(keep) else ""})
        sds = [sd for sd in t["sample_data"] if sd["sample_token"] in keep_tok]
        sd_tok = {sd["token"] for sd in sds}
        for sd in sds:
            out["sample_data"].append({**sd, "token": m(sd["token"]), "sample_token": m(sd["sample_token"]),
                                       "prev": m(sd["prev"]) if sd["prev"] in sd_tok else "",
                                       "next": m(sd["next"]) if sd["next"] in sd_tok else ""})
        anns = [a for a in t["sample_annotation"] if a["sample_token"] in keep_tok]
        ann_tok = {a["token"] for a in anns}
        by_inst = {}
        for a in anns:
            out["sample_annotation"].append({**a, "token": m(a["token"]), "sample_token": m(a["sample_token"]),
                                             "instance_token": m(a["instance_token"]),
                                             "prev": m(a["prev"]) if a["prev"] in ann_tok else "",
                                             "next": m(a["next"]) if a["next"] in ann_tok else ""})
            by_inst.setdefault(a["instance_token"], []).append(a)
        for inst in t["instance"]:
            if inst["token"] in by_inst:
                seq = by_inst[inst["token"]]
                out["instance"].append({**inst, "token": m(inst["token"]), "nbr_annotations": len(seq),
                                        "first_annotation_token": m(seq[0]["token"]),
                                        "last_annotation_token": m(seq[-1]["token"])})
        out["scene"].append({**t["scene"][0], "token": scene_tok, "name": name, "nbr_samples": len(keep),
                             "first_sample_token": m(keep[0]["token"]), "last_sample_token": m(keep[-1]["token"])})
    t.update(out)
    for k, v in t.items():
        (dst / VERSION / f"{k}.json").write_text(json.dumps(v))
    return dst


MULTI_FLAGS = ["--frames", "5", "--seed", "0"]
MULTI_CFG = BuildConfig(frames=(5,), split_by="random", seed=0)


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    base = tmp_path_factory.mktemp("multi")
    root = make_multi_dataroot(base / "dataroot")
    ref = base / "w1.zarr"
    build_dataset(root, VERSION, ref, MULTI_CFG, workers=1)
    return root, ref, base


def test_multi_dataroot_reads(multi):
    root, ref, _ = multi
    idx = NuScenesIndex(root, VERSION)
    assert idx.scene_names == list(WINDOWS)
    for name in WINDOWS:
        sc = idx.scene(name)
        assert all(len(sc.sweeps[ch]) == 15 for ch in ["LIDAR_TOP", *RADAR_CHANNELS])
        assert sc.boxes
    a = open_store(ref).attrs.asdict()
    assert a["scenes"] == list(WINDOWS) and a["excluded"] == {}
    assert sorted(sum(a["split"].values(), [])) == sorted(WINDOWS)
    assert all(len(v) == 1 for v in a["split"].values())                # 3 scenes: one per split
    g = open_store(ref)
    assert g["labels"].shape[0] == 3 * 5 * 3                            # targets 4, 9, 14 of 15 sweeps
    split_of = {n: i for i, s in enumerate(("train", "val", "test")) for n in a["split"][s]}
    assert g["frames/split"][:].tolist() == [split_of[a["scenes"][s]] for s in g["frames/scene"][:]]
    assert g["frames/scene"][:].tolist() == sorted(g["frames/scene"][:].tolist())


def test_workers_determinism(multi):
    root, ref, base = multi
    w2 = base / "w2.zarr"
    build_dataset(root, VERSION, w2, MULTI_CFG, workers=2)
    assert_stores_equal(ref, w2)


SPY = textwrap.dedent("""
    import json, os, sys
    from pathlib import Path
    import labelgen.build as build_module
    orig_write, orig_stage = build_module.write_store, build_module._stage_scene
    log = {"staged_before_write": None, "processed": []}
    def write_store(path, *a, **k):
        staging = Path(path).parent / "scenes"
        log["staged_before_write"] = {p.name: os.stat(p).st_mtime_ns for p in staging.iterdir()}
        Path(os.environ["SPY_OUT"]).write_text(json.dumps(log))
        return orig_write(path, *a, **k)
    def stage(job):
        log["processed"].append(job[0])
        return orig_stage(job)
    build_module.write_store, build_module._stage_scene = write_store, stage
    import cli
    sys.argv = ["occ"] + sys.argv[1:]
    cli.app()
""")


def test_resume_after_kill(multi, tmp_path):
    root, ref, _ = multi
    out = tmp_path / "killed.zarr"
    staging = tmp_path / "killed.zarr.partial" / "scenes"
    cmd = ["build-dataset", "--dataroot", root, "--version", VERSION, "--out", out, *MULTI_FLAGS]
    proc = subprocess.Popen([sys.executable, "-m", "cli", *map(str, cmd)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while not (staging.is_dir() and any(p.suffix == ".npz" for p in staging.iterdir())):
            assert proc.poll() is None, "build finished before a scene was staged and killed"
            assert time.time() - t0 < 90, "no scene staged in 90 s"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    staged = {p.name: p.stat().st_mtime_ns for p in staging.iterdir() if p.suffix == ".npz"}
    assert 1 <= len(staged) < 3 and not out.exists()

    # other parameters over the unfinished build: refused, staged work kept
    bad = occ("build-dataset", "--dataroot", root, "--version", VERSION, "--out", out, "--frames", "1,5")
    line = error_line(bad)
    assert "killed.zarr.partial" in line and "other parameters" in line
    assert {p.name: p.stat().st_mtime_ns for p in staging.iterdir() if p.suffix == ".npz"} == staged

    # the same command resumes: staged scenes are not redone, the result equals an uninterrupted build
    spy = tmp_path / "spy.py"
    spy.write_text(SPY)
    log = tmp_path / "spy.json"
    res = subprocess.run([sys.executable, str(spy), *map(str, cmd)], cwd=REPO, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "SPY_OUT": str(log), "PYTHONPATH": str(REPO)})  # this checkout
    assert res.returncode == 0, res.stderr[-3000:]
    rec = json.loads(log.read_text())
    done_idx = {int(n.split(".")[0]) for n in staged}
    assert set(rec["processed"]) == {0, 1, 2} - done_idx
    assert {n: v for n, v in rec["staged_before_write"].items() if n in staged} == staged
    assert_stores_equal(ref, out)
    assert not (tmp_path / "killed.zarr.partial").exists()

    # an existing store is not rebuilt or appended without --overwrite
    before = tree_digest(out)
    again = occ(*cmd)
    line = error_line(again)
    assert str(out) in line and "--overwrite" in line
    assert tree_digest(out) == before


# ---------------------------------------------------------------- bad inputs via the CLI

@pytest.fixture(scope="module")
def truncated_root(tmp_path_factory):
    dst = tmp_path_factory.mktemp("trunc") / "dataroot"
    shutil.copytree(REAL, dst, copy_function=os.symlink)
    victim = sorted((dst / "samples" / "RADAR_FRONT_LEFT").glob("*.pcd"))[7]
    data = Path(os.readlink(victim)).read_bytes()
    victim.unlink()
    # real radar files carry trailing bytes after the POINTS records: cut inside the records
    victim.write_bytes(data[: data.index(b"DATA binary\n") + 12 + 100])
    return dst, victim


@pytest.mark.parametrize("case", ["scene", "frames0", "framesabc", "version", "truncated", "workers"])
def test_cli_bad_inputs(case, real_store, truncated_root, tmp_path):
    built, _, _ = real_store
    before = tree_digest(built)
    new = tmp_path / "new.zarr"
    base = ["build-dataset", "--dataroot", REAL, "--version", VERSION, "--out", new, "--split-by", "test"]
    args, needle = {
        "scene": (base + ["--scenes", "scene-9999"], "scene-9999"),
        "frames0": (base + ["--frames", "0"], "--frames"),
        "framesabc": (base + ["--frames", "abc"], "--frames"),
        "workers": (base + ["--workers", "0"], "--workers"),
        "version": (["build-dataset", "--dataroot", REAL, "--version", "v1.0-trainval", "--out", new],
                    str(REAL / "v1.0-trainval")),
        "truncated": (["build-dataset", "--dataroot", truncated_root[0], "--version", VERSION, "--out", new,
                       "--split-by", "test", "--frames", "5"], str(truncated_root[1])),
    }[case]
    res = occ(*args)
    line = error_line(res)
    assert needle in line, line
    if case == "truncated":
        assert "truncated" in line
    assert not new.exists()
    assert tree_digest(built) == before                     # nothing already built is lost
    open_store(built)


def test_config_errors_name_the_flag(tmp_path):
    out = tmp_path / "x.zarr"
    for cfg, param in [(BuildConfig(frames=()), "frames"), (BuildConfig(frames=(0, 5)), "frames"),
                       (BuildConfig(frames=(256,)), "frames"), (BuildConfig(stride=-1), "stride"),
                       (BuildConfig(input_radars="both"), "input_radars"), (BuildConfig(split_by="half"), "split_by")]:
        with pytest.raises(ConfigError, match=f"^{param} ") as e:   # the CLI names the flag (test_cli_robustness)
            build_dataset(REAL, VERSION, out, cfg)
        assert e.value.param == param
    with pytest.raises(ConfigError, match="^scenes 0") as e:
        build_dataset(REAL, VERSION, out, BuildConfig(split_by="test"), scenes=0)
    assert e.value.param == "scenes"
    assert not out.exists()


# ---------------------------------------------------------------- synthetic scenes (20 Hz lidar, ~13 Hz radar)

@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from labelgen.synth import write_synth
    out = tmp_path_factory.mktemp("synth") / "dataroot"
    write_synth(out, scenes=2, seed=0, duration=3.0)
    return out


def test_synth_workers_determinism_all_radars(synth_root, tmp_path):
    version = next(p.name for p in synth_root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    cfg = BuildConfig(frames=(1, 5, 20), input_radars="all", split_by="random", seed=0)
    a, b = tmp_path / "w1.zarr", tmp_path / "w2.zarr"
    build_dataset(synth_root, version, a, cfg, workers=1)
    build_dataset(synth_root, version, b, cfg, workers=2)
    assert_stores_equal(a, b)
    g = open_store(a)
    types = {r["name"]: r["scene_type"] for r in json.loads((synth_root / version / "synth_scene.json").read_text())}
    assert g.attrs["strata"] == {n: f"synth-town/{types[n]}" for n in g.attrs["scenes"]}
    assert g.attrs["n_frames"] > 0
    off, xy, age = g["points/offsets"][:], g["points/xy"][:], g["points/age"][:]
    for f in range(g.attrs["n_frames"]):
        s = slice(off[f], off[f + 1])
        assert (np.diff(age[s].astype(int)) <= 0).all()
        for k in (1, 5, 20):
            assert np.array_equal(g[f"inputs/k{k}"][f], rasterize(xy[s][age[s] < k])), (f, k)


def test_strata_of_a_bad_scene_type_table_or_log_location_are_one_line(synth_root, tmp_path):
    from labelgen.scenes import scene_strata
    version = next(p.name for p in synth_root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    root = tmp_path / "root"
    shutil.copytree(synth_root / version, root / version)  # the tables only: strata read no sensor file
    (root / version / "synth_scene.json").write_text('[{"name": "scene-0000"}]')
    index = NuScenesIndex(root, version)
    with pytest.raises(DataError, match=r"synth_scene.json: expected a JSON list .*or pass --no-stratify$"):
        scene_strata(index, index.scene_names)
    (root / version / "synth_scene.json").unlink()
    assert set(scene_strata(index, index.scene_names).values()) == {"synth-town"}  # the location alone
    logs = json.loads((root / version / "log.json").read_text())
    (root / version / "log.json").write_text(json.dumps([{**r, "location": 7} for r in logs]))
    index = NuScenesIndex(root, version)
    with pytest.raises(DataError, match=r"log.json: record .* location 7: expected a string"):
        scene_strata(index, index.scene_names)


def _keyframes_copy(root: Path, dst: Path, version: str) -> Path:
    """A copy of a dataroot as nuScenes keyframe-only extracts are: no sweeps/, no non-keyframe rows."""
    shutil.copytree(root, dst, ignore=shutil.ignore_patterns("sweeps"))
    p = dst / version / "sample_data.json"
    rows = json.loads(p.read_text())
    p.write_text(json.dumps([r for r in rows if r["is_key_frame"]]))
    return dst


def test_sweeps_keyframes_equals_a_dataroot_without_sweeps(synth_root, tmp_path):
    version = next(p.name for p in synth_root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    stripped = _keyframes_copy(synth_root, tmp_path / "keyframes_root", version)
    assert not (stripped / "sweeps").exists()
    a, b = tmp_path / "kf.zarr", tmp_path / "stripped.zarr"
    build_dataset(synth_root, version, a, BuildConfig(frames=(1, 3), stride=1, sweeps="keyframes", split_by="test"))
    build_dataset(stripped, version, b, BuildConfig(frames=(1, 3), stride=1, split_by="test"))
    xa, xb = store_arrays(a), store_arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert np.array_equal(xa[k], xb[k]), k
    g = open_store(a)
    assert g.attrs["build"]["sweeps"] == "keyframes" and g.attrs["stride"] == 1
    keyframes = {r["token"] for r in json.loads((stripped / version / "sample_data.json").read_text())}
    tokens = [token_str(t) for t in g["frames/token"][:]]
    assert tokens and set(tokens) <= keyframes
    # stride 1: every keyframe with 2 predecessors of its radar is a target (3 keyframes of history for K=3)
    full = NuScenesIndex(synth_root, version)
    n_expected = 0
    for name in g.attrs["scenes"]:
        sc = full.scene(name).keyframes_only()
        n_expected += sum(max(0, len(sc.sweeps.get(ch, [])) - 2) for ch in RADAR_CHANNELS)
    assert len(tokens) == n_expected


def test_bad_sweeps_mode():
    with pytest.raises(ConfigError, match="^sweeps 'some'"):
        validate_config(BuildConfig(sweeps="some"))


def test_read_array_names_store_and_array_of_a_damaged_chunk(tmp_path):
    from labelgen.common.errors import StoreError
    from labelgen.store import read_array
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="w", zarr_format=3)
    g.create_array("labels", shape=(8, 4), chunks=(4, 4), dtype="uint8", fill_value=0)[:] = np.arange(32).reshape(8, 4)
    assert np.array_equal(read_array(g, "labels", slice(4, 8)), np.arange(16, 32).reshape(4, 4))
    chunk = next(p for p in sorted((tmp_path / "s.zarr" / "labels").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"\x01garbage")
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    with pytest.raises(StoreError, match=r"s\.zarr: a chunk of labels cannot be decoded.*damaged"):
        read_array(g, "labels")
    with pytest.raises(IndexError):   # the caller's wrong selection stays the caller's error
        read_array(g, "labels", (slice(None), 9))


def test_parse_scenes(fake_store):
    from labelgen.scenes import parse_scenes
    assert parse_scenes(None) is None and parse_scenes("") is None
    assert parse_scenes("3") == 3
    assert parse_scenes(" scene-1, scene-2,") == ["scene-1", "scene-2"]
    store = fake_store(n_frames=40, frames=(20,))
    test = zarr.open_group(str(store), mode="r").attrs["split"]["test"]
    assert test and parse_scenes(None, store=store) == test
    with pytest.raises(ConfigError, match="^scenes 3: pass either --scenes or --store"):  # one would be ignored
        parse_scenes("3", store=store)
    with pytest.raises(ConfigError, match="split 'dev': expected train, val or test") as e:
        parse_scenes(store=store, split="dev")
    assert e.value.param == "split"
    with pytest.raises(ConfigError, match="^split val: a split is of a dataset store; pass --store") as e:
        parse_scenes(split="val")  # it would be ignored: every scene predicted
    assert e.value.param == "split"


def test_a_stores_scenes_are_checked_against_the_dataroot(real_store, real_index, fake_store, tmp_path):
    from labelgen.scenes import check_store_scenes, resolve_scenes
    out, _, _ = real_store
    names = zarr.open_group(str(out), mode="r").attrs["split"]["test"]
    check_store_scenes(out, names, real_index)  # the store's own dataroot: its scenes' tokens are there
    other = fake_store(n_frames=16, frames=(20,))
    g = zarr.open_group(str(other), mode="r+")
    g.attrs["scenes"] = ["scene-0916"] + g.attrs["scenes"][1:]  # the same name, another world's sweeps
    g.attrs["dataroot"] = "/elsewhere/synth"
    with pytest.raises(DataError, match=r"scene scene-0916's target sweep .* is not in .*nuscenes-real.*"
                                        r"built from /elsewhere/synth .*pass that --dataroot"):
        check_store_scenes(other, ["scene-0916"], real_index)
    with pytest.raises(ConfigError, match="^scenes 2: .* has 1 scenes; pass at most 1"):
        resolve_scenes(real_index, 2)  # the first 2 of 1 is not what was asked for
