"""labelgen.nuscenes_io against the nuScenes devkit on one real scene, and its errors on bad input."""
from __future__ import annotations

import shutil
from pathlib import Path

import nuscenes.utils.data_classes as data_classes
import numpy as np
import pytest

from realdata import REAL, devkit_chain

from labelgen.grid import RADAR_CHANNELS
from labelgen.nuscenes_io import DataError, NuScenesIndex, radar_quality_mask, read_lidar, read_pcd_structured, read_radar

VERSION = "v1.0-mini"
SCENE = "scene-0916"

RadarPointCloud, LidarPointCloud = data_classes.RadarPointCloud, data_classes.LidarPointCloud


def _files(pattern):
    return sorted(REAL.glob(pattern))


RADAR_FILES = _files("samples/RADAR_*/*.pcd")
LIDAR_FILES = _files("samples/LIDAR_TOP/*.pcd.bin")
_FILTER_ATTRS = ("invalid_states", "dynprop_states", "ambig_states")


@pytest.fixture
def _restore_devkit_filters():
    """The devkit keeps its radar filters as class attributes of RadarPointCloud (global state)."""
    saved = {a: getattr(RadarPointCloud, a) for a in _FILTER_ATTRS}
    yield
    for a, v in saved.items():
        setattr(RadarPointCloud, a, v)


@pytest.fixture
def devkit_unfiltered(_restore_devkit_filters):
    RadarPointCloud.disable_filters()


@pytest.fixture
def devkit_default_filters(_restore_devkit_filters):
    RadarPointCloud.default_filters()


@pytest.fixture(scope="module")
def index():
    return NuScenesIndex(REAL, VERSION)


@pytest.fixture(scope="module")
def nusc():
    from nuscenes.nuscenes import NuScenes
    return NuScenes(version=VERSION, dataroot=str(REAL), verbose=False)


# ---------------------------------------------------------------- sensor files vs the devkit

# ---------------------------------------------------------------- the differential test: occ's readers vs the devkit's
# Every radar and lidar file of the real scene, of a one-scene synthetic world, and constructed cases:
# occ's reader returns exactly the devkit's points (filters disabled), same order, same float32
# values; radar_quality_mask keeps exactly what the devkit's default filters keep.

def _radar_records(n: int, rng) -> np.ndarray:
    """n ARS408 clusters with every field drawn over its documented codes (all 18 invalid states,
    8 dyn_props, 5 ambig states), so the devkit's filters and ours are both exercised."""
    from labelgen.synth.radar import PCD_DTYPE
    rec = np.zeros(n, PCD_DTYPE)
    for f in ("x", "y", "z", "rcs", "vx", "vy", "vx_comp", "vy_comp"):
        rec[f] = rng.uniform(-60, 60, n).astype(np.float32)
    rec["id"] = np.arange(n)
    for f, hi in (("dyn_prop", 8), ("ambig_state", 5), ("invalid_state", 18), ("pdh0", 8), ("x_rms", 32),
                  ("y_rms", 32), ("vx_rms", 32), ("vy_rms", 32), ("is_quality_valid", 2)):
        rec[f] = rng.integers(0, hi, n)
    return rec


def _pcd(path: Path, rec, trailing: bool = True) -> Path:
    from labelgen.synth.writer import RADAR_PCD_PADDING, write_pcd
    write_pcd(path, rec)
    if not trailing:
        path.write_bytes(path.read_bytes()[:-RADAR_PCD_PADDING])
    return path


@pytest.fixture(scope="module")
def constructed(tmp_path_factory):
    """The constructed radar cases the devkit reads: name -> path."""
    from labelgen.synth import RADAR_MAX_POINTS
    d = tmp_path_factory.mktemp("constructed")
    rng = np.random.default_rng(22)
    return {"empty-sweep-nan-record": _pcd(d / "empty.pcd", _radar_records(0, rng)),
            "one-point": _pcd(d / "one.pcd", _radar_records(1, rng)),
            "most-clusters": _pcd(d / "most.pcd", _radar_records(RADAR_MAX_POINTS, rng)),
            "nan-record-all-fields": _pcd(d / "nan_all.pcd", _nan_all(rng))}


def _nan_all(rng):
    rec = _radar_records(3, rng)
    rec["vx"][0] = np.nan  # a NaN in any field of the first record (here one the pipeline never reads) empties it
    return rec


@pytest.fixture(scope="module")
def synth61(tmp_path_factory):
    """The one-scene synthetic world of `occ synth --scenes 1 --seed 61` (20 s; none of its sweeps is empty since the
    radar returns from foliage and under vehicle bodies)."""
    from labelgen.synth import write_synth
    return write_synth(tmp_path_factory.mktemp("s61") / "root", scenes=1, seed=61)


