"""The map section of REPORT.md, read from the map_eval.json files `occ map` wrote (occnet/deploy/mapping.py
makes them; this module reads JSON only, so the report never imports the mapper)."""
from __future__ import annotations

import json
from pathlib import Path


def _score_rows(ev: dict, suffix: str = "") -> list[str]:
    fmt = (lambda v: "—" if v is None else f"{v:.3f}")
    return [f"| {m}{suffix} | {fmt(r['iou']['free'])} | {fmt(r['iou']['occupied'])} | **{fmt(r['miou'])}** | "
            f"{fmt(r.get('false_free_share'))} | {fmt(r.get('occupied_recall'))} | {fmt(r.get('miou3'))} | "
            f"{r['cells']} |" for m, r in ev["models"].items()]


def claims_section(ev: dict, maps_dir: Path) -> list[str]:
    """REPORT.md lines: where each map claims free space (map_eval's bands, free PR curve and plot), or
    nothing for a map_eval without them."""
    ms = {m: r for m, r in ev["models"].items() if "bands" in r}
    if not ms:
        return []
    fmt = (lambda v: "—" if v is None else f"{v:.2f}")
    k = (lambda n: f"{n / 1000:.1f}k")
    p = ev.get("params", {})
    vis = p.get("visibility", "none")
    L = [f"Where the free space is claimed (the net's free evidence: visibility {vis}"
         + (f", blocker {p.get('blocker')}" + (f" p_occ > {p.get('blocker_p_occ')}" if p.get("blocker") == "hard" else "")
            + f", gated evidence {p.get('gated_evidence', 'free')}, the net's map free below P = {p.get('gated_free_thresh')}"
            if vis == "gated" else "") + "; labelgen/visibility.py). Map cells by distance from the radar track "
         "(the nearest position of any radar over the drive); per band the reference's free / unobserved cells and "
         "each map's free cells, false-free share and free recall:", ""]
    first = next(iter(ms.values()))["bands"]
    L += ["| distance from track | ref free / unobserved | " + " | ".join(f"{m}: free, false share, recall" for m in ms) + " |",
          "|---|---|" + "---|" * len(ms)]
    for b, rb in first.items():
        L.append(f"| {b} m | {k(rb['ref_free'])} / {k(rb['ref_unobserved'])} | " + " | ".join(
            f"{k(r['bands'][b]['map_free'])}, {fmt(r['bands'][b]['false_free_share'])}, {fmt(r['bands'][b]['free_recall'])}"
            for r in ms.values()) + " |")
    g = ev.get("gaussian_free_recall")
    L += ["", "Free-space precision and recall: each map at its own threshold, and the best precision of any "
          "log-odds threshold reaching the Gaussian ISM map's free recall"
          + (f" ({g:.3f})" if g is not None else " (no Gaussian map in this run)") + ":", "",
          "| sensor model | free precision | free recall | free precision at the Gaussian's recall |", "|---|---|---|---|"]
    f3 = (lambda v: "—" if v is None else f"{v:.3f}")
    for m, r in ms.items():
        ff = r.get("false_free_share")
        L.append(f"| {m} | {f3(None if ff is None else 1 - ff)} | {f3(r.get('free_recall'))} | "
                 f"{f3(r.get('free_precision_at_gaussian_recall'))} |")
    L.append("")
    if (maps_dir / "free_pr.png").exists():
        L += [f"![free-space precision-recall curves]({maps_dir.name}/free_pr.png)", ""]
    return L


def bar_rows(net: dict, baselines: dict) -> list[str]:
    """REPORT.md lines: the net's map against the bars of a map that claims no more than the classic ISM
    (false free at or below the Gaussian ISM map's, occupied recall and free precision at the Gaussian's
    recall at or above it, map mIoU above every baseline's), one row each; `baselines`: name -> scores
    of the maps of the same scenes. Nothing without a Gaussian map."""
    from occnet.deploy.gate import bar_scores  # the chooser's bar: the best baseline's mIoU named by it
    g = baselines.get("gaussian")
    if g is None:
        return []
    bar = bar_scores(g, baselines)
    rows = [("false-free share", net.get("false_free_share"), g.get("false_free_share"), "gaussian", "<="),
            ("occupied recall", net.get("occupied_recall"), g.get("occupied_recall"), "gaussian", ">="),
            ("map mIoU", net.get("miou"), bar["miou"], bar["miou_of"], ">"),
            ("free precision at the Gaussian's recall", net.get("free_precision_at_gaussian_recall"),
             g.get("free_precision_at_gaussian_recall"), "gaussian", ">=")]
    f3 = (lambda v: "—" if v is None else f"{v:.3f}")
    ok = {"<=": lambda a, b: a <= b, ">=": lambda a, b: a >= b, ">": lambda a, b: a > b}
    L = ["| bar | net | bar (whose) | met |", "|---|---|---|---|"]
    for name, a, b, who, op in rows:
        met = "—" if a is None or b is None else ("yes" if ok[op](a, b) else "**no**")
        L.append(f"| {name} {op} | {f3(a)} | {f3(b)} ({who}) | {met} |")
    return L + [""]


