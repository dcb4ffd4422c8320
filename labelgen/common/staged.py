"""The staged, resumable writer that build-dataset and occ predict share.

A writer of the store `out` works in `<out>.partial/`: its manifest (what the run is: the config,
the scenes, the dataroot) as `<out>.partial/<manifest_name>`, each finished item staged atomically
as `<out>.partial/scenes/NNNNN.<suffix>`. A killed run keeps its staged items; the same run
(equal manifest) resumes them, a different one is refused, or wiped with `overwrite`. When every
item is staged one writer assembles the store in `<out>.partial/store.zarr` and moves it into
place; a failed assembly leaves no half-written store (the staged items stay). One writer at a
time holds `out` (`lock`).
"""
from __future__ import annotations

import io
import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

from .atomic import remove_stale_temporaries, remove_stale_temporaries_in, replace_dir, write_bytes, write_json
from .errors import OccError
from .locks import output_lock


def differing(a, b, prefix: str = "") -> list[str]:
    """The dotted keys where two JSON records differ (dicts compared key by key, anything else whole)."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [] if a == b else [prefix or "(the record)"]
    out = []
    for k in sorted(set(a) | set(b), key=str):
        out += differing(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
    return out


class Staging:
    """The partial folder of one writer of `out` (see the module doc)."""

    def __init__(self, out, manifest: dict, manifest_name: str):
        self.out = Path(out)
        self.manifest = manifest
        self.partial = self.out.with_name(self.out.name + ".partial")
        self.scenes = self.partial / "scenes"
        self.manifest_path = self.partial / manifest_name

    def open(self, overwrite: bool, mismatch: Callable[[Path, str], OccError]) -> None:
        """Resume the partial folder if its manifest equals this run's; else raise mismatch(partial, what
        differs: the manifest's keys, dotted, e.g. "config.frames"), or with `overwrite` start over. Removes
        what killed earlier runs left (half-written staged items and manifests, a half-moved old store) and
        writes the manifest."""
        old = json.loads(self.manifest_path.read_text()) if self.manifest_path.exists() else None
        if old is not None and old != self.manifest:
            if not overwrite:
                raise mismatch(self.partial, ", ".join(differing(old, json.loads(json.dumps(self.manifest)))[:4]))
            shutil.rmtree(self.partial)
        self.scenes.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries_in(self.scenes)
        remove_stale_temporaries(self.manifest_path)
        remove_stale_temporaries(self.out)
        if not self.manifest_path.exists():
            write_json(self.manifest_path, self.manifest, indent=1, sort_keys=True)

    def item(self, i: int, suffix: str = "npz") -> Path:
        """The staged file of item i (scene i of the manifest's list)."""
        return self.scenes / f"{i:05d}.{suffix}"

    def todo(self, n: int, suffixes: tuple = ("npz",)) -> list[int]:
        """Items 0..n-1 that have no staged file of any of `suffixes` yet."""
        return [i for i in range(n) if not any(self.item(i, s).exists() for s in suffixes)]

    def assemble(self, write: Callable[[Path], None]) -> None:
        """write(tmp) makes the store in the partial folder; then it replaces `out` and the partial folder goes."""
        tmp = self.partial / "store.zarr"
        if tmp.exists():
            shutil.rmtree(tmp)
        try:
            write(tmp)
        except BaseException as e:  # a full disk, an interrupt: no half-written store stays (staged items do)
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, OSError) and e.filename is None:
                e.filename = str(tmp)  # zarr's chunk write() names no file
            raise
        replace_dir(tmp, self.out)
        shutil.rmtree(self.partial, ignore_errors=True)


def lock(out, what: str):
    """One writer at a time into `out` (and its partial folder); `what` names it in the refusal."""
    return output_lock(Path(out), what)


def stage_npz(path: Path, arrays: dict) -> None:
    """Stage arrays as one .npz, atomically under a temporary name of this process alone (a task a
    scheduler re-ran elsewhere while the first run still writes never shares it); through memory,
    as zipfile's own error on a full disk would hide the OSError."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def stage_json(path: Path, obj) -> None:
    write_json(path, obj, indent=1, sort_keys=True)