def _sensor_files(root: Path, kind: str) -> list[Path]:
    pattern = "RADAR_*/*.pcd" if kind == "radar" else "LIDAR_TOP/*.pcd.bin"
    return sorted(root.glob(f"samples/{pattern}")) + sorted(root.glob(f"sweeps/{pattern}"))


def _radar_cases(which, synth61, constructed) -> list[Path]:
    return {"real": RADAR_FILES, "synth": _sensor_files(synth61, "radar") if which == "synth" else [],
            "constructed": list(constructed.values())}[which]


def test_real_scene_has_files():
    assert len(RADAR_FILES) == 41 * 5
    assert len(LIDAR_FILES) == 41


def test_synthetic_world_files(synth61, constructed):
    """What the differential test covers of the synthetic world, and that the writer's empty sweeps are nuScenes' kind."""
    from labelgen.synth.writer import RADAR_PCD_PADDING
    radar, lidar = _sensor_files(synth61, "radar"), _sensor_files(synth61, "lidar")
    assert (len(radar), len(lidar)) == (1306, 401)
    empty = [p for p in radar if len(read_radar(p)) == 0]
    assert len(empty) == 0
    for p in empty + [constructed["empty-sweep-nan-record"]]:
        blob = p.read_bytes()
        assert b"\nWIDTH 1\n" in blob and b"\nPOINTS 1\n" in blob and blob.endswith(bytes(RADAR_PCD_PADDING))
        assert np.isnan(read_pcd_structured(p)["x"][0])
    assert all(p.read_bytes().endswith(bytes(RADAR_PCD_PADDING)) for p in radar)


@pytest.mark.parametrize("which", ["real", "synth", "constructed"])
def test_read_radar_equals_devkit_unfiltered(which, devkit_unfiltered, synth61, constructed, request):
    files = _radar_cases(which, synth61, constructed)
    n_empty = 0
    for p in files:
        ours = read_radar(p)
        ref = RadarPointCloud.from_file(str(p)).points.T
        assert ours.dtype == np.float32 and ours.shape == ref.shape, p
        # same order, same float32 values: the devkit's float64 holds each float32 exactly
        assert np.array_equal(ours, ref.astype(np.float32)) and np.array_equal(ours.astype(np.float64), ref), p
        n_empty += len(ours) == 0
    assert n_empty == {"real": 0, "synth": 0, "constructed": 2}[which]


def test_constructed_cases_are_what_they_say(constructed):
    from labelgen.synth import RADAR_MAX_POINTS
    assert [len(read_pcd_structured(constructed[k])) for k in constructed] == [1, 1, RADAR_MAX_POINTS, 3]
    assert [len(read_radar(constructed[k])) for k in constructed] == [0, 1, RADAR_MAX_POINTS, 0]


@pytest.mark.parametrize("which", ["real", "synth", "constructed"])
def test_radar_quality_mask_equals_devkit_default_filters(which, devkit_default_filters, synth61, constructed):
    n_dropped = n_kept = 0
    for p in _radar_cases(which, synth61, constructed):
        ours = read_radar(p)
        keep = radar_quality_mask(ours)
        ref = RadarPointCloud.from_file(str(p)).points.T
        assert np.array_equal(ours[keep].astype(np.float64), ref.reshape(-1, 18)), p
        n_dropped += int((~keep).sum())
        n_kept += int(keep.sum())
    assert n_dropped > 0 and n_kept > 0  # the filters do something here, so the comparison means something


def test_radar_filter_fixture_restores_devkit_defaults():
    # Runs after the tests above: the class-level filters are the devkit defaults again.
    assert list(RadarPointCloud.invalid_states) == [0]
    assert list(RadarPointCloud.dynprop_states) == list(range(7))
    assert list(RadarPointCloud.ambig_states) == [3]


@pytest.mark.parametrize("which", ["real", "synth"])
def test_read_lidar_equals_devkit(which, synth61):
    files = LIDAR_FILES if which == "real" else _sensor_files(synth61, "lidar")
    for p in files:
        ours = read_lidar(p)
        ref = LidarPointCloud.from_file(str(p)).points.T
        assert ours.dtype == np.float32 and ours.shape == (ref.shape[0], 5), p
        assert np.array_equal(ours[:, :4], ref), p


# Files the devkit reads and occ refuses, each with the reason (the README's list). The devkit does
# not validate values; occ reads a value no ARS408 or HDL-32E can give as damage, and one line names it.
def _radar_later_nan(d, rng):
    rec = _radar_records(4, rng)
    rec["x"][2] = np.nan
    return _pcd(d / "later_nan.pcd", rec)


