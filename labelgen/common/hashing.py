"""File digests: what identifies a checkpoint or an ONNX model in results and run configs."""
from __future__ import annotations

import hashlib


def sha256_file(path) -> str:
    """Hex sha256 of a file's bytes, read 1 MiB at a time (identifies checkpoints and ONNX files in results)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