def _read_gate(path: Path) -> dict | None:
    """gate.json of `occ map --choose-gate`, or None where it is missing or not such a file (the report
    then names the gate by its parameters alone)."""
    try:
        gate = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return gate if isinstance(gate, dict) and isinstance(gate.get("gate"), dict) else None


def gated_section(results_dir: Path, ev_ungated: dict, gate_dir: Path | None = None) -> list[str]:
    """REPORT.md lines for maps-gated/map_eval.json (`occ map --visibility gated`, at the gate its val split
    chose where its parameters are those of gate_dir/maps-val/gate.json, results_dir by default), or
    nothing where it was not run: the bars against the baselines' maps of the same scenes (the ungated
    run's, else the gated run's own) and where its free space is claimed."""
    f = results_dir / "maps-gated" / "map_eval.json"
    if not f.exists():
        return []
    ev = json.loads(f.read_text())
    if "net" not in ev.get("models", {}):
        return ["### The net's map with the visibility gate", "", f"`{f}` holds no net map.", ""]
    p = ev.get("params", {})
    from occnet.deploy.gate import GATE_FIELDS
    gate = _read_gate(Path(gate_dir or results_dir) / "maps-val" / "gate.json")
    chosen = gate is not None and all(gate["gate"].get(k) == p.get(k) for k in GATE_FIELDS[1:])  # not "visibility"
    row = (gate or {}).get("chosen") or {}
    shortfall, slack = row.get("shortfall"), row.get("slack")  # slack: the margin on its tightest term (worst_slack)
    val = ""
    if chosen:
        val = (f": the choice of the val split ({', '.join(gate.get('scenes') or []) or 'its scenes'}), "
               + (("which met the val bar" + ("" if slack is None else f", by {slack:.3f} on its tightest term"))
                  if gate.get("meets_bar") else "which missed the val bar (shortfall "
                  + ("—" if shortfall is None else f"{shortfall:.3f}") + ")"))
    L = ["### The net's map with the visibility gate", "",
         f"`occ map --visibility gated` at blocker {p.get('blocker')}"
         + (f" (p_occ > {p.get('blocker_p_occ')})" if p.get("blocker") == "hard" else "")
         + f", gated evidence {p.get('gated_evidence')}, free below P = {p.get('gated_free_thresh')}{val}"
         + " (occnet/deploy/gate.py).", ""]
    same = sorted(ev_ungated.get("scenes") or ()) == sorted(ev.get("scenes") or ())  # the scene names (its keys)
    base = {m: r for m, r in (ev_ungated if same else ev)["models"].items() if m != "net"}
    rows = bar_rows(ev["models"]["net"], base)
    if rows:
        L += ["The net's gated map against the baselines' maps of the same scenes:", ""] + rows
    L += claims_section({**ev, "models": {(f"{m} (gated)" if m == "net" else m): r for m, r in ev["models"].items()}},
                        results_dir / "maps-gated")
    return L


