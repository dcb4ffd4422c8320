"""Checkpoint files: written atomically with a digest of the weights, read back or refused in one line.

torch.save does not checksum what it writes and torch.load reads a flipped bit in a weight back
as a wrong weight, so each checkpoint carries `digest`, a sha256 over its model state (names,
dtypes, shapes, bytes). `load_checkpoint` refuses a file that does not load or whose weights do
not match it (StoreError: one line naming the file). Checkpoints from before the digest load as
they are. Temporaries are labelgen.common.atomic's (`.last.pt.tmp-PID-HEX`), so a rerun removes the ones
its killed predecessors left (`remove_stale`).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from labelgen.common.atomic import atomic_file, remove_stale_temporaries
from labelgen.common.errors import StoreError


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


def save_checkpoint(ck: dict, path) -> Path:
    """torch.save `ck` plus the digest of ck['model'] to a temporary file, then rename onto path."""
    path = Path(path)
    with atomic_file(path) as f:
        torch.save({**ck, "digest": state_digest(ck["model"])}, f)
    return path


def load_checkpoint(path, hint: str = "") -> dict:
    """The checkpoint dict at path (on CPU); StoreError when it is not there, does not load, lacks
    a model, or its weights do not match its digest. hint: what to do instead (ends the line)."""
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise StoreError(f"{path}: checkpoint not found{tail}") from None
    except Exception as e:  # truncated, garbage, another format: one line, not a traceback
        raise StoreError(f"{path}: cannot load checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''})"
                         f"{tail}") from None
    if not isinstance(ck, dict) or not isinstance(ck.get("model"), dict):
        raise StoreError(f"{path}: not an occ checkpoint (no model state){tail}")
    want = ck.get("digest")
    if want is not None and state_digest(ck["model"]) != want:
        raise StoreError(f"{path}: checkpoint is damaged: its weights do not match the checksum saved with them{tail}")
    return ck


def remove_stale(out, names=("last.pt", "best.pt")) -> list[Path]:
    """Remove the checkpoint temporaries killed runs into folder `out` left (their pids gone)."""
    return [p for n in names for p in remove_stale_temporaries(Path(out) / n)]
