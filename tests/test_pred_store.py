"""occnet.deploy.pred_store's writer: each scene's own chunks encoded once by its worker and linked into
the store, the chunks scenes share written at assembly; exact, on small grids and synthetic rows."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr

from labelgen.common.errors import StoreError
from labelgen.common.staged import Staging
from labelgen.grid import GridSpec
from labelgen.store import COMPRESSORS, chunk_file, create_array
from occnet.deploy.pred_store import (CHUNK_FRAMES, PRED_COMPRESSORS, PRED_POINT_FIELDS, ChunkEncoder, open_pred,
                                      owned_chunks, stage_scene, write_pred_store)

GRID = GridSpec(x_min=0.0, x_max=2.0, y_min=-0.8, y_max=0.8, res=0.4)  # 5 x 4 cells
C = CHUNK_FRAMES


def test_every_chunk_is_owned_by_at_most_one_scene_and_the_rest_is_shared():
    rng = np.random.default_rng(0)
    for _ in range(300):
        counts = rng.choice([0, 1, 5, C - 1, C, C + 1, 2 * C + 3, 5 * C], size=rng.integers(1, 6))
        rows = np.concatenate([[0], np.cumsum(counts)])
        n = int(rows[-1])
        owner = np.full(-(-n // C), -1)
        for i in range(len(counts)):
            for c in owned_chunks(int(rows[i]), int(rows[i + 1]), n):
                assert owner[c] == -1 and rows[i] <= c * C and min((c + 1) * C, n) <= rows[i + 1]
                owner[c] = i
        for c in np.flatnonzero(owner == -1):  # a chunk no scene owns holds rows of two or more scenes
            lo, hi = c * C, min((c + 1) * C, n)
            assert np.searchsorted(rows, lo, "right") != np.searchsorted(rows, hi, "left")


@pytest.mark.parametrize("codecs", ["pred", "dataset"])
@pytest.mark.parametrize("rows", [C, 3, 2 * C + 7])
def test_chunk_encoder_writes_zarrs_own_bytes(tmp_path, rows, codecs):
    """The full chunks and the array's last, short one (zarr pads it with the fill value); the pred store's
    codecs and the dataset store's (level 5, bit shuffle: bench/predict.py's comparison)."""
    codecs = {"pred": PRED_COMPRESSORS, "dataset": COMPRESSORS}[codecs]
    x = np.random.default_rng(1).integers(0, 256, (rows, 3) + GRID.shape, dtype=np.uint8)
    x[:, 0] = 0  # a compressible part, as the probabilities have
    g = zarr.open_group(str(tmp_path / "z"), mode="w-", zarr_format=3)
    a = create_array(g, "probs", x.shape, "uint8", C, codecs)
    a[:] = x
    enc = ChunkEncoder((C,) + x.shape[1:], x.dtype, codecs)
    for c in range(-(-rows // C)):
        assert enc.encode(x[c * C:(c + 1) * C]) == chunk_file(tmp_path / "z", a, (c, 0, 0, 0)).read_bytes()


def scene(rng, nf: int) -> dict:
    """predict_scene's dict of nf frames, random rows."""
    npts = rng.integers(0, 4, nf)
    m = int(npts.sum())
    res = {"probs": rng.integers(0, 256, (nf, 3) + GRID.shape, dtype=np.uint8),
           "inputs": rng.integers(0, 2, (nf,) + GRID.shape, dtype=np.uint8),
           "channel": rng.integers(0, 5, nf).astype(np.uint8), "token": rng.integers(0, 256, (nf, 32), dtype=np.uint8),
           "timestamp": rng.integers(0, 1 << 40, nf), "pose": rng.random((nf, 4, 4)),
           "offsets": np.concatenate([[0], np.cumsum(npts)]).astype(np.int64)}
    for f, (dt, width) in PRED_POINT_FIELDS.items():
        res[f"pt_{f}"] = (rng.random((m,) if width is None else (m, width)) * 50).astype(dt)
    return res


COUNTS = [C + 5, 3, 0, 2 * C, 1, 3 * C - 2]  # shares and owns, a scene inside one chunk, an empty one


def staged_world(tmp_path, counts=COUNTS):
    rng = np.random.default_rng(2)
    scenes = [scene(rng, nf) for nf in counts]
    rows = np.concatenate([[0], np.cumsum(counts)])
    dirs = []
    for i, res in enumerate(scenes):
        dirs.append(tmp_path / "scenes" / f"{i:05d}.chunks")
        stage_scene(dirs[-1], res, int(rows[i]), int(rows[-1]))
    return scenes, dirs


def reference_store(path, scenes):
    """The store written by zarr from the whole arrays at once: what the assembly must equal, byte for byte."""
    g = zarr.open_group(str(path), mode="w-", zarr_format=3)
    for name in ("probs", "inputs"):
        x = np.concatenate([s[name] for s in scenes])
        create_array(g, name, x.shape, "uint8", C, PRED_COMPRESSORS)[:] = x
    return g