def report_section(results_dir, gate_dir=None) -> list[str]:
    """REPORT.md lines: 'map mIoU by sensor model' from results_dir/maps/map_eval.json (and, when there,
    maps-classes/map_eval.json: the same maps with --fusion classes; maps-gated/map_eval.json: the net's
    map at the gate chosen in gate_dir/maps-val, gated_section), and the drive video."""
    results_dir = Path(results_dir)
    L = ["## Map mIoU by sensor model", ""]
    f = results_dir / "maps" / "map_eval.json"
    if not f.exists():
        return L + ["Not run (no `maps/map_eval.json`; run `occ map --store STORE`).", ""]
    ev = json.loads(f.read_text())
    fc = results_dir / "maps-classes" / "map_eval.json"
    ev_c = json.loads(fc.read_text()) if fc.exists() else None
    p = ev["params"]
    fusion = ev.get("fusion", "classes")
    net = ev.get("net") or {}
    cal = net.get("calibration") or {}
    upd = ("ln((p_occ + p_unobs/2) / (p_free + p_unobs/2))" if p.get("net_update") == "mixture" else
           "the expected OctoMap update p_occ·logit(p_hit) + p_free·logit(p_miss)")
    how = (f"probabilistic fusion: each frame's log-odds from the model's own evidence (the net: "
           f"{upd} of its temperature-calibrated probabilities"
           + (f", T = {cal['temperature']:.3f} fit on the synthetic val split" if cal.get("temperature") else
              ", uncalibrated: the checkpoint carries no temperature")
           + f"; the ISMs: their own per-frame log-odds), each frame clipped to one hit / miss; a map cell is "
             f"occupied above P = {p.get('occupied_thresh', 0.65)}, free below {p.get('free_thresh', 0.196)}"
             + (f" (the net's visibility-gated map: below {p['gated_free_thresh']})" if p.get("visibility") == "gated"
                else "")
           if fusion == "probabilistic" else "classes fusion: each frame's argmax class a hit or a miss")
    L += [f"One global map per scene from all five radars (`occ map --fusion {fusion}`, K={ev['K']}"
          + (f", net {net.get('path')}" if net.get("path") else "") + f"): log-odds accumulation with clamping "
          f"(hit {p['p_hit']}, miss {p['p_miss']}, clamp {p['p_min']}–{p['p_max']}, {p['res']} m cells), {how}. "
          f"Scored against the reference map, the store's lidar ground-truth grids fused by the classes mapper "
          f"({len(ev['scenes'])} scenes). mIoU: free/occupied over the cells the reference observes; false-free "
          f"share: of the map's free cells, the share the reference does not call free (lower is better); "
          f"occupied recall: of the reference's occupied cells, the share the map calls occupied; 3-class mIoU: "
          f"free/occupied/unobserved over every cell any model or the reference maps.", "",
          "| sensor model | free IoU | occupied IoU | mIoU | false-free share | occupied recall | 3-class mIoU | cells |",
          "|---|---|---|---|---|---|---|---|"]
    L += _score_rows(ev, f" ({fusion})" if ev_c is not None else "")
    if ev_c is not None and ev_c.get("fusion", "classes") != fusion:
        L += _score_rows(ev_c, f" ({ev_c.get('fusion', 'classes')})")
    L.append("")
    L += claims_section(ev, results_dir / "maps")
    rows = bar_rows(ev["models"]["net"], {m: r for m, r in ev["models"].items() if m != "net"}) \
        if fusion == "probabilistic" and "net" in ev["models"] else []
    if rows:
        L += ["The net's map against the baselines' maps (false free at or below the Gaussian ISM's, occupied "
              "recall and free precision at or above it, map mIoU above every baseline's):", ""] + rows
    L += gated_section(results_dir, ev, gate_dir)
    w = ev.get("window") or {}
    if w.get("train_window_s") is not None:
        L += [f"The net's window: K={w['frames']}, {w['input_window_s']:.2f} s of radar here, trained on "
              f"{w['train_window_s']:.2f} s windows (`occ predict` refuses more than {w['factor']:g}x apart).", ""]
    for m, q in (ev.get("ism_params") or {}).items():
        L.append(f"- {m} ISM per frame: p_occ {q['p_occ']:.3f}, p_free {q['p_free']:.3f}, thresholds t_occ "
                 f"{q['t_occ']:.4g} / t_free {q['t_free']:.4g}" + (f", sigma_r {q['sigma_r']} m, sigma_theta "
                 f"{q['sigma_theta_deg']} deg" if q.get("sigma_r") else ""))
    L.append("")
    pngs = sorted((results_dir / "maps").glob("*/net.png"))
    if pngs:
        rel = pngs[0].relative_to(results_dir)
        L += [f"![net map of {pngs[0].parent.name}]({rel}) ![reference map]({rel.parent / 'reference.png'})", "",
              "Left: the net's map, right: the lidar reference (ROS map convention: white free, black occupied, "
              "grey unknown; global x to the right, y up).", ""]
    vids = sorted(results_dir.glob("drive.*"))
    if vids:
        L += [f"Video of a drive: [{vids[0].name}]({vids[0].name}) (radar clusters, the net's grid of each radar, "
              f"the fused map growing).", ""]
    return L
