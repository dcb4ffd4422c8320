"""The Zarr 3 store: create it from staged per-scene results, open and validate it.

Schema: labelgen/SCHEMA.md. The store is written once, by a single writer, from per-scene
results staged as .npz files; `complete` is set last, so a reader never sees a half-built store.
Every chunk carries a crc32c checksum and every chunk is written (all-fill ones too); the
attribute `manifest` lists each array's chunk file sizes, so a missing or cut chunk is found by
a stat on open (`check_manifest`) and a flipped bit by a full read (`labelgen.verify`).
"""
from __future__ import annotations

import hashlib
import json

import warnings
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from .common.errors import DataError, StoreError
from .grid import CLASS_NAMES, LABEL_CODES, GridSpec
from .names import check_name

SCHEMA_VERSION = 2  # 2: crc32c per chunk, every chunk written, attribute `manifest`
CHUNK_FRAMES = 64
SPLITS = ("train", "val", "test")   # frames/split code == index
DAMAGED = "the store is damaged; rebuild it (--overwrite)"
_COMPRESSOR = BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle")
FRAME_FIELDS = ("scene", "channel", "token", "timestamp", "split", "pose")   # frames/<field>, one row per frame
# crc32c last: it checksums the bytes as stored, so a flipped bit or a cut file fails the read
COMPRESSORS = (_COMPRESSOR, Crc32cCodec())
# all-fill chunks are written too: a chunk file that is not there is then damage, never zeros
ARRAY_CONFIG = {"write_empty_chunks": True}
REBUILD = "rebuild it (--overwrite)"
# how to remake a store of another kind (attribute `kind`; a dataset store has none), so labelgen's
# damage messages say it without importing that writer: the prediction store (occnet/deploy/pred_store.py)
REBUILD_BY_KIND: dict[str, str] = {"occ-pred": "rerun `occ predict` with --overwrite"}
POINT_FIELDS = {"xy": (np.float32, 2), "sensor_xy": (np.float32, 2), "rcs": (np.float32, None),
                "v": (np.float32, 2), "age": (np.uint8, None), "radar": (np.uint8, None)}


