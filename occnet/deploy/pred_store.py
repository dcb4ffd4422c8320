"""The prediction store (occnet/deploy/PRED_SCHEMA.md): its constants, the writer (each scene staged by
`stage_scene`, the store assembled by `write_pred_store`), the reader (`open_pred`, `scene_slices`) that
map, render and export use, and `verify_any`. Importing it changes nothing elsewhere: labelgen.store
already knows the kind's rewrite hint (REBUILD_BY_KIND).

Each frame's grids are written once. A scene's frame rows in the store are known before it is predicted
(labelgen.window.scene_targets), so its worker encodes every chunk of `probs` and `inputs` that lies wholly
in its rows straight into the chunk bytes of the final store (`chunks/<array>/<chunk index>`, in the
staged scene folder); the assembly checks each one's crc32c and hard-links it into the store (no copy).
Only the rows of the chunks a scene shares with its neighbours (< CHUNK_FRAMES at each end) and the small
per-frame arrays (frames/*, points/*) go through the scene's `rest.npz` and are encoded at assembly.
"""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import numpy as np
from zarr.codecs import BloscCodec, Crc32cCodec

from labelgen.common.atomic import atomic_dir
from labelgen.common.errors import StoreError
from labelgen.grid import CLASS_NAMES, RADAR_CHANNELS, GridSpec
from labelgen.store import (REBUILD_BY_KIND, ChunkBuffer, check_manifest, check_names, chunk_file, create_array,
                            finish_store, open_group, open_npz, read_array)

PRED_KIND = "occ-pred"
PRED_SCHEMA_VERSION = 2         # 2: crc32c per chunk, every chunk written, attribute `manifest` (as the dataset store)
REWRITE = REBUILD_BY_KIND[PRED_KIND]  # labelgen's damage messages (read_array, check_manifest) say this for a pred store
QUANT = 255                     # probabilities stored as round(p * 255) uint8 (PRED_SCHEMA.md says why)
CHUNK_FRAMES = 64
PRED_POINT_FIELDS = {"xy": (np.float32, 2), "sensor_xy": (np.float32, 2), "age": (np.uint8, None),
                     "radar": (np.uint8, None)}
# the grids' codecs: lz4 level 5 with bit shuffle, crc32c last. make all's K = 20 net's probs + inputs on 640 frames
# of two synthetic scenes, CPU ms a frame to encode / decode and bytes a frame: lz4 5 bitshuffle 0.042 / 0.057,
# 19771 B; zstd 1 without shuffle (the codec before) 0.142 / 0.103, 16973 B; lz4 5 without shuffle 0.050, 20933 B
# (numcodecs.Blosc on 64-frame chunks, one core, load ~6): 16 % more bytes for 3.4x less encoding, 1.8x less decoding.
PRED_COMPRESSORS = (BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec())
# the frame and point arrays' (encoded at assembly): zstd level 1 with byte shuffle (that net's points, 738 a frame:
# 4331 B a frame at 0.016 ms, against level 5 with bit shuffle 4664 B at 0.147 ms; one busy core)
PRED_ROW_COMPRESSORS = (BloscCodec(cname="zstd", clevel=1, shuffle="shuffle"), Crc32cCodec())
GRID_ARRAYS = ("probs", "inputs")  # written chunk by chunk by the scenes' workers
FRAME_ARRAYS = ("channel", "token", "timestamp", "pose")  # frames/<name>, from the staged rest.npz


def quantize(p: np.ndarray, out: np.ndarray | None = None, overwrite: bool = False) -> np.ndarray:
    """Probabilities in [0, 1] -> uint8 round(p * 255), into `out` if given. overwrite: p (float32, the
    caller's to spend) is worked on in place: the same operations in the same dtype, no temporaries."""
    if not overwrite:
        p = np.clip(p, 0.0, 1.0)
    else:
        np.clip(p, 0.0, 1.0, out=p)
    np.multiply(p, QUANT, out=p)
    np.rint(p, out=p)
    if out is None:
        return p.astype(np.uint8)
    out[...] = p  # the unsafe float -> uint8 cast astype makes
    return out


