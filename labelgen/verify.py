"""`occ verify`: read every chunk of a store and check it against its checksum and the manifest.

One implementation for every store with a manifest (labelgen.store.finish_store): the dataset
store, opened by open_store, and the prediction store, whose opener (occnet.deploy.pred_store.open_pred) is
passed in, so labelgen does not import occnet.

open_store checks the manifest cheaply (chunk files there, of the recorded size); this module
reads and decodes every chunk, so the crc32c codec finds a flipped bit too. A missing chunk is
found by the manifest (Zarr would read it back as zeros), a cut one by its size and checksum.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from .common.errors import OccError
from .store import DAMAGED, chunk_file, chunk_label, manifest_problems, open_group, open_store, quiet_node


def verify_store(path, progress: Callable[[int, int], None] | None = None, opener: Callable = open_store) -> dict:
    """Check every chunk of the store at `path` -> {path, arrays, chunks, bytes, problems}.

    problems: one line per damaged array or chunk (array name and chunk key, rows it holds);
    empty for a sound store. damaged_chunks: how many chunks are damaged or cannot be checked (all of
    an array whose metadata is gone). Raises DataError/StoreError (one line) when `path` is not a
    finished store of this schema at all. progress(done, total) is called per chunk.
    opener(path, check_chunks=False): the store's own open (its kind, schema and completeness checks).
    """
    p = Path(path)
    try:
        g = opener(p, check_chunks=False)
        damaged = None
    except OccError as e:
        if "damaged" not in str(e):
            raise  # not a store, unfinished, other schema: nothing to verify
        # an array's metadata is gone or inconsistent: list it with every other damaged chunk
        g, damaged = open_group(p, "no such store"), str(e).removesuffix(f"; {DAMAGED}")
    found = manifest_problems(g, p)
    problems = [line for _, _, line in found]
    if damaged and damaged not in problems:
        problems.insert(0, damaged)  # what the manifest cannot tell (lengths that disagree)
    bad = {(name, c) for name, c, _ in found}
    man = g.attrs.get("manifest") or {}
    total = sum(len(v) for v in man.values())
    # chunks that are damaged or cannot be checked: all of an array (or group) whose metadata is gone
    lost = {name for name, c, _ in found if name is not None and c is None}
    lost = {a for a in man if a in lost or any(a.startswith(f"{n}/") for n in lost)}
    chunks = {(name, c) for name, c, _ in found if c is not None and name not in lost}
    done, nbytes = 0, 0
    for name in sorted(man):
        try:
            arr = quiet_node(g, name)
        except Exception:
            done += len(man[name])
            if progress:
                progress(done, total)
            continue  # already a problem of the manifest check
        for c in np.ndindex(*arr.cdata_shape):
            done += 1
            if (name, c) in bad or (name, None) in bad:  # missing or of the wrong size: reported once, not read (zeros or garbage)
                continue
            region = tuple(slice(i * s, (i + 1) * s) for i, s in zip(c, arr.chunks))
            try:
                arr[region]
            except Exception as e:  # crc32c mismatch (ValueError) or an undecodable block (blosc)
                why = "checksum mismatch" if "checksum" in str(e) else f"cannot be decoded ({type(e).__name__})"
                problems.append(f"{p}: array {name} chunk {chunk_label(arr, c)}: {why}")
                if name not in lost:
                    chunks.add((name, c))
            else:
                nbytes += chunk_file(p, arr, c).stat().st_size
            if progress:
                progress(done, total)
    return {"path": str(p), "arrays": len(man), "chunks": total, "bytes": nbytes, "problems": problems,
            "damaged_chunks": len(chunks) + sum(len(man[a]) for a in lost)}

