"""labelgen.common.staged: the partial folder that build-dataset and occ predict share."""
from __future__ import annotations

import json

import numpy as np
import pytest

from labelgen.common.errors import DataError
from labelgen.common.staged import Staging, stage_json, stage_npz


def refuse(partial, what):
    return DataError(f"{partial}: other parameters ({what})")


def test_resume_keeps_staged_items_of_the_same_run(tmp_path):
    out = tmp_path / "s.zarr"
    st = Staging(out, {"scenes": ["a", "b", "c"]}, "build.json")
    st.open(False, refuse)
    assert json.loads(st.manifest_path.read_text()) == {"scenes": ["a", "b", "c"]}
    stage_npz(st.item(0), {"x": np.arange(3)})
    stage_json(st.item(2, "excluded.json"), {"reason": "r"})
    again = Staging(out, {"scenes": ["a", "b", "c"]}, "build.json")
    again.open(False, refuse)
    assert again.todo(3) == [1, 2] and again.todo(3, ("npz", "excluded.json")) == [1]
    with np.load(again.item(0)) as z:
        assert z["x"].tolist() == [0, 1, 2]


def test_another_run_is_refused_or_wiped_with_overwrite(tmp_path):
    out = tmp_path / "s.zarr"
    st = Staging(out, {"k": 1}, "predict.json")
    st.open(False, refuse)
    stage_npz(st.item(0), {"x": np.zeros(1)})
    with pytest.raises(DataError, match=r"s.zarr.partial: other parameters \(k\)"):
        Staging(out, {"k": 2}, "predict.json").open(False, refuse)
    assert st.item(0).exists()
    other = Staging(out, {"k": 2}, "predict.json")
    other.open(True, refuse)
    assert other.todo(1) == [0] and json.loads(other.manifest_path.read_text()) == {"k": 2}


def test_what_differs_is_named_by_its_dotted_key():
    from labelgen.common.staged import differing
    a = {"config": {"frames": [1, 20], "stride": 20, "radar": {"max_speed": 1.0}}, "scenes": ["a"]}
    b = {"config": {"frames": [1, 5], "stride": 20, "radar": {"max_speed": 2.0}}, "scenes": ["a"], "new": 1}
    assert differing(a, b) == ["config.frames", "config.radar.max_speed", "new"]
    assert differing(a, a) == [] and differing(1, 2) == ["(the record)"]


def test_assembly_replaces_out_and_removes_the_partial_folder(tmp_path):
    out = tmp_path / "s.zarr"
    out.mkdir()
    (out / "old").write_text("old store")
    st = Staging(out, {}, "build.json")
    st.open(True, refuse)
    st.assemble(lambda tmp: (tmp.mkdir(), (tmp / "new").write_text("new store")))
    assert sorted(p.name for p in out.iterdir()) == ["new"] and not st.partial.exists()


def test_a_failed_assembly_leaves_no_store_and_keeps_the_staged_items(tmp_path):
    out = tmp_path / "s.zarr"
    st = Staging(out, {}, "build.json")
    st.open(False, refuse)
    stage_npz(st.item(0), {"x": np.zeros(1)})

    def write(tmp):
        tmp.mkdir()
        (tmp / "half").write_text("x")
        raise OSError(28, "No space left on device")
    with pytest.raises(OSError) as e:
        st.assemble(write)
    assert e.value.filename == str(st.partial / "store.zarr")  # the error names the folder it could not write
    assert not out.exists() and not (st.partial / "store.zarr").exists() and st.item(0).exists()


def test_open_removes_temporaries_of_dead_writers(tmp_path):
    out = tmp_path / "s.zarr"
    st = Staging(out, {}, "build.json")
    st.scenes.mkdir(parents=True)
    dead = st.scenes / ".00000.npz.tmp-999999999-0123abcd"  # a pid no process has
    dead.write_bytes(b"half")
    st.open(False, refuse)
    assert not dead.exists() and st.todo(1) == [0]
