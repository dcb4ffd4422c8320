"""labelgen.nuscenes_io against the nuScenes devkit on one real scene, and its errors on bad input."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from labelgen.grid import RADAR_CHANNELS
from labelgen.nuscenes_io import DataError, NuScenesIndex, radar_quality_mask, read_lidar, read_pcd_structured, read_radar

from realdata import REAL, devkit_chain  # noqa: E402
VERSION = "v1.0-mini"
SCENE = "scene-0916"


import nuscenes.utils.data_classes as data_classes  # noqa: E402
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

def test_real_scene_has_files():
    assert len(RADAR_FILES) == 41 * 5
    assert len(LIDAR_FILES) == 41


def test_read_radar_equals_devkit_unfiltered(devkit_unfiltered):
    for p in RADAR_FILES:
        ours = read_radar(p)
        ref = RadarPointCloud.from_file(str(p)).points.T
        assert ours.dtype == np.float32 and ours.shape == ref.shape, p
        assert np.array_equal(ours.astype(np.float64), ref), p


def test_radar_quality_mask_equals_devkit_default_filters(devkit_default_filters):
    n_dropped = 0
    for p in RADAR_FILES:
        ours = read_radar(p)
        keep = radar_quality_mask(ours)
        ref = RadarPointCloud.from_file(str(p)).points.T
        assert np.array_equal(ours[keep].astype(np.float64), ref), p
        n_dropped += int((~keep).sum())
    assert n_dropped > 0  # the filters do something on this scene, so the comparison means something


def test_radar_filter_fixture_restores_devkit_defaults():
    # Runs after the tests above: the class-level filters are the devkit defaults again.
    assert list(RadarPointCloud.invalid_states) == [0]
    assert list(RadarPointCloud.dynprop_states) == list(range(7))
    assert list(RadarPointCloud.ambig_states) == [3]


def test_read_lidar_equals_devkit():
    for p in LIDAR_FILES:
        ours = read_lidar(p)
        ref = LidarPointCloud.from_file(str(p)).points.T
        assert ours.dtype == np.float32 and ours.shape == (ref.shape[0], 5), p
        assert np.array_equal(ours[:, :4], ref), p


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
    assert "dataroot does not exist" in _raises_naming(p, NuScenesIndex, p, VERSION)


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
