"""Names read from a dataroot or a store (scene names, channels, tokens) are data, never paths.

`check_name` is the one check: a name that may become a file or folder name must be a plain name
(no path separator, no `..`, no leading dot, no NUL or other control character, at most
MAX_NAME characters). `inside` is the last check before a write: the path stays within `--out`.
"""
from __future__ import annotations

import os
import re
import unicodedata
from pathlib import Path

from .errors import DataError

MAX_NAME = 100  # characters; leaves room in a 255-byte file name for suffixes and temporary names
# the names nuScenes and occ write (scene-0916, RADAR_FRONT, 32 hex digits): no further check needed
_PLAIN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}")


def name_problem(value) -> str | None:
    """Why `value` is not a plain name, or None if it is one."""
    if not isinstance(value, str):
        return f"a {type(value).__name__}, not a string"
    if _PLAIN.fullmatch(value) and ".." not in value:
        return None
    if not value.strip():
        return "empty"
    if len(value) > MAX_NAME:
        return f"{len(value)} characters long"
    if "/" in value or "\\" in value:
        return "it holds a path separator"
    if ".." in value:
        return "it holds '..'"
    if value.startswith("."):
        return "it starts with '.'"
    if any(unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") for c in value):
        return "it holds a NUL or control character"
    if len(os.fsencode(value)) > 2 * MAX_NAME:
        return f"{len(os.fsencode(value))} bytes long"
    return None


def check_name(value, what: str, error=DataError) -> str:
    """`value` if it is a plain name; else `error` with one line: `what` (the file, record and
    field it came from), the value and what is expected."""
    why = name_problem(value)
    if why is not None:
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise error(f"{what} is {shown}: not a plain name ({why}); expected at most {MAX_NAME} characters "
                    f"without '/', '\\', '..', a leading '.', NUL or control characters")
    return value


def inside(root, path, error=DataError) -> Path:
    """`path` if it lies within folder `root` (both resolved, symlinks followed); else `error`."""
    root_r, path_r = Path(root).resolve(), Path(path).resolve()
    if path_r != root_r and root_r not in path_r.parents:
        raise error(f"{path}: would be written outside {root}; refused")
    return Path(path)


def check_relative(value, what: str, error=DataError) -> str:
    """`value` if it is a relative path of plain names (a dataroot's `filename`): read inside the
    dataroot, never beside it; else `error` naming `what`."""
    parts = value.split("/") if isinstance(value, str) else None
    bad = None if parts else "not a relative path"
    for p in parts or ():
        why = name_problem(p)
        if why is not None:
            bad = f"its part {p!r} is not a plain name: {why}" if p else "an empty part (a leading or doubled '/')"
            break
    if bad is not None:
        raise error(f"{what} is {value!r}: {bad}; expected a path relative to the dataroot, e.g. "
                    f"samples/RADAR_FRONT/NAME.pcd")
    return value
