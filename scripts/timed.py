"""Run a command and record its wall time: `python scripts/timed.py STAGE FILE -- cmd ...`.

Appends {"stage", "seconds", "start", "end", "command"} to FILE (JSON lines; start and end in unix
seconds, so the report can count stages that ran side by side once) so the report can show how long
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
        t1 = time.time()  # one short write in append mode: lines of stages run side by side do not interleave
        f.write(json.dumps({"stage": stage, "seconds": round(t1 - t0, 1), "start": round(t0, 1), "end": round(t1, 1),
                            "command": " ".join(cmd)}) + "\n")
sys.exit(rc)