@contextmanager
def open_npz(path, hint: str):
    """np.load of a staged .npz without pickle (an object array in it is refused, never unpickled);
    a file that does not read as one is a StoreError naming it, ending with `hint`."""
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise StoreError(f"{path}: staged file does not load ({type(e).__name__}: {str(e)[:120]}); {hint}") from None
    with z:
        try:
            yield z
        except (ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:  # an object array, a missing or cut member
            raise StoreError(f"{path}: staged file is damaged ({type(e).__name__}: {str(e)[:120]}); {hint}") from None


def token_bytes(tokens: list[str]) -> np.ndarray:
    """Tokens (32 hex chars) -> (N, 32) uint8."""
    out = np.zeros((len(tokens), 32), np.uint8)
    for i, t in enumerate(tokens):
        b = t.encode("ascii")[:32]
        out[i, :len(b)] = np.frombuffer(b, np.uint8)
    return out


def token_str(row: np.ndarray) -> str:
    return bytes(np.asarray(row, np.uint8)).rstrip(b"\0").decode("ascii")


def create_array(g, name, shape, dtype, chunk0, compressors=COMPRESSORS):
    """An array of a store (dataset or prediction): chunks of `chunk0` rows, `compressors` (a Blosc codec
    then crc32c), every chunk written. Every array of a checked store is made here, so every one is checksummed."""
    chunks = (chunk0,) + tuple(shape[1:])
    return g.create_array(name, shape=shape, dtype=dtype, chunks=chunks, compressors=compressors,
                          fill_value=0, config=ARRAY_CONFIG)



class ChunkBuffer:
    """Buffers rows per array so every chunk is written once, whole: no read-modify-write across scenes.

    An array's rows arrive in runs: `add` continues the array's last run, or with `start` begins one at that
    row, where a whole chunk or the last run ends (the rows between are written otherwise: the prediction
    store links the chunks a scene owns). `flush` writes the whole chunks buffered, every row when final."""

    def __init__(self, arrs: dict):
        self.arrs = arrs
        self.pending = {k: [] for k in arrs}
        self.written = {k: 0 for k in arrs}  # the first row of the array's pending run

    def add(self, key: str, rows: np.ndarray, start: int | None = None) -> None:
        if not len(rows):
            return
        if start is not None and start != self.written[key] + sum(len(r) for r in self.pending[key]):
            self._write(key, final=True)  # a gap: the run so far ends a chunk (or the array)
            self.written[key] = start
        self.pending[key].append(rows)

    def _write(self, key: str, final: bool) -> None:
        if not self.pending[key]:
            return
        a, s = self.arrs[key], self.written[key]
        data = np.concatenate(self.pending[key])
        c = a.chunks[0]
        take = len(data) if final else max(0, (s + len(data)) // c * c - s)
        if take:
            self._put(key, s, data[:take])
            self.written[key] += take
        self.pending[key] = [data[take:]] if take < len(data) else []

    def _put(self, key: str, start: int, rows: np.ndarray) -> None:
        """Write `rows` at row `start` of array `key`: whole chunks, and the array's last (or a run's) tail."""
        self.arrs[key][start:start + len(rows)] = rows

    def flush(self, final: bool = False) -> None:
        """Write the whole chunks buffered (every row when final)."""
        for key in self.arrs:
            self._write(key, final)


def write_store(path: Path, scene_results: list, attrs: dict, frames: list[int], grid: GridSpec) -> None:
    """Write the store at `path` (must not exist) from per-scene results, in the given order.

    scene_results: iterable of callables or dicts; each dict has labels (n,H,W), inputs {k: (n,H,W)},
    channel, token (n,32), timestamp, pose (n,4,4), split (n,), scene (n,), offsets (n+1,) local,
    and the point fields of POINT_FIELDS. Loaded one at a time, so memory stays one scene.
    """
    counts = [r["n_frames"] for r in scene_results]
    npts = [r["n_points"] for r in scene_results]
    n, m = int(sum(counts)), int(sum(npts))
    H, W = grid.shape
    g = zarr.open_group(str(path), mode="w-", zarr_format=3)
    arrs = {"labels": create_array(g, "labels", (n, H, W), "uint8", CHUNK_FRAMES)}
    for k in frames:
        arrs[f"inputs/k{k}"] = create_array(g, f"inputs/k{k}", (n, H, W), "uint8", CHUNK_FRAMES)
    arrs["frames/scene"] = create_array(g, "frames/scene", (n,), "int32", 4096)
    arrs["frames/channel"] = create_array(g, "frames/channel", (n,), "uint8", 4096)
    arrs["frames/token"] = create_array(g, "frames/token", (n, 32), "uint8", 4096)
    arrs["frames/timestamp"] = create_array(g, "frames/timestamp", (n,), "int64", 4096)
    arrs["frames/split"] = create_array(g, "frames/split", (n,), "uint8", 4096)
    arrs["frames/pose"] = create_array(g, "frames/pose", (n, 4, 4), "float64", 4096)
    arrs["points/offsets"] = create_array(g, "points/offsets", (n + 1,), "int64", 4096)
    pchunk = 1 << 18
    for f, (dt, width) in POINT_FIELDS.items():
        arrs[f"points/{f}"] = create_array(g, f"points/{f}", (m,) if width is None else (m, width), np.dtype(dt).name, pchunk)
    buf = ChunkBuffer(arrs)
    point_base = 0
    buf.add("points/offsets", np.zeros(1, np.int64))
    for r in scene_results:
        r = r["load"]() if "load" in r else r
        buf.add("labels", r["labels"])
        for k in frames:
            buf.add(f"inputs/k{k}", r["inputs"][k])
        for f in FRAME_FIELDS:
            buf.add(f"frames/{f}", r[f])
        buf.add("points/offsets", r["offsets"][1:].astype(np.int64) + point_base)
        for f in POINT_FIELDS:
            buf.add(f"points/{f}", r[f])
        point_base += int(r["offsets"][-1])
        buf.flush()
    buf.flush(final=True)
    attrs = dict(attrs)
    attrs.update(schema_version=SCHEMA_VERSION, grid=grid.to_dict(), label_codes=LABEL_CODES,
                 class_names=list(CLASS_NAMES), frames=list(frames), n_frames=n, n_points=m)
    finish_store(g, path, arrs, attrs)


def finish_store(g, path, arrays: dict, attrs: dict) -> None:
    """Write a store's attributes with the chunk manifest of `arrays` (every array of the store), then
    `complete` last: a store without it is unfinished, one with it has its manifest."""
    g.attrs.update(dict(attrs, complete=False, manifest=chunk_manifest(path, arrays)))
    g.attrs["complete"] = True


def quiet_node(g, name: str):
    """g[name] with zarr's warnings silenced: a missing or garbled node is the caller's one-line error,
    from what this raises or returns."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return g[name]


def node_problem(path, name: str, e: Exception) -> str:
    """The line for array `name` of the store at `path` that g[name] could not open (raised `e`):
    which metadata file is missing, or that it is unreadable."""
    meta = Path(path) / name / "zarr.json"
    if not meta.is_file():
        return f"{path}: array {name}: {name}/zarr.json is missing"
    return f"{path}: array {name}: {name}/zarr.json is unreadable ({type(e).__name__})"


def chunk_file(path, arr, coords) -> Path:
    """The file of chunk `coords` (chunk-grid indices) of array `arr` in the store at `path`."""
    return Path(path) / arr.path / arr.metadata.encode_chunk_key(tuple(int(c) for c in coords))


def chunk_manifest(path, arrays: dict) -> dict:
    """{array name: [size in bytes of each chunk file, chunk grid in C order]}: what the store must have."""
    out = {}
    for name in sorted(arrays):
        a = arrays[name]
        out[name] = [chunk_file(path, a, c).stat().st_size for c in np.ndindex(*a.cdata_shape)]
    return out


def chunk_label(arr, coords) -> str:
    """`c/1/0/0 (rows 64-127)`: a chunk as a user can find it, file key and the rows it holds."""
    lo = int(coords[0]) * arr.chunks[0] if coords else 0
    hi = min(lo + (arr.chunks[0] if arr.chunks else 1), arr.shape[0] if arr.shape else 1) - 1
    return f"{arr.metadata.encode_chunk_key(tuple(int(c) for c in coords))} (rows {lo}-{hi})"


def manifest_problems(g, path, stop_at_first: bool = False, nodes: dict | None = None) -> list[tuple]:
    """Chunks of the manifest that are missing or of another size (stat only, no read)
    -> [(array or group name, chunk coords or None, one line)]; None: every chunk of the array, or of
    the arrays in the group (a group without its zarr.json hides them from a reader).
    nodes: arrays already opened by name (each g[name] is a round trip through zarr's event loop)."""
    nodes = nodes or {}
    p = Path(path)
    man = g.attrs.get("manifest")
    if not isinstance(man, dict):
        return [(None, None, f"{p}: no chunk manifest in the store attributes")]
    problems = []
    groups = {str(parent) for name in man for parent in Path(name).parents} - {"."}
    for name in sorted(groups):
        if not (p / name / "zarr.json").is_file():
            problems.append((name, None, f"{p}: group {name}: {name}/zarr.json is missing"))
            if stop_at_first:
                return problems
    for name in sorted(man):
        sizes = man[name]
        try:
            arr = nodes[name] if name in nodes else quiet_node(g, name)
        except Exception as e:  # a manifest array whose metadata is gone
            problems.append((name, None, node_problem(p, name, e)))
            continue
        coords = list(np.ndindex(*arr.cdata_shape))
        if len(coords) != len(sizes):
            problems.append((name, None, f"{p}: array {name} has {len(coords)} chunks, the manifest lists {len(sizes)}"))
            continue
        for c, want in zip(coords, sizes):
            f = chunk_file(p, arr, c)
            try:
                have = f.stat().st_size
            except FileNotFoundError:
                problems.append((name, c, f"{p}: array {name} chunk {chunk_label(arr, c)} is missing"))
            else:
                if have != want:
                    problems.append((name, c, f"{p}: array {name} chunk {chunk_label(arr, c)} is {have} bytes, "
                                              f"the manifest says {want} (truncated or overwritten)"))
            if stop_at_first and problems:
                return problems
    return problems


def rebuild_hint(g) -> str:
    """How to remake the store `g` ("rebuild it (`overwrite`)" for a dataset store)."""
    try:
        kind = g.attrs.get("kind")
    except Exception:  # attributes unreadable: say the dataset store's
        kind = None
    return REBUILD_BY_KIND.get(kind, REBUILD)


def check_manifest(g, path, nodes: dict | None = None) -> None:
    """StoreError (one line) if a chunk the store must have is missing or of the wrong size (nodes: as
    manifest_problems)."""
    problems = manifest_problems(g, path, stop_at_first=True, nodes=nodes)
    if problems:
        raise StoreError(f"{problems[0][2]}; the store is damaged, {rebuild_hint(g)}")


def store_kind(path) -> str | None:
    """The attribute `kind` of the Zarr group at `path` (None: a dataset store, or not a store at all;
    the opener of the store then says which)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return zarr.open_group(str(path), mode="r").attrs.get("kind")
    except Exception:
        return None


def open_group(p: Path, missing: str, error=DataError):
    """The Zarr group at p, read-only; error(missing) if p does not exist, error if it is not a group."""
    if not p.exists():
        raise error(f"{p}: {missing}")
    if not p.is_dir():
        raise error(f"{p}: a file, expected a store (a folder with a zarr.json)")
    if not (p / "zarr.json").is_file():
        what = "an empty folder" if not any(p.iterdir()) else "a folder without a zarr.json"
        raise error(f"{p}: {what}, expected a store (a folder with a zarr.json)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return zarr.open_group(str(p), mode="r")
    except Exception as e:  # zarr raises several types for a folder that is not a group
        raise error(f"{p}: not a Zarr store ({type(e).__name__})") from None


def check_names(attrs: dict, path, error=DataError, keys=("scenes", "channels")) -> None:
    """The store's scene and channel names (attributes `keys`) are plain names: they become the
    folder and file names of maps, videos and exports (labelgen.names.check_name)."""
    for key in keys:
        vals = attrs.get(key)
        if vals is None:
            continue
        if not isinstance(vals, list):
            raise error(f"{path}: attribute {key} is {type(vals).__name__}, expected a list of names")
        for i, v in enumerate(vals):
            check_name(v, f"{path}: attribute {key}[{i}]", error)


def open_store(path, need_complete: bool = True, check_chunks: bool = True):
    """Open a store read-only; DataError if it is missing, not a store, or unfinished, StoreError if it
    is of schema 1 or a chunk of its manifest is missing or of the wrong size (check_chunks)."""
    p = Path(path)
    g = open_group(p, "no such store; run occ build-dataset first (or pass --store)")
    a = g.attrs.asdict()
    if a.get("schema_version") == 1:
        raise StoreError(f"{p}: schema_version 1, expected {SCHEMA_VERSION}: a store from before chunk checksums "
                         f"and the chunk manifest; {REBUILD} with the parameters it was built with (its attribute 'build')")
    if a.get("kind") is not None:  # another occ store (a prediction store) where a dataset store is asked for
        raise DataError(f"{p}: a store of kind {a['kind']!r}, expected a dataset store written by occ build-dataset")
    if a.get("schema_version") != SCHEMA_VERSION:
        raise DataError(f"{p}: schema_version {a.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    if need_complete and not a.get("complete"):
        raise DataError(f"{p}: store is unfinished (an interrupted build); rerun the same build to finish it")
    check_names(a, p)
    if need_complete:
        nodes = _check_arrays(g, a, p)
        if check_chunks:
            check_manifest(g, p, nodes)
    return g


def _check_arrays(g, a: dict, p: Path) -> dict:
    """Every array of the schema is there, readable and of consistent length (metadata only) -> the
    arrays by name."""
    damaged = DAMAGED
    frame_arrays = ["labels"] + [f"inputs/k{k}" for k in a.get("frames", [])] + \
        [f"frames/{f}" for f in FRAME_FIELDS]
    point_arrays = [f"points/{f}" for f in POINT_FIELDS]
    lengths, nodes = {}, {}
    for name in frame_arrays + ["points/offsets"] + point_arrays:
        try:
            arr = nodes[name] = quiet_node(g, name)
        except Exception as e:  # KeyError when zarr.json is gone, JSON/metadata errors when it is garbled
            raise DataError(f"{node_problem(p, name, e)}; {damaged}") from None
        if not isinstance(arr, zarr.Array):
            raise DataError(f"{p}: {name} is not an array; {damaged}")
        lengths[name] = arr.shape[0] if arr.shape else None
    n = lengths["labels"]
    for name in frame_arrays:
        if lengths[name] != n:
            raise DataError(f"{p}: {name} has {lengths[name]} frames, labels has {n}; {damaged}")
    if lengths["points/offsets"] != n + 1:
        raise DataError(f"{p}: points/offsets has {lengths['points/offsets']} rows, expected {n + 1}; {damaged}")
    m = lengths[point_arrays[0]]
    for name in point_arrays:
        if lengths[name] != m:
            raise DataError(f"{p}: {name} has {lengths[name]} points, {point_arrays[0]} has {m}; {damaged}")
    return nodes


def store_identity(g, path) -> dict:
    """What identifies a store for results: path, schema, frames, grid, scenes, split, and `content`
    (sha256 of its chunk manifest: a rebuild from another world under the same scene names differs)."""
    a = g.attrs.asdict()
    man = a.get("manifest")
    content = hashlib.sha256(json.dumps(man, sort_keys=True).encode()).hexdigest() if man else None
    return {"path": str(path), "schema_version": a.get("schema_version"), "frames": a.get("frames"),
            "grid": a.get("grid"), "scenes": a.get("scenes"), "split": a.get("split"),
            "n_frames": a.get("n_frames"), "dataroot": a.get("dataroot"), "version": a.get("version"),
            "content": content}


def read_array(g, name: str, selection=slice(None)) -> np.ndarray:
    """`g[name][selection]` as numpy; stored bytes that cannot be decoded (a damaged chunk) raise
    StoreError naming the store and the array, instead of a codec's exception."""
    try:
        return g[name][selection]
    except (IndexError, TypeError, KeyError):
        raise  # a wrong selection or name: the caller's bug, not the store's
    except Exception as e:  # blosc/zstd raise RuntimeError or ValueError on garbage, zarr others on short chunks
        where = getattr(g.store, "root", g.store)
        raise StoreError(f"{where}: a chunk of {name} cannot be decoded ({type(e).__name__}: {e}); "
                         f"the store is damaged; {rebuild_hint(g)}") from None
