"""Checkpoint files: written atomically with a digest of the weights, read back or refused in one line.

torch.save does not checksum what it writes and torch.load reads a flipped bit in a weight back
as a wrong weight, so each checkpoint carries `digest`, a sha256 over its model state (names,
dtypes, shapes, bytes). `load_checkpoint` refuses a file that does not load or whose weights do
not match it (StoreError: one line naming the file). Checkpoints from before the digest load as
they are. Temporaries are labelgen.common.atomic's (`.last.pt.tmp-PID-HEX`), so a rerun removes the ones
its killed predecessors left (`remove_stale`).

A checkpoint is data, never code: it is read with `torch.load(weights_only=True)`, which rebuilds
tensors and plain containers only, plus the few types `occ train` writes (`SAFE_GLOBALS`). A file
whose pickle asks for anything else (a function to call, a class to build) is refused in one line
before any of it runs.
"""
from __future__ import annotations

import hashlib
import json
import pickle
import re
import signal
import threading
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch.torch_version import TorchVersion

from labelgen.common.atomic import atomic_file, remove_stale_temporaries
from labelgen.common.errors import StoreError


# beyond tensors and plain containers a checkpoint of occ train holds numpy's RNG state (a uint32
# ndarray, for --resume) and torch's version string (TrainConfig.torch); nothing here calls code
SAFE_GLOBALS = [np.core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32)), TorchVersion]
_GLOBAL = re.compile(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) (\S+)")
_CLASS = re.compile(r"but got <class '([^']+)'>")
_OTHER = re.compile(r"WeightsUnpickler error:\s*(\S[^\n]*)")


def _refusal(e: Exception) -> tuple[bool, str] | None:
    """(asks for code, what) of a weights-only load's refusal: a global to call or a class to build
    (code), or an opcode it does not read; None when the error is not such a refusal."""
    if not isinstance(e, pickle.UnpicklingError):
        return None
    text = str(e)
    if m := _GLOBAL.search(text) or _CLASS.search(text):
        return True, m[1]
    m = _OTHER.search(text)
    return False, m[1].strip()[:120] if m else "not a pickle of weights and plain data"


def state_digest(state: dict) -> str:
    """sha256 hex of a state_dict: every entry's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k]
        h.update(k.encode())
        if torch.is_tensor(v):
            t = v.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            h.update(repr(v).encode())
    return h.hexdigest()


@contextmanager
def sigint_deferred():
    """SIGINT held back until the block ends: torch's zip writer turns an interrupt mid-write into a
    RuntimeError (a traceback instead of Ctrl-C's one line), so the interrupt lands once the file is whole.
    A Python handler, not a signal mask: any thread may receive the signal, the handler runs in the main one."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    before = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)
    if caught and callable(before):
        before(signal.SIGINT, None)  # signal.default_int_handler raises KeyboardInterrupt
    elif caught and before == signal.SIG_DFL:
        raise KeyboardInterrupt


def save_checkpoint(ck: dict, path) -> Path:
    """torch.save `ck` plus the digest of ck['model'] to a temporary file, then rename onto path."""
    path = Path(path)
    with sigint_deferred(), atomic_file(path) as f:
        torch.save({**ck, "digest": state_digest(ck["model"])}, f)
    return path


def folder_given(path) -> str | None:
    """The line for a checkpoint path that is a folder (a run folder: its best.pt is named), else None."""
    path = Path(path)
    if not path.is_dir():
        return None
    best = path / "best.pt"
    return f"{path}: a folder, expected a checkpoint file" + (f" such as {best}" if best.is_file() else "")


def load_checkpoint(path, hint: str = "") -> dict:
    """The checkpoint dict at path (on CPU); StoreError when it is not there, does not load, lacks
    a model, or its weights do not match its digest. hint: what to do instead (ends the line)."""
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    if line := folder_given(path):
        raise StoreError(line)
    try:
        with warnings.catch_warnings(), torch.serialization.safe_globals(SAFE_GLOBALS):
            warnings.simplefilter("ignore")  # torch's note on the pickle protocol would follow our line
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise StoreError(f"{path}: checkpoint not found{tail}") from None
    except Exception as e:  # truncated, garbage, another format, code to run: one line, not a traceback
        r = _refusal(e)
        if r is not None and r[0]:
            raise StoreError(f"{path}: refused: its pickle calls or builds {r[1]}, not weights or plain data; occ "
                             f"never runs code from a checkpoint, and none of this one ran{tail}") from None
        why = f"UnpicklingError: {r[1]}" if r else \
            f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
        raise StoreError(f"{path}: cannot load checkpoint ({why}){tail}") from None
    if not isinstance(ck, dict) or not isinstance(ck.get("model"), dict) or \
            not all(isinstance(k, str) and torch.is_tensor(v) for k, v in ck["model"].items()):
        raise StoreError(f"{path}: not an occ checkpoint (no model state of named tensors){tail}")
    want = ck.get("digest")
    if want is not None and state_digest(ck["model"]) != want:
        raise StoreError(f"{path}: checkpoint is damaged: its weights do not match the checksum saved with them{tail}")
    return ck


def remove_stale(out, names=("last.pt", "best.pt")) -> list[Path]:
    """Remove the checkpoint temporaries killed runs into folder `out` left (their pids gone)."""
    return [p for n in names for p in remove_stale_temporaries(Path(out) / n)]


# ---------------------------------------------------------------- calibration records

def check_calibration(cal, digest, where) -> float:
    """The temperature of a calibration record; StoreError (one line) when it was fit for other weights."""
    if not isinstance(cal, dict) or not isinstance(cal.get("temperature"), (int, float)) or not cal["temperature"] > 0:
        raise StoreError(f"{where}: not an occ calibration (expected a positive 'temperature')")
    if digest is not None and cal.get("checkpoint_digest") != digest:
        raise StoreError(f"{where}: calibration does not match its checkpoint (fit for weights "
                         f"{str(cal.get('checkpoint_digest'))[:12]}, the checkpoint's are {str(digest)[:12]}); "
                         f"rerun occ calibrate on this checkpoint")
    return float(cal["temperature"])


def load_calibration_file(path, digest) -> dict:
    """A calibration.json written by `occ calibrate`, checked against the checkpoint's weight digest."""
    path = Path(path)
    try:
        cal = json.loads(path.read_text())
    except FileNotFoundError:
        raise StoreError(f"{path}: calibration file not found (write one with occ calibrate)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: not a calibration file ({type(e).__name__})") from None
    rec = cal.get("calibration", cal) if isinstance(cal, dict) else cal
    check_calibration(rec, digest, path)
    return {k: rec[k] for k in ("temperature", "checkpoint_digest", "fit_split", "store") if k in rec}
