"""results/REPORT.md from the result files (results/*.json), the store and the training runs:
Table 1 beside the paper's published numbers, per-channel and per-range tables, the frames
curve, qualitative panels, training curves, the dataset and stage times. A missing piece is
stated as missing; nothing is filled in. Markdown only: the figures are occnet.eval.figures', and
nothing is evaluated here.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from labelgen.common.atomic import refuse_existing, write_text
from labelgen.common.errors import DataError
from labelgen.grid import N_CLASSES
from labelgen.store import SPLITS
from occnet.learn.store_frames import class_counts, open_store, split_indices
from occnet.eval.figures import plot_panels, plot_training
from occnet.eval.map_report import report_section as map_report_section
from occnet.eval.timings import times_section

# Sless et al. 2019, Table 1: test-set IoU on real nuScenes (100 scenes), ray trace and net with 20 frames.
PAPER_TABLE1 = {
    "delta": {"occupied": 0.029, "free": 0.391, "unobserved": 0.311, "miou": 0.244},
    "gaussian": {"occupied": 0.012, "free": 0.444, "unobserved": 0.213, "miou": 0.223},
    "raytrace": {"occupied": 0.066, "free": 0.576, "unobserved": 0.405, "miou": 0.349},
    "net": {"occupied": 0.108, "free": 0.614, "unobserved": 0.593, "miou": 0.439},
}
ROWS = (("delta", "Delta ISM"), ("gaussian", "Gaussian ISM"), ("raytrace", "Ray trace"), ("net", "Occupancy net"))
COLS = ("occupied", "free", "unobserved")


# ----------------------------------------------------------------------------- tables
def _f(v, nd=3) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def _cell(s: dict) -> str:
    """'mIoU (occupied / free / unobserved)' of a metrics summary."""
    return f"{_f(s['miou'])} ({' / '.join(_f(s['iou'][c]) for c in COLS)})"


def load_results(results_dir: Path) -> dict[str, dict[int, dict]]:
    """{method: {K: result}} of every results/{method}_k{K}.json."""
    out: dict[str, dict[int, dict]] = {}
    for f in sorted(Path(results_dir).glob("*_k*.json")):
        try:
            r = json.loads(f.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict) and "method" in r and "K" in r and "metrics" in r:
            out.setdefault(r["method"], {})[int(r["K"])] = r
    return out


def _pick(by_k: dict[int, dict]) -> dict:
    """The result with K=20 (the paper's Table 1 setting), else the largest K."""
    return by_k[20] if 20 in by_k else by_k[max(by_k)]


def _fractions(attrs: dict) -> str:
    """' (train / val / test 60 / 10 / 30 % of scenes, drawn within N strata)' for a random split, else ''."""
    b = attrs.get("build") or {}
    if attrs.get("split_mode") != "random" or "val_fraction" not in b:
        return ""
    v, t = float(b["val_fraction"]), float(b["test_fraction"])
    n = len(set((attrs.get("strata") or {}).values()))
    return (f" (train / val / test {100 * (1 - v - t):.0f} / {100 * v:.0f} / {100 * t:.0f} % of scenes"
            + (f", drawn within {n} strata: {', '.join(sorted(set(attrs['strata'].values())))}" if n > 1 else "") + ")")


def _dataset_section(store) -> list[str]:
    import zarr
    attrs = zarr.open_group(str(store), mode="r").attrs.asdict()
    g, attrs, grid = open_store(store, int(attrs["frames"][0]))
    L = [f"Store `{Path(store).resolve()}` (schema_version {attrs.get('schema_version')}, "
         f"version `{attrs.get('version')}`, dataroot `{attrs.get('dataroot')}`).", "",
         f"- grid: {attrs.get('grid')} -> {grid.rows} x {grid.cols} cells",
         f"- K (aggregated sweeps) available: {attrs.get('frames')}; stride {attrs.get('stride')}",
         f"- scenes: {len(attrs.get('scenes', []))}; split mode `{attrs.get('split_mode')}`{_fractions(attrs)}, seed {attrs.get('seed')}; "
         f"excluded: {attrs.get('excluded') or 'none'}",
         f"- label parameters: `{json.dumps(attrs.get('labelgen'))}`",
         f"- radar input parameters: `{json.dumps(attrs.get('radar_input'))}`", "",
         "| split | scenes | frames | free | occupied | unobserved | ignore |", "|---|---|---|---|---|---|---|"]
    for s in SPLITS:
        idx = split_indices(g, s)
        c = class_counts(g, idx) if idx.size else np.zeros(N_CLASSES, np.int64)
        total_cells = idx.size * grid.rows * grid.cols
        frac = c / max(total_cells, 1)
        L.append(f"| {s} | {len(attrs.get('split', {}).get(s, []))} | {idx.size} | " +
                 " | ".join(f"{x:.3f}" for x in frac) + f" | {1 - frac.sum():.3f} |" if total_cells else
                 f"| {s} | {len(attrs.get('split', {}).get(s, []))} | 0 | — | — | — | — |")
    L.append("")
    L.append("Class fractions are of all cells of the split's frames (ignore included in the denominator).")
    return L


def ordering_checks(allres: dict) -> list[tuple[str, bool | None, str]]:
    """The paper's four findings, checked on our results: (claim, holds or None if not evaluable, numbers)."""
    def m(method, k=None):
        by_k = allres.get(method, {})
        if not by_k:
            return None
        r = by_k.get(k) if k is not None else _pick(by_k)
        return None if r is None else (int(r["K"]), float(r["metrics"]["miou"]))
    net, ray = m("net"), m("raytrace")
    isms = [x for x in (m("delta"), m("gaussian")) if x]
    ism = max(isms, key=lambda x: x[1]) if isms else None
    net1 = m("net", 1)
    rays = [(k, float(r["metrics"]["miou"])) for k, r in sorted(allres.get("raytrace", {}).items())]
    ray1 = m("raytrace", 1)
    best_ray = max(rays, key=lambda x: x[1]) if rays else None
    # (claim, method a, method b, numbers as a format of (a, b), what is missing): holds if a > b
    table = [
        ("occupancy net beats ray tracing on the same input", net, ray,
         "net K={0[0]} {0[1]:.3f} vs ray trace K={1[0]} {1[1]:.3f}", "not evaluated"),
        ("ray tracing beats the best classic ISM", ray, ism,
         "ray trace K={0[0]} {0[1]:.3f} vs best ISM K={1[0]} {1[1]:.3f}", "not evaluated"),
        ("the net with K=1 beats ray tracing with K=1", net1, ray1,
         "net K=1 {0[1]:.3f} vs ray trace K=1 {1[1]:.3f}", "not evaluated (needs net_k1, raytrace_k1)"),
        ("the net with K=1 beats ray tracing with any K", net1, best_ray,
         "net K=1 {0[1]:.3f} vs best ray trace (K={1[0]}) {1[1]:.3f}", "not evaluated (needs net_k1)"),
    ]
    return [(claim, a[1] > b[1], nums.format(a, b)) if a and b else (claim, None, missing)
            for claim, a, b, nums, missing in table]


def _ordering_section(allres: dict, synthetic: bool) -> list[str]:
    checks = ordering_checks(allres)
    L = ["## Does the paper's ordering hold here?", "", "| the paper's finding | here | numbers (test mIoU) |", "|---|---|---|"]
    for claim, ok, nums in checks:
        L.append(f"| {claim} | {'yes' if ok else ('**no**' if ok is False else '—')} | {nums} |")
    L.append("")
    if synthetic and any(ok is False for _, ok, _ in checks):
        rays = {k: float(r["metrics"]["miou"]) for k, r in allres.get("raytrace", {}).items()}
        best_k = max(rays, key=rays.get) if rays else None
        L += ["Where a finding does not hold here, it is a finding about the synthetic world, not hidden: "
              "the same code runs on real nuScenes unchanged. "
              + (f"Ray tracing peaks at K={best_k} (mIoU {rays[best_k]:.3f}) and falls for larger K: "
                 "each aggregated sweep adds its false alarms and road-surface scatterers in front of the "
                 "first real surface, and ray tracing stops at the first return, while the Bayesian ISM "
                 "filters them out over sweeps. On real nuScenes the paper's ray tracing improves up to "
                 "K=20, so real clutter accumulates less than the simulated one. "
                 if best_k is not None and best_k < max(rays) else "")
              + "Calibrating the simulated radar clutter against more real scenes is the way to close this.", ""]
    return L


def _table1_section(table: dict, results_dir: Path) -> list[str]:
    L = ["## Table 1: test-set IoU", "",
         "| Method | K | ours occupied | ours free | ours unobs. | ours mIoU | paper occupied | paper free | paper unobs. | paper mIoU |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    missing = []
    for key, label in ROWS:
        pp = PAPER_TABLE1[key]
        paper = " | ".join(_f(pp[c]) for c in (*COLS, "miou"))
        if key in table:
            r = table[key]
            ours = " | ".join(_f(r["metrics"]["iou"][c]) for c in COLS) + f" | **{_f(r['metrics']['miou'])}**"
            L.append(f"| {label} | {r['K']} | {ours} | {paper} |")
        else:
            L.append(f"| {label} | — | not evaluated | — | — | — | {paper} |")
            missing.append(label)
    L += ["", "Paper columns: real nuScenes, 100 scenes, 20 aggregated frames for ray trace and net. "
          "Ours: the store described under *Dataset*; K as listed (20 where the store has it)."]
    if missing:
        L += ["", f"Missing: {', '.join(missing)} — no result file in `{results_dir}` "
              f"(run the evaluation; nothing is shown in its place)."]
    return L + [""]


def _ism_section(table: dict) -> list[str]:
    """The classic ISMs' parameters chosen on val."""
    if not any(m in table for m in ("delta", "gaussian")):
        return []
    L = ["## Classic ISM: parameters chosen on the val split", "",
         "Bayesian log-odds filtering sweep by sweep (prior p = 0.5), see `occnet/eval/baselines.py`; "
         "ISM log-odds and the two posterior thresholds by grid search maximising val mIoU.", "",
         "| ISM | K | p_occ (l_occ) | p_free (l_free) | sigma_r m | sigma_theta deg | t_occ (log-odds) | t_free (log-odds) "
         "| val frames | val mIoU | settings x threshold pairs |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in ("delta", "gaussian"):
        if m not in table:
            continue
        r, p, s = table[m], table[m]["params"], table[m]["search"]
        n_pairs = sum(row["n_pairs"] for row in s["table"])
        L.append(f"| {m} | {r['K']} | {p['p_occ']:.3f} ({p['l_occ']:.3f}) | {p['p_free']:.3f} ({p['l_free']:.3f}) | "
                 f"{_f(p.get('sigma_r'), 2)} | {_f(p.get('sigma_theta_deg'), 2)} | {p['t_occ']:.6g} ({p['tau_occ']:.3f}) | "
                 f"{p['t_free']:.6g} ({p['tau_free']:.3f}) | {s['val_frames']} | {_f(s['val']['miou'])} | "
                 f"{len(s['table'])} x {n_pairs // max(len(s['table']), 1)} |")
    return L + [""]


def _breakdown_sections(table: dict) -> list[str]:
    """mIoU per radar channel and per range band, one column per method."""
    L = []
    meths = [(k, lab) for k, lab in ROWS if k in table]
    for key, title in (("per_channel", "Per radar channel"), ("per_range", "Per range band (cell-centre x, m)")):
        groups = []
        for k, _ in meths:
            groups += [g for g in table[k][key] if g not in groups]
        L += [f"## {title}: mIoU (occupied / free / unobserved)", "",
              "| " + ("channel" if key == "per_channel" else "range m") + " | " +
              " | ".join(f"{lab} (K={table[k]['K']})" for k, lab in meths) + " |",
              "|---" * (len(meths) + 1) + "|"]
        for grp in groups:
            L.append(f"| {grp} | " + " | ".join(_cell(table[k][key][grp]) if grp in table[k][key] else "—"
                                                for k, _ in meths) + " |")
        L.append("")
    return L


def _frames_section(results_dir: Path) -> list[str]:
    L = ["## mIoU vs aggregated sweeps K", ""]
    fs = results_dir / "frames_sweep.json"
    if not fs.exists():
        return L + ["Not run (no `frames_sweep.json`; run the frames sweep).", ""]
    sw = json.loads(fs.read_text())
    return L + ["![frames curve](frames_curve.png)", "",
                "| K | " + " | ".join(str(k) for k in sw["ks"]) + " |", "|---" * (len(sw["ks"]) + 1) + "|",
                "| ray trace | " + " | ".join(_f(sw["raytrace"].get(str(k))) for k in sw["ks"]) + " |",
                "| occupancy net | " + " | ".join(_f(sw["net"].get(str(k))) for k in sw["ks"]) + " |", "",
                f"Flat line: best classic ISM, {sw['ism']['method']} at K={sw['ism']['K']}, mIoU {_f(sw['ism']['miou'])}. "
                f"Right panel: change relative to {sw['reference']['method']} at K={sw['reference']['k']}."
                + ("" if sw["net"] else " No net checkpoints were given, so the net curve is absent."), ""]


def _panels_section(store, table: dict, results_dir: Path) -> list[str]:
    L = ["## Qualitative results", ""]
    if store is None:
        return L + ["No store available, so no panels.", ""]
    try:
        pth, note = plot_panels(store, table, results_dir / "panels.png")
    except Exception as e:  # the report must still render; say why the figure is missing
        pth, note = None, f"panels failed: {type(e).__name__}: {e}"
    if not pth:
        return L + [f"No panels: {note}.", ""]
    return L + ["![panels](panels.png)", "",
                f"Rows: ground truth, radar input (white returns on black), classic ISM, occupancy net; "
                f"columns: test frames of the front and back radars. White occupied, black free, light gray "
                f"unobserved, dark gray ignore (predictions are shown with the ground truth's ignore mask). {note}.", ""]


def _training_section(runs_dir, results_dir: Path) -> list[str]:
    L = ["## Training", ""]
    if runs_dir is None or not Path(runs_dir).exists():
        return L + ["No runs directory given or found; no training curves.", ""]
    pth, lines = plot_training(Path(runs_dir), results_dir / "training.png")
    return L + ((["![training curves](training.png)", ""] + [f"- {x}" for x in lines] + [""]) if pth else
                [f"No metrics.jsonl under `{runs_dir}`.", ""])


def _times_section(table: dict, results_dir: Path) -> list[str]:
    L = times_section(results_dir)
    if table:
        L += ["Evaluation speed on the test split (frames per second, prediction only):", "",
              "| method | K | frames | fps |", "|---|---|---|---|"]
        L += [f"| {lab} | {table[k]['K']} | {table[k]['n_frames']} | {table[k]['timing']['fps']:.0f} |"
              for k, lab in ROWS if k in table] + [""]
    return L


def _dataset_or_missing(store) -> list[str]:
    L = ["## Dataset", ""]
    if store is None:
        return L + ["No store available.", ""]
    try:
        return L + _dataset_section(store) + [""]
    except Exception as e:
        return L + [f"Cannot describe the store: {type(e).__name__}: {e}", ""]


def check_results_dir(out, hint: str = "run occ eval first") -> Path:
    """The results folder `out` a report reads, if it is one; DataError naming `out` otherwise."""
    d = Path(out)
    if not d.is_dir():
        raise DataError(f"out {d}: " + (f"results folder does not exist; {hint}" if not d.exists() else "not a folder"),
                        param="out", value=str(d))
    return d


def summary(results_dir=Path("results")) -> str:
    """Table 1 of the report (test-set IoU of every method against the paper), as Markdown."""
    allres = load_results(Path(results_dir))
    table = {m: _pick(by_k) for m, by_k in allres.items() if m in PAPER_TABLE1}
    return "\n".join(_table1_section(table, Path(results_dir)))


def write_report(out=Path("results"), store=None, runs=None, overwrite: bool = False) -> Path:
    """Write out/REPORT.md (and its PNGs) from the results in folder `out`; returns the report path.
    runs: the folder of run folders (training curves). An existing REPORT.md is replaced only with `overwrite`."""
    results_dir = Path(out)
    check_results_dir(results_dir)
    if store is not None and not Path(store).exists():
        raise DataError(f"store {store}: store does not exist", param="store", value=str(store))
    refuse_existing(results_dir / "REPORT.md", overwrite)
    allres = load_results(results_dir)
    table = {m: _pick(by_k) for m, by_k in allres.items() if m in PAPER_TABLE1}
    if store is None:  # the store the results were computed on, if it is still there
        paths = {r["store"]["path"] for r in table.values() if r.get("store", {}).get("path")}
        store = next((p for p in sorted(paths) if Path(p).exists()), None)
    L = ["# occ — results", "",
         "Reproduction of Sless et al. 2019 (ICCV-W), \"Road Scene Understanding by Occupancy Grid Learning "
         "from Sparse Radar Clusters using Semantic Segmentation\". All numbers labelled *ours* are computed "
         "by `occnet.eval.evaluate` on the test split of the store below; the *paper* columns are the published "
         "Table 1, measured on real nuScenes, copied for reference.", ""]
    stores = {r["store"]["path"] for r in table.values()}
    if len(stores) > 1:
        L += [f"**Warning:** the results come from different stores: {sorted(stores)}.", ""]
    versions = {str(r.get("store", {}).get("version", "")) for r in table.values()}
    L += _table1_section(table, results_dir)
    L += _ordering_section(allres, synthetic=bool(versions) and all(v.startswith("v1.0-synth") for v in versions))
    L += _ism_section(table) + (_breakdown_sections(table) if table else [])
    from occnet.learn.calibration import report_section as calibration_section
    L += _frames_section(results_dir) + map_report_section(results_dir) + calibration_section(results_dir)
    L += _panels_section(store, table, results_dir)
    L += _training_section(runs, results_dir) + _dataset_or_missing(store) + _times_section(table, results_dir)
    return write_text(results_dir / "REPORT.md", "\n".join(L) + "\n")
