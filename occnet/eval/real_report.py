"""results-real/REPORT.md: every method at every K on a real scene's store (all frames test).

Reads the result files of `occ eval` ({method}_k{K}.json) in the real results folder and, for
context, the same methods on the synthetic keyframe store's test split. K is given both in
keyframes and in seconds (K x the store's median keyframe interval, per scene and channel).
Nothing here chooses a parameter: the ISM parameters and the nets come from synthetic data,
as each result file records. A missing result is stated as missing; nothing is filled in.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from labelgen.common.atomic import refuse_existing, write_text
from labelgen.grid import CLASS_NAMES
from labelgen.store_stats import band_fractions
from labelgen.store import open_store, read_array
from occnet.eval.timings import times_section

METHODS = (("delta", "Delta ISM"), ("gaussian", "Gaussian ISM"), ("raytrace", "Ray trace"), ("net", "Occupancy net"))
BASELINES = ("delta", "gaussian", "raytrace")
IOU_COLS = ("occupied", "free", "unobserved")


def keyframe_period_s(store) -> float | None:
    """Median interval (s) between consecutive target frames of one scene and radar channel."""
    g = open_store(store)
    ts = read_array(g, "frames/timestamp").astype(np.int64)
    key = read_array(g, "frames/scene").astype(np.int64) * 256 + read_array(g, "frames/channel").astype(np.int64)
    d = [np.diff(ts[key == k]) for k in np.unique(key)]
    d = np.concatenate(d) if d else np.zeros(0)
    d = d[d > 0]
    return float(np.median(d)) / 1e6 if d.size else None


def _load(results_dir: Path, name: str, k: int) -> dict | None:
    p = Path(results_dir) / f"{name}_k{k}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _k_label(k: int, period: float | None) -> str:
    return f"K={k} ({k * period:.1f} s)" if period else f"K={k}"


def verdict(res: dict[str, dict[int, dict]], ks: list[int], k_paper: int = 3) -> list[str]:
    """The real report's question: does the net beat every baseline at k_paper and at the K where the
    best baseline peaks? Lines of markdown, stated from the measured results only."""
    lines = []
    base = [(res[b][k]["miou"], b, k) for b in BASELINES for k in ks if res.get(b, {}).get(k)]
    net = res.get("net", {})
    if not base or not net:
        return ["Not answerable: baseline or net results are missing."]
    peak_v, peak_b, peak_k = max(base)
    for label, k in ((f"K = {k_paper}", k_paper), (f"K = {peak_k}, where the best baseline ({peak_b}) peaks", peak_k)):
        bs = [(res[b][k]["miou"], b) for b in BASELINES if res.get(b, {}).get(k)]
        if k not in net or not bs:
            lines.append(f"- {label}: not measured.")
            continue
        bv, bn = max(bs)
        n = net[k]["miou"]
        lines.append(f"- {label}: net {n:.3f} vs best baseline {bn} {bv:.3f}: "
                     f"**{'yes' if n > bv else 'no'}** ({n - bv:+.3f}).")
    return lines


def band_table(res: dict[str, dict[int, dict]], ks: list[int]) -> list[str]:
    """Markdown rows: every method's mIoU per range band (the result files' per_range) at every K, the
    best of each band and K in bold; per band and K whether the net is at or above every baseline."""
    bands = list(dict.fromkeys(b for m, _ in METHODS for k in ks for b in (res.get(m, {}).get(k) or {}).get("per_range", {})))
    if not bands:
        return ["No result file holds per-range scores."]
    def v(m, k, b):
        return ((res.get(m, {}).get(k) or {}).get("per_range", {}).get(b) or {}).get("miou")
    L = ["| band (m) | method | " + " | ".join(f"K={k}" for k in ks) + " |", "|---|---|" + "---|" * len(ks)]
    for b in bands:
        best = {k: max((x for m, _ in METHODS if (x := v(m, k, b)) is not None), default=None) for k in ks}
        for m, title in METHODS:
            cells = []
            for k in ks:
                x = v(m, k, b)
                cells.append("-" if x is None else f"**{x:.3f}**" if x == best[k] else f"{x:.3f}")
            L.append(f"| {b} | {title} | " + " | ".join(cells) + " |")
        row = []
        for k in ks:
            n, bs = v("net", k, b), [x for m in BASELINES if (x := v(m, k, b)) is not None]
            row.append("-" if n is None or not bs else f"{'yes' if n >= max(bs) else 'no'} ({n - max(bs):+.3f})")
        L.append(f"| {b} | net >= every baseline | " + " | ".join(row) + " |")
    return L


def write_real_report(out, store, frames, synth_results=None, report_path: Path | None = None,
                      overwrite: bool = False) -> Path:
    """Write out/REPORT.md (or report_path) for the real store, from the results in folder `out`;
    returns its path. An existing report is replaced only with `overwrite`. frames: the K to tabulate."""
    from occnet.eval.report import check_results_dir
    results_dir = check_results_dir(out, f"run `occ eval --out {out}` first")
    path = Path(report_path) if report_path else results_dir / "REPORT.md"
    refuse_existing(path, overwrite)
    g = open_store(store)
    attrs = g.attrs.asdict()
    from labelgen.grid import GridSpec
    grid = GridSpec.from_dict(attrs["grid"])
    period = keyframe_period_s(store)
    ks = sorted(int(k) for k in frames)
    res = {m: {k: r for k in ks if (r := _load(results_dir, m, k))} for m, _ in METHODS}
    syn = {m: {k: r for k in ks if (r := _load(synth_results, m, k))} for m, _ in METHODS} if synth_results else {}
    n_frames = int(g["labels"].shape[0])
    build = attrs.get("build", {})
    L = [f"# Real scene: {', '.join(attrs.get('scenes', []))} ({attrs.get('version')}, {attrs.get('dataroot')})", "",
         f"Every frame is a test frame: {n_frames} target frames (stride {attrs.get('stride')}, "
         f"sweeps {build.get('sweeps', 'all')}; median keyframe interval "
         f"{'%.3f s' % period if period else 'unknown'}). No real frame trains a model and no parameter is chosen "
         "on one: the ISMs use the parameters chosen on the synthetic keyframe store's val split, and the nets are "
         "trained on synthetic data only (see Provenance).", ""]
    L += ["## mIoU on the real scene", "", "| method | " + " | ".join(_k_label(k, period) for k in ks) + " |",
          "|---|" + "---|" * len(ks)]
    for m, title in METHODS:
        L.append(f"| {title} | " + " | ".join(_f(res[m][k]["miou"]) if k in res[m] else "-" for k in ks) + " |")
    L += ["", "## Does the synthetic-trained net beat every baseline?", ""] + verdict(res, ks) + [""]
    L += ["## mIoU per range band on the real scene", "",
          "Range bands by the cell-centre x of each grid row (sensor frame), as `occ eval` scores them; the best "
          "method of each band and K in bold.", ""] + band_table(res, ks) + [""]
    L += ["## Per-class IoU on the real scene", "", "| method | K (keyframes) | seconds | occupied | free | unobserved | mIoU |",
          "|---|---|---|---|---|---|---|"]
    for k in ks:
        for m, title in METHODS:
            r = res[m].get(k)
            if r is None:
                L.append(f"| {title} | {k} | {f'{k * period:.1f}' if period else '-'} | - | - | - | missing |")
                continue
            L.append(f"| {title} | {k} | {k * period:.1f} | " if period else f"| {title} | {k} | - | ")
            L[-1] += " | ".join(_f(r["iou"].get(c)) for c in IOU_COLS) + f" | {_f(r['miou'])} |"
    if syn:
        L += ["", "## The same methods on the synthetic keyframe store's test split (context)", "",
              "| method | " + " | ".join(f"K={k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for m, title in METHODS:
            L.append(f"| {title} | " + " | ".join(_f(syn[m][k]["miou"]) if k in syn[m] else "-" for k in ks) + " |")
    L += ["", "## Confusion matrices on the real scene", "",
          "Rows: true class; columns: predicted class; each entry the share of the true class's cells "
          "(ignore cells are not counted). The last column is the true class's cell count.", ""]
    for m, title in METHODS:
        for k in ks:
            r = res[m].get(k)
            if r is None:
                continue
            cm = np.array(r["metrics"]["confusion"], np.float64)
            L += [f"**{title}, {_k_label(k, period)}**", "", "| true \\ predicted | " + " | ".join(CLASS_NAMES) + " | cells |",
                  "|---|" + "---|" * (len(CLASS_NAMES) + 1)]
            for i, c in enumerate(CLASS_NAMES):
                tot = cm[i].sum()
                L.append(f"| {c} | " + " | ".join(f"{v / tot:.3f}" if tot else "-" for v in cm[i]) + f" | {int(tot)} |")
            L.append("")
    if (results_dir / "maps" / "map_eval.json").exists():  # `occ map --store` ran on this scene (make real)
        from occnet.eval.map_report import report_section as map_report_section
        L += map_report_section(results_dir, synth_results)  # the gate: the synthetic keyframe val split's choice
    if (results_dir / "calibration").is_dir():  # `occ calibrate --store --split` ran (make real)
        from occnet.learn.calibration import report_section as calibration_section
        L += calibration_section(results_dir)
    fr = band_fractions(read_array(g, "labels"), grid)
    L += ["## Label fractions of the real scene, per range band", "", "| band (m) | free | occupied | unobserved | ignore |",
          "|---|---|---|---|---|"]
    for b, d in fr.items():
        L.append(f"| {b} | " + " | ".join(f"{d[c]:.3f}" for c in ("free", "occupied", "unobserved", "ignore")) + " |")
    L += [""]
    if (results_dir / "timings.jsonl").exists():  # the stages ran through make real (scripts/timed.py)
        L += times_section(results_dir)
    L += ["## Provenance", ""]
    for m, title in METHODS:
        for k in ks:
            r = res[m].get(k)
            if r is None:
                continue
            if m == "net":
                c = r.get("checkpoint", {})
                cfg = c.get("config", {})
                L.append(f"- {title} K={k}: {c.get('path')} (sha256 {str(c.get('sha256'))[:12]}), trained on "
                         f"{cfg.get('store')}, {cfg.get('epochs')} epochs, loss {cfg.get('loss')}.")
            elif m in ("delta", "gaussian"):
                s = r.get("search", {})
                p = r.get("params", {})
                L.append(f"- {title} K={k}: parameters from {s.get('params_from', 'a val search on this store')}: "
                         f"l_occ {_f(p.get('l_occ'))}, l_free {_f(p.get('l_free'))}, tau_occ {_f(p.get('tau_occ'))}, "
                         f"tau_free {_f(p.get('tau_free'))}, sigma_r {p.get('sigma_r')}, sigma_theta {p.get('sigma_theta_deg')}.")
    write_text(path, "\n".join(L) + "\n")
    return path
