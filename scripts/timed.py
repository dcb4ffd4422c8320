"""Run a command and record its wall time: `python scripts/timed.py STAGE FILE -- cmd ...`.

Appends {"stage", "seconds", "command"} to FILE (JSON lines) so the report can show how long
each stage of `make all` took. Exits with the command's exit code.
"""
import json
import subprocess
import sys
import time
from pathlib import Path

stage, out = sys.argv[1], Path(sys.argv[2])
cmd = sys.argv[sys.argv.index("--") + 1:]
t0 = time.time()
rc = subprocess.call(cmd)
if rc == 0:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "a") as f:
        f.write(json.dumps({"stage": stage, "seconds": round(time.time() - t0, 1), "command": " ".join(cmd)}) + "\n")
sys.exit(rc)