def _radar_value(field, value):
    def make(d, rng):
        rec = _radar_records(4, rng)
        rec[field][1] = value
        return _pcd(d / f"{field}.pcd", rec)
    return make


def _lidar(d, blob: bytes, name="l.pcd.bin"):
    (d / name).write_bytes(blob)
    return d / name


def _lidar_points(rng, n=8):
    return np.c_[rng.uniform(-30, 30, (n, 3)), rng.uniform(0, 100, n), rng.integers(0, 32, n)].astype(np.float32)


def _lidar_value(col, value):
    def make(d, rng):
        pts = _lidar_points(rng)
        pts[3, col] = value
        return _lidar(d, pts.tobytes())
    return make


REFUSED_BY_OCC = {
    # id: (reader, make(dir, rng) -> path, what occ's one line says, why occ refuses what the devkit reads)
    "radar-nan-in-a-later-record": ("radar", _radar_later_nan, "x nan",
                                    "only a NaN first record means an empty sweep; a NaN elsewhere is damage"),
    "radar-inf": ("radar", _radar_value("y", np.inf), "y inf", "not a measurement"),
    "radar-x-beyond-1000-m": ("radar", _radar_value("x", 1e6), "x 1000000.0", "beyond any ARS408 range (250 m)"),
    "radar-rcs-beyond-64-dBsm": ("radar", _radar_value("rcs", 500.0), "rcs 500.0", "the ARS408 reports -64..63.5 dBsm"),
    "radar-dyn-prop-not-a-code": ("radar", _radar_value("dyn_prop", 9), "dyn_prop 9.0",
                                  "codes are 0-7 (the devkit's disabled filters drop it silently)"),
    "lidar-empty-file": ("lidar", lambda d, rng: _lidar(d, b""), "is empty",
                         "nuScenes has no empty lidar sweep; a 0-byte file is a truncated download"),
    "lidar-partial-float": ("lidar", lambda d, rng: _lidar(d, _lidar_points(rng).tobytes() + b"\0\0\0"),
                            "multiple of 20", "a cut file; the devkit's np.fromfile drops the partial float"),
    "lidar-nan": ("lidar", _lidar_value(0, np.nan), "x nan", "not a measurement"),
    "lidar-ring-not-an-integer": ("lidar", _lidar_value(4, 7.5), "ring 7.5", "the HDL-32E's laser index"),
}


@pytest.mark.parametrize("case", sorted(REFUSED_BY_OCC))
def test_files_the_devkit_reads_and_occ_refuses(case, tmp_path, devkit_unfiltered):
    kind, make, says, _why = REFUSED_BY_OCC[case]
    p = make(tmp_path, np.random.default_rng(7))
    cls, read = (RadarPointCloud, read_radar) if kind == "radar" else (LidarPointCloud, read_lidar)
    assert cls.from_file(str(p)).points.shape[0] in (4, 18)  # the devkit reads it
    assert says in _raises_naming(p, read, p)


def test_files_occ_reads_and_the_devkit_refuses(tmp_path, devkit_unfiltered):
    """The reverse: occ is more lenient. A file without trailing bytes (the devkit asserts that bytes
    follow the last point) and an old synthetic empty sweep (WIDTH = POINTS = 0; the devkit asserts width > 0)."""
    rng = np.random.default_rng(8)
    rec = _radar_records(5, rng)
    bare = _pcd(tmp_path / "bare.pcd", rec, trailing=False)
    with pytest.raises(AssertionError):
        RadarPointCloud.from_file(str(bare))
    padded = _pcd(tmp_path / "padded.pcd", rec)
    assert np.array_equal(read_radar(bare), RadarPointCloud.from_file(str(padded)).points.T.astype(np.float32))
    zero = tmp_path / "zero.pcd"
    zero.write_bytes(padded.read_bytes().replace(b"WIDTH 5\n", b"WIDTH 0\n").replace(b"POINTS 5\n", b"POINTS 0\n"))
    with pytest.raises(AssertionError):
        RadarPointCloud.from_file(str(zero))
    assert read_radar(zero).shape == (0, 18)


# ---------------------------------------------------------------- tables vs the devkit