def grid_shapes(n: int, grid: GridSpec) -> dict:
    """Shape of each grid array of a store of n frames."""
    H, W = grid.shape
    return {"probs": (n, len(CLASS_NAMES), H, W), "inputs": (n, H, W)}


def owned_chunks(a: int, b: int, n: int, chunk: int = CHUNK_FRAMES) -> range:
    """Indices of the chunks (of `chunk` rows, in an array of n rows) that lie wholly in rows [a, b): the
    array's last, short chunk counts when b == n. The chunks a scene of rows [a, b) writes alone."""
    lo = -(-a // chunk)
    hi = -(-n // chunk) if b >= n else b // chunk
    return range(lo, max(lo, hi))


class ChunkEncoder:
    """A chunk of rows -> the bytes zarr stores for it under `compressors` (a Blosc codec then crc32c;
    default PRED_COMPRESSORS), from C-order bytes
padded to the chunk shape with the fill value 0, without zarr's per-chunk
    machinery. tests/test_predict.py checks the bytes equal zarr's own."""

    def __init__(self, chunk_shape: tuple, dtype, compressors=None):
        import numcodecs
        blosc = (compressors or PRED_COMPRESSORS)[0]
        self.chunk_shape, self.dtype = tuple(chunk_shape), np.dtype(dtype)
        shuffle = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}[blosc.shuffle.value]
        self.blosc = numcodecs.Blosc(cname=blosc.cname.value, clevel=blosc.clevel, shuffle=shuffle,
                                     blocksize=blosc.blocksize, typesize=self.dtype.itemsize)

    def encode(self, rows: np.ndarray) -> bytes:
        import google_crc32c
        if rows.shape != self.chunk_shape:
            full = np.zeros(self.chunk_shape, self.dtype)
            full[:len(rows)] = rows
            rows = full
        data = self.blosc.encode(np.ascontiguousarray(rows, self.dtype))
        return bytes(data) + np.uint32(google_crc32c.value(data)).tobytes()


def checked_chunk(path: Path) -> None:
    """StoreError (one line) if the staged chunk file `path` is missing, not a plain file (a link would
    bring another file into the store) or fails its crc32c."""
    import google_crc32c
    import stat
    try:
        if not stat.S_ISREG(path.lstat().st_mode):
            raise StoreError(f"{path}: staged chunk is not a plain file; {REWRITE}")
        data = path.read_bytes()
    except FileNotFoundError:
        raise StoreError(f"{path}: staged chunk is missing; {REWRITE}") from None
    if len(data) < 4 or np.uint32(google_crc32c.value(data[:-4])).tobytes() != data[-4:]:
        raise StoreError(f"{path}: staged chunk is damaged (crc32c mismatch); {REWRITE}")


def stage_scene(dest: Path, res: dict, a: int, n: int) -> None:
    """Stage one scene's prediction (predict_scene's dict) as the folder `dest`, atomically: the chunks of
    probs / inputs it owns (rows [a, a + its frames) of a store of n frames) encoded as the store's, the
    other rows of those arrays and the per-frame arrays in `rest.npz`."""
    from labelgen.common.staged import stage_npz
    nf = int(res["channel"].shape[0])
    own = owned_chunks(a, a + nf, n)
    head = own.start * CHUNK_FRAMES - a if own else nf  # scene rows before its first own chunk
    tail = min(own.stop * CHUNK_FRAMES, n) - a if own else nf  # scene rows from the end of its last own chunk
    rest = {k: v for k, v in res.items() if k not in GRID_ARRAYS}
    rest["rows"] = np.array([a, a + nf, n], np.int64)  # the layout its chunks were cut for, checked at assembly
    with atomic_dir(dest) as tmp:
        for name in GRID_ARRAYS:
            x = res[name]
            enc = ChunkEncoder((CHUNK_FRAMES,) + x.shape[1:], x.dtype)
            (tmp / "chunks" / name).mkdir(parents=True)
            for c in own:
                s = c * CHUNK_FRAMES - a
                (tmp / "chunks" / name / str(c)).write_bytes(enc.encode(x[s:s + CHUNK_FRAMES]))
            rest[f"{name}_head"], rest[f"{name}_tail"] = x[:head], x[tail:]
        stage_npz(tmp / "rest.npz", rest)


def _link(src: Path, dst: Path) -> None:
    """dst becomes src's file: a hard link (metadata only), a copy where the file system has none."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP):
            raise
        shutil.copyfile(src, dst)


def write_pred_store(path: Path, staged: list[Path], attrs: dict, grid: GridSpec) -> None:
    """Assemble the staged scene folders (stage_scene, in order) into a new Zarr store at `path`; the
    scenes' own chunks are checked (crc32c) and linked in, the shared ones written; `complete` last."""
    import zarr
    sizes = []
    for p in staged:
        with open_npz(p / "rest.npz", REWRITE) as z:
            sizes.append((z["channel"].shape[0], int(z["offsets"][-1])))
    n, m = sum(s[0] for s in sizes), sum(s[1] for s in sizes)
    g = zarr.open_group(str(path), mode="w-", zarr_format=3)
    grids = {name: create_array(g, name, shape, "uint8", CHUNK_FRAMES, PRED_COMPRESSORS) for name, shape in grid_shapes(n, grid).items()}
    arrs = {"frames/scene": create_array(g, "frames/scene", (n,), "int32", 4096, PRED_ROW_COMPRESSORS),
            "frames/channel": create_array(g, "frames/channel", (n,), "uint8", 4096, PRED_ROW_COMPRESSORS),
            "frames/token": create_array(g, "frames/token", (n, 32), "uint8", 4096, PRED_ROW_COMPRESSORS),
            "frames/timestamp": create_array(g, "frames/timestamp", (n,), "int64", 4096, PRED_ROW_COMPRESSORS),
            "frames/pose": create_array(g, "frames/pose", (n, 4, 4), "float64", 4096, PRED_ROW_COMPRESSORS),
            "points/offsets": create_array(g, "points/offsets", (n + 1,), "int64", 4096, PRED_ROW_COMPRESSORS)}
    for f, (dt, width) in PRED_POINT_FIELDS.items():
        arrs[f"points/{f}"] = create_array(g, f"points/{f}", (m,) if width is None else (m, width), np.dtype(dt).name, 1 << 18,
                                             PRED_ROW_COMPRESSORS)
    # whole chunks only, each written once; the shared grid chunks are built from the scenes' head/tail rows
    small, shared = _ChunkFiles(path, arrs, PRED_ROW_COMPRESSORS), ChunkBuffer(grids)
    small.add("points/offsets", np.zeros(1, np.int64))
    f0, p0 = 0, 0
    for si, p in enumerate(staged):
        nf, npt = sizes[si]
        own = owned_chunks(f0, f0 + nf, n)
        with open_npz(p / "rest.npz", REWRITE) as z:
            if z["rows"].tolist() != [f0, f0 + nf, n]:  # staged for another scene list or dataroot
                raise StoreError(f"{p}: staged for frame rows {z['rows'].tolist()[:2]} of {z['rows'][2]}, the store "
                                 f"puts them at [{f0}, {f0 + nf}] of {n}; {REWRITE}")
            for name, a in grids.items():
                shared.add(name, z[f"{name}_head"], start=f0)
                for c in own:
                    src = p / "chunks" / name / str(c)
                    checked_chunk(src)
                    _link(src, chunk_file(path, a, (c,) + (0,) * (a.ndim - 1)))
                shared.add(name, z[f"{name}_tail"], start=f0 + nf - z[f"{name}_tail"].shape[0])
            small.add("frames/scene", np.full(nf, si, np.int32))
            for f in FRAME_ARRAYS:
                small.add(f"frames/{f}", z[f])
            small.add("points/offsets", z["offsets"][1:] + p0)
            for f in PRED_POINT_FIELDS:
                small.add(f"points/{f}", z[f"pt_{f}"])
        small.flush()
        shared.flush()
        f0, p0 = f0 + nf, p0 + npt
    small.flush(final=True)
    shared.flush(final=True)
    attrs = dict(attrs, kind=PRED_KIND, pred_schema_version=PRED_SCHEMA_VERSION, grid=grid.to_dict(),
                 class_names=list(CLASS_NAMES), channels=list(RADAR_CHANNELS), n_frames=n, n_points=m,
                 quantization=f"uint8 round(p * {QUANT})")
    finish_store(g, path, dict(arrs, **grids), attrs)  # the chunk manifest, then `complete` last


class _ChunkFiles(ChunkBuffer):
    """labelgen.store.ChunkBuffer whose whole chunks are encoded by ChunkEncoder (zarr's own bytes, the last
    chunk padded with the fill value 0 as zarr pads it) and written as the store's chunk files: no zarr
    call per chunk (its per-call cost was most of an assembly's). Rows arrive in one run from row 0."""

    def __init__(self, path: Path, arrs: dict, compressors):
        super().__init__(arrs)
        self.path = path
        self.encoders = {k: ChunkEncoder(a.chunks, a.dtype, compressors) for k, a in arrs.items()}

    def _put(self, key: str, start: int, rows: np.ndarray) -> None:
        a, c = self.arrs[key], self.arrs[key].chunks[0]  # start is a chunk's first row: one run from row 0
        for o in range(0, len(rows), c):
            f = chunk_file(self.path, a, ((start + o) // c,) + (0,) * (a.ndim - 1))
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(self.encoders[key].encode(rows[o:o + c]))


def open_pred(path, check_chunks: bool = True):
    """Open a prediction store read-only; StoreError if missing, of another kind/schema, unfinished, or
    (check_chunks) a chunk of its manifest is missing or of the wrong size (a stat per chunk, no read)."""
    p = Path(path)
    g = open_group(p, f"prediction store does not exist; write it with `occ predict --out {p}`", StoreError)
    a = g.attrs.asdict()
    if a.get("kind") != PRED_KIND:
        raise StoreError(f"{p}: not a prediction store (kind {a.get('kind')!r}, expected {PRED_KIND!r}; "
                         f"a dataset store is read with --store)")
    if a.get("pred_schema_version") == 1:
        raise StoreError(f"{p}: pred_schema_version 1, expected {PRED_SCHEMA_VERSION}: a prediction store from before "
                         f"chunk checksums and the chunk manifest; {REWRITE} and the net and flags it was written "
                         f"with (its attributes 'net', 'input', 'stride')")
    if a.get("pred_schema_version") != PRED_SCHEMA_VERSION:
        raise StoreError(f"{p}: pred_schema_version {a.get('pred_schema_version')!r}, expected {PRED_SCHEMA_VERSION}")
    if not a.get("complete"):
        raise StoreError(f"{p}: prediction store is unfinished; rerun occ predict to finish it")
    check_names(a, p, StoreError)  # map, render and exports make files of its scene names
    if check_chunks:
        check_manifest(g, p)
    return g


def scene_slices(g) -> dict[str, slice]:
    """Scene name -> its frame rows (frames are stored scene by scene)."""
    sc = read_array(g, "frames/scene")
    names = g.attrs["scenes"]
    out = {}
    for i, name in enumerate(names):
        rows = np.flatnonzero(sc == i)
        if rows.size:
            out[name] = slice(int(rows[0]), int(rows[-1]) + 1)
    return out


def verify_any(store, progress=None) -> tuple[dict, str]:
    """labelgen.verify.verify_store of a dataset store, or of a prediction store (told by its
    `kind`), and how to rewrite it if damaged."""
    from labelgen.store import store_kind
    from labelgen.verify import verify_store
    if store_kind(store) == PRED_KIND:
        return verify_store(store, progress=progress, opener=open_pred), "rewrite it with `occ predict --overwrite`"
    return verify_store(store, progress=progress), "rebuild it with `occ build-dataset --overwrite`"
