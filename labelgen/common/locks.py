"""Writer locks: one command at a time writes into an output (a store, a dataroot, a run folder).

The lock is a file named by a hash of the output's resolved path in LOCK_DIR (per user, in
/tmp; $OCC_LOCK_DIR overrides it), held with flock(2) for the writer's lifetime and holding its
pid. Outside the output's folder, so a killed writer leaves nothing beside its output. The
kernel drops a flock when its process dies, so a lock left by a killed process (its file still
there, its pid gone) is simply taken over; the pid is only for the message that names who holds
a live one. One machine: writers on other hosts of a shared filesystem are not seen.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import OccError


class LockedError(OccError):
    """Another live process is writing into the same output."""


def lock_dir() -> Path:
    return Path(os.environ.get("OCC_LOCK_DIR") or Path(tempfile.gettempdir()) / f"occ-locks-{os.getuid()}")


def lock_path(path) -> Path:
    """The lock file of output `path` (any spelling of the same path: the same lock)."""
    key = str(Path(path).resolve())
    return lock_dir() / f"{hashlib.sha1(key.encode()).hexdigest()[:20]}.lock"


def _holder(lock: Path) -> str:
    try:
        pid = lock.read_text().split(" ", 1)[0].strip()
    except OSError:
        pid = ""
    return f"process {pid}" if pid.isdigit() else "another process"


@contextmanager
def output_lock(path, what: str = "output"):
    """Hold the writer lock of `path` for the body; LockedError (one line naming the holding pid)
    when a live process holds it."""
    path = Path(path)
    lock = lock_path(path)
    lock.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockedError(f"{path}: {what} is being written by {_holder(lock)} (lock {lock}); "
                              f"wait for it to finish or stop it first") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:  # not a file a finishing holder unlinked after we opened it
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {path.resolve()}\n".encode())
        yield lock
    finally:
        try:
            lock.unlink()  # while still held: a waiter that opened it retries on the new file
        except FileNotFoundError:
            pass
        os.close(fd)