def test_index_sweeps_equal_devkit(index, nusc):
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    assert index.scene_names == [s["name"] for s in nusc.scene] == [SCENE]
    scene = index.scene(SCENE)
    rec = nusc.get("scene", scene.token)
    assert rec["name"] == SCENE
    first = nusc.get("sample", rec["first_sample_token"])
    assert set(scene.sweeps) == set(RADAR_CHANNELS) | {"LIDAR_TOP"}
    for ch, sweeps in scene.sweeps.items():
        chain = devkit_chain(nusc, first["data"][ch])
        assert [s.token for s in sweeps] == [sd["token"] for sd in chain], ch
        assert [s.timestamp for s in sweeps] == [sd["timestamp"] for sd in chain], ch
        assert all(isinstance(s.timestamp, int) for s in sweeps)
        for s, sd in zip(sweeps, chain):
            assert sd["channel"] == ch
            assert s.path == REAL / sd["filename"] and s.path.is_file()
            assert s.is_key_frame == sd["is_key_frame"] and s.sample_token == sd["sample_token"]
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            s2e = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
            e2g = transform_matrix(ep["translation"], Quaternion(ep["rotation"]))
            np.testing.assert_allclose(s.sensor_to_ego, s2e, rtol=0, atol=1e-9)
            np.testing.assert_allclose(s.ego_to_global, e2g, rtol=0, atol=1e-9)
            np.testing.assert_allclose(s.sensor_to_global, e2g @ s2e, rtol=0, atol=1e-9)
    # every sample_data record of the scene is in exactly one chain
    n_sd = sum(len(v) for v in scene.sweeps.values())
    assert n_sd == len(nusc.sample_data) == 246


def test_index_boxes_equal_devkit(index, nusc):
    scene = index.scene(SCENE)
    assert len(scene.boxes) == len(nusc.sample_annotation) == 2424
    ts = [b.timestamp for b in scene.boxes]
    assert ts == sorted(ts)
    by_inst_ts = {(b.instance, b.timestamp): b for b in scene.boxes}
    for a in nusc.sample_annotation[::97]:
        b = by_inst_ts[(a["instance_token"], nusc.get("sample", a["sample_token"])["timestamp"])]
        assert b.category == a["category_name"]
        assert np.array_equal(b.center, a["translation"]) and np.array_equal(b.size, a["size"])


def test_unknown_scene_raises(index):
    with pytest.raises(DataError, match="no scene named 'scene-9999'"):
        index.scene("scene-9999")


# ---------------------------------------------------------------- bad input -> DataError naming the path

@pytest.fixture
def root_copy(tmp_path):
    """A mutable copy of the real dataroot: tables copied, samples/ and maps/ symlinked."""
    root = tmp_path / "root"
    root.mkdir()
    shutil.copytree(REAL / VERSION, root / VERSION)
    for name in ("samples", "maps"):
        (root / name).symlink_to(REAL / name)
    for p in (root / VERSION).iterdir():
        p.chmod(0o644)
    (root / VERSION).chmod(0o755)
    return root


def _raises_naming(path, fn, *args):
    with pytest.raises(DataError) as ei:
        fn(*args)
    msg = str(ei.value)
    assert str(path) in msg, msg
    assert "\n" not in msg
    return msg


def test_root_copy_loads(root_copy):
    assert NuScenesIndex(root_copy, VERSION).scene_names == [SCENE]


def test_missing_dataroot(tmp_path):
    p = tmp_path / "nope"
    assert "no such dataroot" in _raises_naming(p, NuScenesIndex, p, VERSION)


def test_missing_version_folder(root_copy):
    (root_copy / VERSION).rename(root_copy / "v1.0-trainval")
    msg = _raises_naming(root_copy / VERSION, NuScenesIndex, root_copy, VERSION)
    assert "version folder does not exist" in msg and "v1.0-trainval" in msg


def test_missing_table(root_copy):
    p = root_copy / VERSION / "ego_pose.json"
    p.unlink()
    assert "table ego_pose is missing" in _raises_naming(p, NuScenesIndex, root_copy, VERSION)


@pytest.mark.parametrize("content", [b'[{"token": "a"', b"", b"\x80\x81 not utf-8"], ids=["truncated", "empty", "binary"])
def test_invalid_json_table(root_copy, content):
    p = root_copy / VERSION / "sample_data.json"
    p.write_bytes(content)
    assert "not valid JSON" in _raises_naming(p, NuScenesIndex, root_copy, VERSION)


def test_missing_sensor_files(tmp_path):
    for fn in (read_radar, read_lidar):
        p = tmp_path / "gone.pcd"
        assert "does not exist" in _raises_naming(p, fn, p)


