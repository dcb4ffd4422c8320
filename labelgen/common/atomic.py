"""Atomic writes: every writer of the project goes through here.

A file or folder is written under a temporary name in the destination's folder and renamed into
place, so a reader sees either the old output or the whole new one. Temporary names are
`.{name}.tmp-{pid}-{random}`: unique to the writing process (two writers never share one), and
recognisable afterwards, so a rerun can remove what its own killed predecessors left
(`remove_stale_temporaries`) and nothing else.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path

from .errors import StoreError

_TMP = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{8}$")


def temp_path(path) -> Path:
    """A temporary sibling of `path`, unique to this process."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def temp_target(path) -> Path | None:
    """The destination whose temporary (temp_path) `path` is, or None if it is not one."""
    m = _TMP.match(Path(path).name)
    return Path(path).with_name(m["name"]) if m else None


def refuse_existing(path, overwrite: bool) -> None:
    """StoreError naming `path` if it exists and `overwrite` is off: no writer replaces an output silently."""
    if Path(path).exists() and not overwrite:
        raise StoreError(f"{path}: already exists; pass --overwrite to replace it", param="out", value=str(path))


def _discard(tmp: Path) -> None:
    try:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
    except OSError:
        pass  # cleanup after a failure must not hide the failure


@contextmanager
def atomic_file(path, mode: str = "wb"):
    """Open a temporary file for writing; on success it replaces `path`, on any error it is removed."""
    path = Path(path)
    if path.is_dir():  # said of `path`, not by the rename as 'is a directory' of the temporary
        raise IsADirectoryError(errno.EISDIR, "a folder, expected a file", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)  # a writer's --out may name folders not made yet
    tmp = temp_path(path)
    try:
        with open(tmp, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException as e:  # an interrupt or a full disk: no half-written file is left behind
        _discard(tmp)
        if isinstance(e, OSError) and e.filename is None:
            e.filename = str(path)  # a failed write() names no file: name the one being written
        raise


def write_bytes(path, data: bytes) -> Path:
    with atomic_file(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path, text: str) -> Path:
    with atomic_file(path, "w") as f:
        f.write(text)
    return Path(path)


def write_json(path, obj, **dumps_kw) -> Path:
    return write_text(path, json.dumps(obj, **dumps_kw))


def replace_dir(tmp, dest) -> None:
    """Move a finished folder into place; an old `dest` is removed only after the move."""
    tmp, dest = Path(tmp), Path(dest)
    old = None
    if dest.exists():
        old = temp_path(dest)
        os.replace(dest, old)
    os.replace(tmp, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_dir(dest):
    """A temporary folder beside `dest`; on success it replaces `dest`, on any error it is removed."""
    dest = Path(dest)
    tmp = temp_path(dest)
    tmp.mkdir(parents=True)  # its parents are dest's: a writer's --out may name folders not made yet
    try:
        yield tmp
        replace_dir(tmp, dest)
    except BaseException:
        _discard(tmp)
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def stale_temporaries(path) -> list[Path]:
    """Temporaries of `path` whose writing process is gone (killed mid-write)."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    out = []
    for p in path.parent.iterdir():
        m = _TMP.match(p.name)
        if m and m["name"] == path.name and int(m["pid"]) != os.getpid() and not _pid_alive(int(m["pid"])):
            out.append(p)
    return sorted(out)


def remove_stale_temporaries(path) -> list[Path]:
    """Remove what killed writers of `path` left; returns what was removed."""
    found = stale_temporaries(path)
    for p in found:
        _discard(p)
    return found


def remove_stale_temporaries_in(folder) -> list[Path]:
    """Remove every temporary in `folder` whose writer is gone (a folder a single command owns,
    e.g. a build's staging area); returns what was removed."""
    folder = Path(folder)
    found = []
    for p in sorted(folder.iterdir()) if folder.is_dir() else ():
        m = _TMP.match(p.name)
        if m and int(m["pid"]) != os.getpid() and not _pid_alive(int(m["pid"])):
            _discard(p)
            found.append(p)
    return found