def test_assembled_store_equals_a_reference(tmp_path):
    scenes, dirs = staged_world(tmp_path)
    out = tmp_path / "pred.zarr"
    write_pred_store(out, dirs, {"scenes": [f"scene-{i}" for i in range(len(dirs))]}, GRID)
    g, ref = open_pred(out), reference_store(tmp_path / "ref.zarr", scenes)
    assert g.attrs["n_frames"] == sum(COUNTS) and g.attrs["n_points"] == sum(int(s["offsets"][-1]) for s in scenes)
    for name in ("probs", "inputs"):  # every chunk file byte-equal to zarr's own, linked or written
        a = g[name]
        assert a.cdata_shape[0] == -(-sum(COUNTS) // C)
        for c in range(a.cdata_shape[0]):
            key = (c,) + (0,) * (a.ndim - 1)
            assert chunk_file(out, a, key).read_bytes() == chunk_file(tmp_path / "ref.zarr", ref[name], key).read_bytes()
        assert np.array_equal(a[:], ref[name][:])
    assert np.array_equal(g["frames/scene"][:], np.repeat(np.arange(len(COUNTS)), COUNTS))
    for f in ("channel", "token", "timestamp", "pose"):
        assert np.array_equal(g[f"frames/{f}"][:], np.concatenate([s[f] for s in scenes]))
    off = [0]
    for s in scenes:
        off += (s["offsets"][1:] + off[-1]).tolist()
    assert g["points/offsets"][:].tolist() == off
    for f in PRED_POINT_FIELDS:
        assert np.array_equal(g[f"points/{f}"][:], np.concatenate([s[f"pt_{f}"] for s in scenes]))
    # the scenes' own chunks were linked, not copied: one file, two names (until the partial folder goes)
    own = dirs[3] / "chunks" / "probs" / "2"
    assert own.stat().st_nlink == 2 and own.stat().st_ino == chunk_file(out, g["probs"], (2, 0, 0, 0)).stat().st_ino


@pytest.mark.parametrize("damage", ["flip", "cut", "remove", "symlink"])
def test_a_damaged_staged_chunk_is_refused_in_one_line(tmp_path, damage):
    _, dirs = staged_world(tmp_path)
    chunk = dirs[3] / "chunks" / "inputs" / "2"
    data = bytearray(chunk.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x10
        chunk.write_bytes(bytes(data))
    elif damage == "cut":
        chunk.write_bytes(bytes(data[:-7]))
    elif damage == "remove":
        chunk.unlink()
    else:  # a link to a file elsewhere, even one with a valid checksum, is not taken into the store
        (tmp_path / "elsewhere").write_bytes(bytes(data))
        chunk.unlink()
        chunk.symlink_to(tmp_path / "elsewhere")
    out = tmp_path / "pred.zarr"
    st = Staging(out, {}, "predict.json")
    with pytest.raises(StoreError) as e:
        st.assemble(lambda tmp: write_pred_store(tmp, dirs, {"scenes": [f"scene-{i}" for i in range(len(dirs))]}, GRID))
    what = {"remove": "missing", "symlink": "not a plain file"}.get(damage, "damaged (crc32c mismatch)")
    assert str(e.value) == f"{chunk}: staged chunk is {what}; rerun `occ predict` with --overwrite"
    assert not out.exists() and not (st.partial / "store.zarr").exists()  # no half-written store
    assert all((d / "rest.npz").is_file() for d in dirs)  # the staged scenes stay


def test_a_scene_staged_for_other_rows_is_refused(tmp_path):
    scenes, dirs = staged_world(tmp_path)
    shutil.rmtree(dirs[1])
    stage_scene(dirs[1], scenes[1], C + 6, sum(COUNTS))  # as if the scene before it had one frame more
    with pytest.raises(StoreError, match=r"00001.chunks: staged for frame rows \[70, 73\] of 391, the store puts "
                                         r"them at \[69, 72\] of 391; rerun"):
        write_pred_store(tmp_path / "pred.zarr", dirs, {"scenes": [f"scene-{i}" for i in range(len(dirs))]}, GRID)


def test_quantize_in_place_equals_the_formula():
    from occnet.deploy.pred_store import quantize
    rng = np.random.default_rng(2)
    p = (rng.random((5, 3, 4, 6), dtype=np.float32) * 1.2 - 0.1).astype(np.float32)
    p.flat[:8] = [np.inf, -np.inf, 0.5 / 255, 1.5 / 255, 2.5 / 255, 1.0, 0.0, -0.0]  # ties round to even
    want = np.rint(np.clip(p, 0.0, 1.0) * 255).astype(np.uint8)
    assert np.array_equal(quantize(p), want)
    out = np.empty_like(want)
    assert quantize(p.copy(), out, overwrite=True) is out and np.array_equal(out, want)