def test_truncated_radar_pcd(tmp_path):
    src = RADAR_FILES[0]
    blob = src.read_bytes()
    data_at = blob.index(b"DATA binary\n") + len(b"DATA binary\n")
    rec = read_pcd_structured(src)
    n_points, size = len(rec), rec.dtype.itemsize
    assert size == 43
    assert n_points > 1
    p = tmp_path / "short.pcd"
    p.write_bytes(blob[:data_at + size * (n_points - 1) + 10])  # last record cut
    assert "truncated" in _raises_naming(p, read_radar, p)
    # trailing bytes after the POINTS records are fine (as in the real files)
    q = tmp_path / "long.pcd"
    q.write_bytes(blob[:data_at + size * n_points] + b"\0" * 7)
    assert np.array_equal(read_radar(q), read_radar(src))


@pytest.mark.parametrize("content", [b"hello world\nthis is not a point cloud\n", b"", b"\x00\x01\x02" * 50],
                         ids=["text", "empty", "binary"])
def test_non_pcd_file(tmp_path, content):
    p = tmp_path / "bogus.pcd"
    p.write_bytes(content)
    assert "not a PCD file" in _raises_naming(p, read_radar, p)


def test_lidar_file_passed_as_radar():
    assert "not a PCD file" in _raises_naming(LIDAR_FILES[0], read_radar, LIDAR_FILES[0])


@pytest.mark.parametrize("delta", [-4, -1, 1, 2, 3, 4], ids=lambda d: f"{d:+d}B")
def test_lidar_size_not_multiple_of_20(tmp_path, delta):
    blob = LIDAR_FILES[0].read_bytes()
    assert len(blob) % 20 == 0
    p = tmp_path / "bad.pcd.bin"
    p.write_bytes(blob[:delta] if delta < 0 else blob + b"\0" * delta)
    assert "multiple of 20" in _raises_naming(p, read_lidar, p)


def test_lidar_directory_raises(tmp_path):
    _raises_naming(tmp_path, read_lidar, tmp_path)


def test_find_version_from_the_table_folder(tmp_path):
    from labelgen.nuscenes_io import find_version
    assert find_version(REAL) == "v1.0-mini"
    (tmp_path / "maps").mkdir()
    (tmp_path / "v1.0-trainval").mkdir()  # a folder without tables is not a version
    with pytest.raises(DataError, match="found none"):
        find_version(tmp_path)
    (tmp_path / "v1.0-trainval" / "scene.json").write_text("[]")
    assert find_version(tmp_path) == "v1.0-trainval"
    (tmp_path / "v1.0-test").mkdir()
    (tmp_path / "v1.0-test" / "scene.json").write_text("[]")
    with pytest.raises(DataError, match="v1.0-test, v1.0-trainval; pass the version"):
        find_version(tmp_path)
    with pytest.raises(DataError, match="does not exist"):
        find_version(tmp_path / "nope")


# ---------------------------------------------------------------- the fast paths of read_radar against the parser's

def test_cached_header_reads_as_the_parser_reads_the_file_whole(tmp_path):
    from labelgen.nuscenes_io import _parse_pcd_header
    rng = np.random.default_rng(7)
    files = [_pcd(tmp_path / f"{n}.pcd", _radar_records(n, rng)) for n in (3, 5, 3)]  # one header twice
    blob = files[1].read_bytes()
    first_line = blob.index(b"\n") + 1  # a comment holding DATA before the DATA line: the cache must not stop there
    files.append(tmp_path / "comment.pcd")
    files[-1].write_bytes(blob[:first_line] + b"# DATA ascii, said a comment\n" + blob[first_line:])
    for p in files:
        b = p.read_bytes()
        dtype, n, pos = _parse_pcd_header(b, str(p))
        want = np.frombuffer(b, dtype=dtype, count=n, offset=pos)
        got = read_pcd_structured(p)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
    assert np.array_equal(read_radar(files[-1]), read_radar(files[1]))


def test_range_pass_equals_the_per_column_check(tmp_path):
    from labelgen.nuscenes_io import _RADAR_RANGES, _RADAR_TABLE, RADAR_FIELDS, _check_ranges, _in_ranges
    pts = np.zeros((6, len(RADAR_FIELDS)), np.float32)
    assert _in_ranges(pts, *_RADAR_TABLE)
    for col, (lo, hi, integer) in _RADAR_RANGES.items():
        for bad in [lo - 1.0, hi + 0.5, np.nan] + ([lo + 0.5] if integer else []):
            p = pts.copy()
            p[4, col] = bad
            assert not _in_ranges(p, *_RADAR_TABLE), (col, bad)
            with pytest.raises(DataError, match=RADAR_FIELDS[col]):
                _check_ranges(tmp_path / "x.pcd", "radar", p, _RADAR_RANGES)
        p = pts.copy()
        p[4, col] = hi  # the bounds themselves are in range
        assert _in_ranges(p, *_RADAR_TABLE)
