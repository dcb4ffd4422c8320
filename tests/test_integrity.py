"""Store integrity (schema 2): crc32c per chunk, the chunk manifest, `occ verify`, and the readers'
refusal of a damaged store (never zeros in place of a lost chunk).

Each kind of damage is made on a copy of a small fake store: a deleted chunk file, a chunk cut
short, one flipped bit (same size: only the checksum can tell), and a schema-1 store.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from helpers import NET, SMALL, leftovers, occ, user_error

from labelgen.common.errors import StoreError
from labelgen.store import SCHEMA_VERSION, chunk_file, open_store
from labelgen.verify import verify_store


@pytest.fixture(scope="module")
def fake(fake_store) -> Path:
    return fake_store("fake.zarr", n_frames=40, frames=(1, 20), grid=SMALL,
                           chunk=16)


def _copy(fake, tmp_path, name="s.zarr") -> Path:
    s = tmp_path / name
    shutil.copytree(fake, s)
    return s


def _chunk(store: Path, array: str, coords) -> Path:
    return chunk_file(store, zarr.open_group(str(store), mode="r")[array], coords)


def _flip_bit(path: Path, byte: int, bit: int = 3) -> None:
    b = bytearray(path.read_bytes())
    b[byte] ^= 1 << bit
    path.write_bytes(bytes(b))


def test_every_array_checksummed_every_chunk_in_the_manifest(fake):
    g = open_store(fake)
    man = g.attrs["manifest"]
    arrays = {n: a for n, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}
    assert sorted(man) == sorted(arrays) and g.attrs["schema_version"] == SCHEMA_VERSION == 2
    for name, a in arrays.items():
        assert [type(c).__name__ for c in a.compressors][-1] == "Crc32cCodec", name
        assert len(man[name]) == a.nchunks  # all-fill chunks are written too
        for c, size in zip(np.ndindex(*a.cdata_shape), man[name]):
            assert chunk_file(fake, a, c).stat().st_size == size


def test_verify_sound_store(env, fake):
    res = occ(env, "verify", "--store", fake)
    assert res.returncode == 0, res.stderr
    assert f"{fake}: ok, 16 arrays" in res.stdout and "checksum" in res.stdout
    r = verify_store(fake)
    assert r["problems"] == [] and r["chunks"] == sum(len(v) for v in zarr.open_group(str(fake)).attrs["manifest"].values())


@pytest.mark.parametrize("how", ["missing", "truncated", "flipped"])
def test_verify_names_the_damaged_chunk(env, fake, tmp_path, how):
    s = _copy(fake, tmp_path)
    f = _chunk(s, "labels", (1, 0, 0))  # rows 16-31
    if how == "missing":
        f.unlink()
    elif how == "truncated":
        f.write_bytes(f.read_bytes()[:-7])
    else:
        _flip_bit(f, len(f.read_bytes()) // 2)
    res = occ(env, "verify", "--store", s)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    damaged = [ln for ln in res.stderr.splitlines() if ln.startswith("damaged:")]
    assert len(damaged) == 1, res.stderr
    assert "array labels chunk c/1/0/0 (rows 16-31)" in damaged[0]
    assert {"missing": "missing", "truncated": "bytes, the manifest says", "flipped": "checksum mismatch"}[how] in damaged[0]
    assert "1 problem, 1 of 34 chunks damaged" in res.stderr.splitlines()[-1]


@pytest.mark.parametrize("node", ["labels", "inputs", ""])
def test_verify_names_a_missing_zarr_json(env, fake, tmp_path, node):
    """An array's or a group's metadata file gone: verify names that file and counts the chunks it
    hides (it said "1 damaged of 0 chunks"); the store's own: not a store, exit 2."""
    s = _copy(fake, tmp_path)
    (s / node / "zarr.json").unlink()
    res = occ(env, "verify", "--store", s)
    if not node:
        user_error(res, s, "without a zarr.json", "expected a store")
        return
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    damaged = [ln for ln in res.stderr.splitlines() if ln.startswith("damaged:")]
    what = "array labels" if node == "labels" else "group inputs"
    assert damaged == [f"damaged: {s}: {what}: {node}/zarr.json is missing"], res.stderr
    hidden = {"labels": 3, "inputs": 6}[node]  # 40 frames in chunks of 16: 3 a frame array, inputs k1 and k20
    assert f"1 problem, {hidden} of 34 chunks damaged or unreadable" in res.stderr.splitlines()[-1]
    assert "occ build-dataset --overwrite" in res.stderr.splitlines()[-1]
    user_error(occ(env, "eval", "--store", s, "--models", "raytrace", "--frames", 20, "--out", tmp_path / "res"),
               s, f"{node}/zarr.json is missing", "damaged")


@pytest.mark.parametrize("how", ["missing", "truncated"])
def test_readers_refuse_a_store_missing_a_chunk(env, fake, tmp_path, how):
    """The cheap check on open: a missing chunk would read back as zeros, a cut one fails late."""
    s = _copy(fake, tmp_path)
    f = _chunk(s, "inputs/k20", (0, 0, 0))
    f.unlink() if how == "missing" else f.write_bytes(f.read_bytes()[:30])
    with pytest.raises(StoreError, match=r"inputs/k20 chunk c/0/0/0 \(rows 0-15\).*damaged"):
        open_store(s)
    for args in (["train", "--store", s, "--out", tmp_path / "run", "--epochs", 1, *NET],
                 ["eval", "--store", s, "--models", "raytrace", "--frames", 20, "--out", tmp_path / "res"]):
        user_error(occ(env, *args), s, "inputs/k20 chunk c/0/0/0", "damaged")
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob("res/*"))


@pytest.mark.parametrize("workers", [0, 1])
def test_flipped_bit_fails_training_with_one_line(env, fake, tmp_path, workers):
    """Same size, so the open check passes; the read of the chunk fails its checksum: the run
    stops with one line and writes no checkpoint (it never trains on a damaged chunk), also when a
    DataLoader worker process reads it."""
    s = _copy(fake, tmp_path)
    f = _chunk(s, "labels", (0, 0, 0))
    _flip_bit(f, 40)
    open_store(s)  # passes: sizes match
    run = tmp_path / "run"
    line = user_error(occ(env, "train", "--store", s, "--out", run, "--epochs", 1, "--loader-workers", workers, *NET), s,
                      "labels", strict=False)
    assert "damaged" in line and "checksum" in line.lower()
    assert not (run / "last.pt").exists() and not (run / "best.pt").exists() and not leftovers(run)


def test_schema_1_store_says_how_to_rebuild(env, fake, tmp_path):
    s = _copy(fake, tmp_path)
    zarr.open_group(str(s), mode="r+").attrs["schema_version"] = 1
    for args in (["inspect", "--store", s], ["verify", "--store", s], ["train", "--store", s, "--out", tmp_path / "run", *NET]):
        user_error(occ(env, *args), s, "schema_version 1", "rebuild", "--overwrite")


def test_no_manifest_is_damage(fake, tmp_path):
    s = _copy(fake, tmp_path)
    g = zarr.open_group(str(s), mode="r+")
    del g.attrs["manifest"]
    with pytest.raises(StoreError, match="no chunk manifest"):
        open_store(s)
    assert verify_store(s)["problems"]
