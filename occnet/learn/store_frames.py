"""The store's frames as training and evaluation read them, without torch: open and validate a store
for one K, the splits, the store identity a run records, frames read in runs of consecutive rows, label
counts, and the compact record of class grids that results files carry. occnet.learn.data streams them
to torch; the baselines, maps and reports read them from here.
"""
from __future__ import annotations

import base64
import zlib
from pathlib import Path

import numpy as np

from labelgen.common.errors import DataError
from labelgen.grid import CLASS_NAMES, IGNORE, GridSpec
from labelgen.store import SPLITS
from labelgen.store import open_store as open_complete_store
from labelgen.store import read_array
from labelgen.store import store_identity as labelgen_store_identity


def open_store(store, frames: int):
    """Open and validate a store for K = frames -> (zarr group, attrs dict, GridSpec).

    Raises DataError (one line naming the store) when it is missing, incomplete or lacks inputs/k{K}.
    """
    store = Path(store)
    g = open_complete_store(store)  # missing / not a store / other schema / unfinished
    attrs = g.attrs.asdict()
    have = sorted(int(k[1:]) for k in g["inputs"].keys()) if "inputs" in g else []
    if frames not in have:
        raise DataError(f"{store}: no inputs/k{frames} for --frames {frames}; the store has k in {have}")
    grid = GridSpec.from_dict(attrs["grid"])
    if tuple(g["labels"].shape[1:]) != grid.shape:
        raise DataError(f"{store}: labels are {tuple(g['labels'].shape[1:])} per frame, grid says {grid.shape}")
    return g, attrs, grid


def split_indices(g, split: str) -> np.ndarray:
    """Sorted frame indices (int64) of a split name ('train', 'val', 'test')."""
    return np.flatnonzero(read_array(g, "frames/split") == SPLITS.index(split))


def store_identity(store, g) -> dict:
    """labelgen's store identity (path resolved) plus what training and results also depend on:
    frame count, split mode and seed, frames per split."""
    attrs = g.attrs.asdict()
    split = read_array(g, "frames/split")
    return {**labelgen_store_identity(g, Path(store).resolve()), "n_frames": int(g["labels"].shape[0]),
            "split_mode": attrs.get("split_mode"), "seed": attrs.get("seed"),
            "split_frames": {s: int((split == i).sum()) for i, s in enumerate(SPLITS)}}


def frame_runs(idx: np.ndarray):
    """Sorted frame indices -> (start, stop) runs of consecutive frames."""
    if idx.size == 0:
        return []
    br = np.flatnonzero(np.diff(idx) != 1) + 1
    starts = np.concatenate([[0], br])
    stops = np.concatenate([br, [idx.size]])
    return [(int(idx[a]), int(idx[b - 1]) + 1) for a, b in zip(starts, stops)]


def read_frames(g, name: str, idx: np.ndarray) -> np.ndarray:
    """Rows idx (sorted) of the per-frame array g[name], read as slices of consecutive frames
    (labelgen.store.read_array: a damaged chunk is a StoreError)."""
    parts = [read_array(g, name, slice(a, b)) for a, b in frame_runs(idx)]
    return np.concatenate(parts) if parts else np.empty((0,) + tuple(g[name].shape[1:]), g[name].dtype)


def class_counts(g, idx: np.ndarray) -> np.ndarray:
    """(3,) int64 label counts of classes free, occupied, unobserved over frames idx (ignore excluded).

    Reads the labels chunk by chunk, so memory stays at one chunk.
    """
    n = g["labels"].chunks[0]
    counts = np.zeros(256, np.int64)
    for c, rows in _chunk_groups(idx, n):
        counts += np.bincount(read_array(g, "labels", slice(c * n, (c + 1) * n))[rows].ravel(), minlength=256)
    counts[IGNORE] = 0
    return counts[:len(CLASS_NAMES)]


def _chunk_groups(idx: np.ndarray, chunk: int):
    """Split sorted frame indices into (chunk number, rows within the chunk) pairs."""
    ch = idx // chunk
    for c in np.unique(ch):
        yield int(c), idx[ch == c] - c * chunk


def encode_codes(codes: np.ndarray) -> dict:
    """uint8 class-code grids -> a JSON-safe record (shape, zlib-compressed bytes in base64)."""
    codes = np.ascontiguousarray(codes, np.uint8)
    return {"shape": list(codes.shape), "dtype": "uint8", "zlib_base64": base64.b64encode(zlib.compress(codes.tobytes(), 9)).decode("ascii")}


def decode_codes(rec: dict) -> np.ndarray:
    """encode_codes' record -> the uint8 grids."""
    raw = zlib.decompress(base64.b64decode(rec["zlib_base64"]))
    return np.frombuffer(raw, np.uint8).reshape(rec["shape"]).copy()
