"""Every visibility-gate candidate at its own val choice, scored on other scenes (information only).

    python -m bench.gate_variants --val-pred data/pred-val.zarr --val-store data/store.zarr \
        --pred data/pred.zarr --store data/store.zarr --ism-params results --out results/gate_variants.json

The val sweep of `occ map --choose-gate` (occnet.deploy.gate.sweep_gate on `--val-pred`, the val scenes of
`--val-store`) over GATE_CANDIDATES; each candidate gets the free threshold the
criterion picks among its own rows (select_operating_point against the bar), and the one the criterion
picks among them all is marked. Then the net's map of each scene of `--pred` (a test split or a real
scene, against `--store`'s lidar reference: nothing there chooses) is fused once per candidate at its
val point and scored beside the ungated net and the baselines (Delta, Gaussian ISM, ray trace): map
mIoU, false-free share, occupied recall, free recall, free precision at the Gaussian's free recall and
the free cells 40+ m from the radar track (occnet.deploy.map_scores, as map_eval.json scores them).
Prints both tables and writes them as JSON. One fusion per candidate and scene: minutes, not a bench
of speed (bench/predict.py times fusion), and it needs make all's (or make real's) outputs, so `make
bench` leaves it out. The keyframe net on scene-0916: --val-pred data/synth-kf-pred-val.zarr
--val-store data/synth-kf.zarr --pred data/real-pred.zarr --store data/real.zarr --ism-params results-kf.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from labelgen.grid import UNOBSERVED, GridSpec
from labelgen.store import open_store, read_array
from occnet.deploy.fusion import MapParams, fuse, logit, map_classes, map_grid, time_order
from occnet.deploy.gate import BASELINES, GATE_CANDIDATES, select_operating_point, sweep_gate
from occnet.deploy.map_scores import (BAND_NAMES, add_counts, claim_counts, claim_scores, map_counts, map_scores,
                                      pr_thresholds, precision_at_recall, track_distance)
from occnet.deploy.mapping import fuse_stream, reference_scene, scene_measurements
from occnet.deploy.pred_store import open_pred, scene_slices
from occnet.eval.evaluate import load_ism_params

SCORES = ("miou", "false_free_share", "occupied_recall", "free_recall", "free_precision_at_gaussian_recall")


def label(c: dict) -> str:
    return f"{c['blocker']} {c['blocker_p_occ']:g} {c['gated_evidence']} P<{c['gated_free_thresh']:g}"


def val_choices(sweep: dict) -> list[dict]:
    """Per candidate (blocker, blocker_p_occ, gated_evidence), in the sweep's order, its val row at the
    threshold the criterion picks among its own rows (against the sweep's bar)."""
    groups: dict = {}
    for r in sweep["rows"]:
        groups.setdefault((r["blocker"], r["blocker_p_occ"], r["gated_evidence"]), []).append(r)
    return [rows[select_operating_point(rows, sweep["bar"])] for rows in groups.values()]


def measure(pred, store, isms: dict, choices: list[dict], params: MapParams = MapParams()) -> dict:
    """{model: scores} of the maps of every scene of `pred` with a reference in `store`: the baselines,
    the ungated net and the net gated at each choice (label())."""
    g, ref_g = open_pred(pred), open_store(store)
    sgrid = GridSpec.from_dict(g.attrs["grid"])
    thresholds = pr_thresholds(params)
    _, l_occ = params.thresholds()
    nets = {"ungated": None} | {label(c): c for c in choices}
    counts, claims = {}, {}
    for name, rows in scene_slices(g).items():
        ref = reference_scene(ref_g, name)
        if ref is None:
            continue
        poses = read_array(g, "frames/pose", rows)
        order = time_order(read_array(g, "frames/timestamp", rows), read_array(g, "frames/channel", rows))
        mgrid = map_grid(poses, sgrid, params.res)
        ref_cls = fuse(ref[0], ref[1], mgrid, GridSpec.from_dict(ref_g.attrs["grid"]), params).classes()
        dist = track_distance(mgrid, poses[:, :2, 3])
        clusters = read_array(g, "inputs", rows)
        maps = {}
        for b in BASELINES:
            kind, frames = scene_measurements(g, rows, b, "probabilistic", isms.get(b), params)
            m = fuse_stream(kind, frames, poses, order, mgrid, sgrid, params, "probabilistic")
            maps[b] = (m.classes(), m)
        kind, frames = scene_measurements(g, rows, "net", "probabilistic", None, params)
        for key, c in nets.items():
            p = replace(params, visibility="none") if c is None else replace(
                params, visibility="gated", **{k: c[k] for k in ("blocker", "blocker_p_occ", "gated_evidence",
                                                                 "gated_free_thresh")})
            m = fuse_stream(kind, frames, poses, order, mgrid, sgrid, p, "probabilistic", None if c is None else clusters)
            maps[key] = (m.classes() if c is None else map_classes(m.lo, m.seen, logit(c["gated_free_thresh"]), l_occ), m)
        mapped = ref_cls != UNOBSERVED
        for cls, _ in maps.values():
            mapped |= cls != UNOBSERVED
        for key, (cls, m) in maps.items():
            counts[key] = add_counts(counts.get(key), map_counts(cls, ref_cls, mapped))
            claims[key] = add_counts(claims.get(key), claim_counts(cls, ref_cls, dist, m.lo, m.seen, thresholds))
    cg = claims["gaussian"]
    g_rec = float(np.sum(cg["band_map_free_ref_free"]) / cg["pr_ref_free"])
    out = {}
    for key in counts:
        s, c = map_scores(counts[key]), claims[key]
        cs = claim_scores(c, thresholds)
        out[key] = {"miou": s["miou"], "false_free_share": s["false_free_share"], "occupied_recall": s["occupied_recall"],
                    "free_recall": float(np.sum(c["band_map_free_ref_free"]) / c["pr_ref_free"]),
                    "free_precision_at_gaussian_recall": precision_at_recall(cs["free_pr"], g_rec),
                    "map_free_40+": cs["bands"][BAND_NAMES[-1]]["map_free"]}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in ("--val-pred", "--val-store", "--pred", "--store", "--ism-params", "--out"):
        ap.add_argument(f, type=Path, required=True)
    a = ap.parse_args(argv)
    vg, vref = open_pred(a.val_pred), open_store(a.val_store)
    isms = {m: load_ism_params(a.ism_params, m, int(vg.attrs["frames"])) for m in ("delta", "gaussian")}
    sweep = sweep_gate(vg, vref, a.val_pred, a.val_store, isms, MapParams(), candidates=GATE_CANDIDATES)
    choices = val_choices(sweep)
    chosen = label(sweep["rows"][sweep["chosen"]])
    res = measure(a.pred, a.store, isms, choices)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    val = {"bar": {k: sweep["bar"].get(k) for k in SCORES + ("miou_of",)},
           "baselines": {b: {k: s.get(k) for k in SCORES} for b, s in sweep["baselines"].items()},
           "ungated": {k: sweep["ungated"].get(k) for k in SCORES}, "chosen": chosen,
           "candidates": {label(c): {k: c.get(k) for k in SCORES + ("shortfall", "slack")} for c in choices}}
    tmp.write_text(json.dumps({"val_pred": str(a.val_pred), "pred": str(a.pred), "store": str(a.store),
                               "val": val, "models": res}, indent=1))
    tmp.replace(a.out)
    f3 = (lambda v: "-" if v is None else f"{v:.3f}")
    print(f"val ({a.val_pred}): bar mIoU {f3(val['bar']['miou'])} ({val['bar']['miou_of']}), chosen: {chosen}")
    print("candidate | val: mIoU / false free / occ recall / free recall / free prec @ Gaussian recall / shortfall / slack")
    for k, r in val["candidates"].items():
        print(k, "|", " / ".join(f3(r[x]) for x in SCORES + ("shortfall", "slack")))
    print(f"\n{a.pred}: model | mIoU | false free | occ recall | free recall | free prec @ Gaussian recall | free cells 40+ m")
    for k, r in res.items():
        print(k + (" (val's choice)" if k == chosen else ""), "|", " | ".join(f3(r[x]) for x in SCORES), "|",
              r["map_free_40+"])


if __name__ == "__main__":
    main()
