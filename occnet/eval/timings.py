"""Stage times of a pipeline run: scripts/timed.py's timings.jsonl, read for the reports.

Each line is {"stage", "seconds", "start", "end", "command"} (start and end in unix seconds; lines of an
older scripts/timed.py lack them). A stage run again counts once, the last run.
"""
from __future__ import annotations

import json
from pathlib import Path


def _timing_records(results_dir: Path) -> dict[str, dict]:
    """stage -> its scripts/timed.py line (the last run of a stage wins; a line cut short is skipped)."""
    f = Path(results_dir) / "timings.jsonl"
    if not f.exists():
        return {}
    stages: dict[str, dict] = {}
    for line in f.read_text().splitlines():
        try:
            d = json.loads(line)
            stages[str(d["stage"])] = {"seconds": float(d["seconds"]),
                                       **{k: float(d[k]) for k in ("start", "end") if k in d}}
        except (ValueError, KeyError, TypeError, AttributeError):
            continue      # a line cut short by an interrupted write
    return stages


def read_timings(results_dir: Path) -> list[tuple[str, float]]:
    """(stage, seconds) from results_dir/timings.jsonl, one line per stage (the last run of a stage wins)."""
    return [(name, d["seconds"]) for name, d in _timing_records(results_dir).items()]


def wall_seconds(results_dir: Path) -> float | None:
    """Wall time the stages of results_dir/timings.jsonl cover, stages that ran side by side counted
    once (the union of their [start, end] intervals, unix seconds); None when a line has no interval."""
    return _covered(_timing_records(results_dir))


def _covered(records: dict[str, dict]) -> float | None:
    """wall_seconds of _timing_records' records."""
    spans = sorted((d["start"], d["end"]) for d in records.values() if "start" in d and "end" in d)
    if not spans or len(spans) < len(records):
        return None
    total, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:
        if a > hi:
            total, lo, hi = total + hi - lo, a, b
        else:
            hi = max(hi, b)
    return total + hi - lo


def times_section(results_dir: Path) -> list[str]:
    """The reports' "Times" section: each stage's wall time, their sum and the wall time they cover."""
    L = ["## Times", ""]
    records = _timing_records(results_dir)  # read once for the rows and the wall time
    if not records:
        return L + ["No `timings.jsonl` (stage times are recorded when the stages run through `make all` or `make real`).", ""]
    L += ["Wall time of each stage of the run that made these results (`scripts/timed.py`):", "",
          "| stage | seconds | minutes |", "|---|---|---|"]
    L += [f"| {name} | {d['seconds']:.1f} | {d['seconds'] / 60:.1f} |" for name, d in records.items()]
    total, wall = sum(d["seconds"] for d in records.values()), _covered(records)
    if wall is not None and wall < total - 1.0:  # make all and make real train their nets side by side
        return L + [f"| sum of the stages | {total:.1f} | {total / 60:.1f} |",
                    f"| **total** (wall time: stages that ran side by side counted once) | {wall:.1f} | {wall / 60:.1f} |", ""]
    return L + [f"| **total** | {total:.1f} | {total / 60:.1f} |", ""]
