"""The visibility gate's operating point, chosen on the synthetic val split of the net that maps.

`occ map --choose-gate` on a prediction store of a dataset store's val scenes (`occ predict --split
val`) fuses each scene's net map once per gate candidate (blocker hard | soft | return | max | persistent, the hard
blocker's p_occ threshold, the evidence gated: free only or free and occupied; GATE_CANDIDATES) and
scores it at every free threshold of FREE_THRESH_GRID against the store's lidar reference map,
beside the baselines' maps of the same scenes (Delta and Gaussian ISM, ray
trace) and the ungated net's. Each candidate costs one gated fusion of the val scenes; the
thresholds only re-read its log-odds map.
The chosen point goes to gate.json, which `occ map --visibility gated --gate-params` reads on the test
split (and on a real scene, which chooses nothing), as `--ism-params` carries the ISMs' val choice.

The candidates' rules (labelgen.visibility, occnet.deploy.fusion) and their sources: the frame's
clusters always block, OctoMap's end points (`OccupancyOcTreeBase::computeUpdate`) and costmap_2d's
cleared lines (`ObstacleLayer::raytraceFreespace`): free only up to the first return. "hard" also
stops at the net's p_occ > threshold, "soft" weighs by the transmittance prod (1 - p_occ), "return"
is free only in front of a ray's first cluster; and, to lose less of the true free space that
"soft" and "hard 0.2" give up:
  - "max": 1 - the largest p_occ in front, the Frechet-Hoeffding bound of the product for cells
    whose errors are dependent (the net's neighbouring cells share its receptive field): the net's
    small p_occ of free cells no longer multiplies up along a ray;
  - "persistent" (free and all): the blockers are the clusters and the occupied cells (P >
    occupied_thresh) of an OctoMap of the radar's returns alone that the mapper keeps beside the
    net's (hits on the clusters, misses in front of them, every radar, the frames before this one):
    a return several frames agree on, as the beam model ray-casts the expected range in the map
    (Thrun et al., Probabilistic Robotics, sec. 6.3); a facade this sweep missed still blocks, the
    net's p_occ never does (a first form that blocked at the net map's own occupied cells fed back:
    behind a blocker only occupied evidence is left, so the blockers grew; val free recall 0.29).

The criterion is issue #32's done-when, with the Gaussian ISM's val map as the bar of false free,
occupied recall and free precision, and the best baseline's val map mIoU (Delta, Gaussian, ray
trace: the done-when asks a map mIoU "above every baseline's") as the bar of mIoU:
  shortfall = max(0, false_free - false_free_gaussian) + max(0, occupied_recall_gaussian - occupied_recall)
              + max(0, free_precision_gaussian - free_precision) + max(0, max_b miou_b - miou)
(the free precisions at the Gaussian's free recall, of each map's free PR curve over its log-odds
thresholds, map_scores.precision_at_recall; 0 where the curve never reaches that recall), taken on
the val scenes pooled and, but for the precision term, on each val scene alone (the done-when asks it
of every real scene; the mIoU bar of a scene is the best baseline's of that scene), the worst of them
counting; the candidate with the least worst shortfall wins (0: every bar met, pooled and in every
val scene), ties by the largest worst slack: the smallest margin, over the same terms, scenes and the pooled
split, by which the map meets a term of the bar (`slacks`, `worst_slack`), then the highest pooled map mIoU.
So among the points that meet the bar the one furthest inside it on its tightest term wins, and when none
meets it the one nearest to it (`meets_bar` false in gate.json). Why the margin and not the best mIoU: the
gate is chosen on synthetic scenes and used on real ones, and a map's scores move between them; the point of
best mIoU among those that meet the bar is taken however near the bar's edge it lies, so a small shift that
raises its false free or lowers its precision takes it over; the point of largest margin stands the largest
shift on its tightest term (the max-min rule of robust choice).
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from labelgen.grid import FREE, UNOBSERVED, GridSpec
from labelgen.store import read_array
from occnet.deploy.fusion import MapParams, fuse, logit, map_classes, map_grid, time_order
from occnet.deploy.map_scores import (add_counts, free_pr_counts, free_pr_curve, map_counts, map_scores, pr_thresholds,
                                      precision_at_recall)

# (blocker, blocker_p_occ, gated_evidence): the frame's clusters always block; "hard" also stops at
# p_occ > threshold (1.0: the clusters alone), "soft" weighs by the transmittance prod (1 - p_occ),
# "return" sees only the cells in front of a ray's first cluster (OctoMap's end points; p_occ unused),
# "max" by 1 - the largest p_occ in front, "persistent" stops at the returns' own map's occupied cells too
# (1.0: and at no p_occ of the frame); gated_evidence "free" gates the net's free evidence only, "all" its
# occupied too. Every rule is swept: each is one gated fusion of the val scenes.
GATE_CANDIDATES = (tuple(("hard", p, "free") for p in (0.2, 0.3, 0.5, 0.7, 1.0))
                   + (("soft", 0.7, "free"), ("soft", 0.7, "all"), ("hard", 0.3, "all"), ("hard", 0.5, "all"),
                      ("return", 1.0, "free"), ("return", 1.0, "all"),
                      ("max", 1.0, "free"), ("persistent", 1.0, "free"), ("persistent", 1.0, "all")))
BASELINES = ("delta", "gaussian", "raytrace")  # the done-when's "every baseline": the map mIoU bar is their best
# P(occ) below which a gated map cell is free (its frames carry less free evidence than map_saver's
# 0.196 was made for); 0.5 calls free every cell with net free evidence
FREE_THRESH_GRID = (0.1, 0.15, 0.196, 0.25, 0.3, 0.35, 0.4, 0.45, 0.48, 0.5)
GATE_FIELDS = ("visibility", "blocker", "blocker_p_occ", "gated_evidence", "gated_free_thresh")
GATE_FILE = "gate.json"
PRECISION = "free_precision_at_gaussian_recall"
CRITERION = ("least shortfall against the baselines' val maps, shortfall = max(0, false_free_share - "
             "gaussian's) + max(0, gaussian's occupied_recall - occupied_recall) + max(0, gaussian's "
             "free_precision_at_gaussian_recall - the map's, pooled only) + max(0, the best miou of delta, gaussian "
             "and raytrace - miou) (0: all met), the worst of the pooled val scenes and each val scene alone, then "
             "the largest worst slack (the smallest signed margin of those terms, pooled and per scene, the "
             "precision pooled only), then the highest pooled map mIoU")


def slacks(row: dict, gaussian: dict, precision: bool = True) -> list[float]:
    """The signed margin of a scored map to each term of the bar (module doc; `gaussian`: bar_scores):
    the Gaussian's false free minus the map's, the map's occupied recall minus the Gaussian's, its free
    precision at the Gaussian's recall minus the Gaussian's (when `precision` and the bar has one), its mIoU
    minus the bar's; >= 0 where it meets that term. A map without free cells claims no false free space (but
    misses the mIoU bar); a reference without occupied cells asks no recall."""
    ff, rec = row["false_free_share"] or 0.0, row["occupied_recall"]
    g_ff, g_rec = gaussian["false_free_share"] or 0.0, gaussian["occupied_recall"]
    out = [g_ff - ff]
    if rec is not None and g_rec is not None:
        out.append(rec - g_rec)
    g_p = gaussian.get(PRECISION) if precision else None
    if g_p is not None:  # a curve that never reaches the Gaussian's recall (None, or no score): precision 0
        out.append((row.get(PRECISION) or 0.0) - g_p)
    if gaussian.get("miou") is not None:  # the map mIoU bar: a map that calls nothing free scores low here
        out.append((row.get("miou") or 0.0) - gaussian["miou"])
    return out


def shortfall(row: dict, gaussian: dict, precision: bool = True) -> float:
    """How far a scored map misses the bar: the sum of its negative slacks; 0 when it meets it."""
    out = 0.0
    for s in slacks(row, gaussian, precision):  # in order, one addition at a time: the same float on every Python
        out += max(0.0, -s)
    return out


def _pooled_and_scenes(row: dict, gaussian: dict):
    """(row, bar, precision) triples: the pooled scores with the precision term, then each scene's
    (row["scenes"][k] against gaussian["scenes"][k], when both carry them) without it: a val scene's free PR
    curve is too few cells to read a precision at the Gaussian's recall from."""
    return [(row, gaussian, True)] + [(r, g, False) for r, g in zip(row.get("scenes") or [], gaussian.get("scenes") or [])]


def worst_shortfall(row: dict, gaussian: dict) -> float:
    """The largest shortfall of the pooled scores and of each scene's: the bar is met on every val scene,
    as the done-when asks it of every real scene, not only on their sum."""
    return max(shortfall(r, g, p) for r, g, p in _pooled_and_scenes(row, gaussian))


def worst_slack(row: dict, gaussian: dict) -> float:
    """The smallest slack of any term of the bar, pooled or in any one scene (a share, like the scores): how
    far the map can move on the term nearest its bar before it misses it; negative where it misses one."""
    return min(min(slacks(r, g, p)) for r, g, p in _pooled_and_scenes(row, gaussian))


def bar_scores(gaussian: dict, baselines: dict) -> dict:
    """The bar (module doc): the Gaussian ISM map's scores with miou the best of the baselines' map mIoU
    (`baselines`: name -> scores, each with its per-scene "scenes"), pooled and per scene; "miou_of" names it."""
    def best(rows):
        ok = [(r["miou"], n) for n, r in rows if r.get("miou") is not None]
        return max(ok) if ok else (None, None)
    m, who = best(baselines.items())
    out = gaussian | {"miou": m, "miou_of": who}
    per = [best([(n, b["scenes"][k]) for n, b in baselines.items()]) for k in range(len(gaussian.get("scenes") or []))]
    if per:
        out["scenes"] = [s | {"miou": v, "miou_of": n} for s, (v, n) in zip(gaussian["scenes"], per)]
    return out


def select_operating_point(rows: list[dict], gaussian: dict) -> int:
    """Index of the row chosen by the criterion (module doc): least worst shortfall, then the largest worst
    slack, then the highest miou, then the first in `rows` (GATE_CANDIDATES x FREE_THRESH_GRID order).
    rows: dicts with false_free_share, occupied_recall, miou (shortfall's None; a None miou counts as the
    worst); scores equal to 1e-12 count as equal, and a worst shortfall that rounds to 0 meets the bar."""
    if not rows:
        raise ValueError("no gate candidates to choose from")

    def key(i):
        r = rows[i]
        return (round(worst_shortfall(r, gaussian), 12), -round(worst_slack(r, gaussian), 12),
                -(r["miou"] if r["miou"] is not None else -1.0))
    return min(range(len(rows)), key=key)


def meets_bar(row: dict) -> bool:
    """Whether a swept row (with its "shortfall", the worst) meets the bar, as select_operating_point rounds it."""
    return round(row["shortfall"], 12) == 0.0


def _scores(counts: dict) -> dict:
    s = map_scores(counts)
    return {k: s[k] for k in ("miou", "false_free_share", "occupied_recall")} | {
        "free_iou": s["iou"]["free"], "occupied_iou": s["iou"]["occupied"],
        "free_recall": float(counts["confusion"][0][0] / max(1, int(np.sum(counts["confusion"][0]))))}


def sweep_gate(g, ref_g, pred, store, ism_params=None, params: MapParams = MapParams(),
               candidates=GATE_CANDIDATES, free_grid=FREE_THRESH_GRID, progress=None, pool=None) -> dict:
    """Score every gate candidate x free threshold on the scenes of the open prediction store `g` (at
    `pred`) against the open dataset store `ref_g`'s (at `store`) reference maps (module doc). Returns
    {"rows": [{blocker, blocker_p_occ, gated_free_thresh, miou, false_free_share, occupied_recall,
    free_recall, ...}], "gaussian": scores, "baselines": {delta, gaussian, raytrace: scores}, "bar":
    bar_scores, "ungated": scores, "scenes": [...], "chosen": index}; ism_params: the Gaussian ISM's
    (ISMParams), or {"gaussian": ..., "delta": ...}. Scene by scene: only the scores are kept, so memory is
    one val scene's maps (per process of `pool`, occnet.deploy.mapping.scene_pool, when given) whatever the
    split's size (the chosen map is fused again to be written)."""
    from labelgen.common.errors import StoreError
    from occnet.deploy.mapping import check_pred_grid, default_ism_params
    from occnet.deploy.pred_store import scene_slices
    sgrid = check_pred_grid(g, pred)
    names = list(scene_slices(g))
    val = set((ref_g.attrs.get("split") or {}).get("val", []))
    not_val = [n for n in names if n not in val]
    if not_val:
        raise StoreError(f"{pred}: scene {not_val[0]!r} is not in the val split of {store}; the gate is chosen on "
                         f"the val split only (occ predict --store {store} --split val)")
    if GridSpec.from_dict(ref_g.attrs["grid"]) != sgrid:
        raise StoreError(f"{pred}: a prediction store from another grid than the reference store {store}")
    isms = ism_params if isinstance(ism_params, dict) else {"gaussian": ism_params}
    isms = {m: isms.get(m) or default_ism_params(m, params) for m in ("delta", "gaussian")}
    return score_candidates(g, ref_g, names, isms, params, candidates, free_grid, progress, pool=pool)


def score_candidates(g, ref_g, names, isms, params: MapParams, candidates=GATE_CANDIDATES, free_grid=FREE_THRESH_GRID,
                     progress=None, pool=None) -> dict:
    """sweep_gate's table for scenes `names` of the open prediction store g against the open dataset
    store ref_g, whatever their split (sweep_gate checks it; a test or real split only reports);
    isms: {"delta": ISMParams, "gaussian": ISMParams}. pool: occnet.deploy.mapping.scene_pool's processes
    (on these stores) to score the scenes in, or None for this process."""
    from occnet.deploy.mapping import over_scenes
    from occnet.deploy.pred_store import scene_slices
    slices = scene_slices(g)
    cand = [tuple(c) for c in candidates]
    thresholds = pr_thresholds(params)
    counts = {m: [] for m in BASELINES + ("ungated",)}  # per scene
    grid_counts = {(b, p, e, t): [] for b, p, e in cand for t in free_grid}
    pr = {k: np.zeros((2, len(thresholds)), np.int64) for k in cand + ["gaussian"]}  # map free, of them ref free
    ref_free = 0
    jobs = [(name, slices[name], isms, params, cand, tuple(free_grid), thresholds) for name in names]
    for si, sc in enumerate(over_scenes(score_scene, jobs, pool, g, ref_g)):
        for m, c in sc["counts"].items():  # integer counts, summed in scene order
            counts[m].append(c)
        for k, c in sc["grid_counts"].items():
            grid_counts[k].append(c)
        for k, c in sc["pr"].items():
            pr[k] += c
        ref_free += sc["ref_free"]
        if progress:
            progress(si + 1, len(names), names[si])
    base = {b: _pooled(counts[b]) for b in BASELINES}
    gauss = base["gaussian"]

    def at_gauss_recall(key):
        return precision_at_recall(free_pr_curve(pr[key][0], pr[key][1], ref_free), gauss["free_recall"])
    gauss[PRECISION] = at_gauss_recall("gaussian")
    table = [{"blocker": b, "blocker_p_occ": p, "gated_evidence": e, "gated_free_thresh": t} | _pooled(c)
             | {PRECISION: at_gauss_recall((b, p, e))} for (b, p, e, t), c in grid_counts.items()]
    bar = bar_scores(gauss, base)
    for r in table:
        r["shortfall"], r["slack"] = worst_shortfall(r, bar), worst_slack(r, bar)
    i = select_operating_point(table, bar)
    return {"rows": table, "gaussian": gauss, "baselines": base, "bar": bar, "ungated": _pooled(counts["ungated"]),
            "scenes": names, "chosen": i}


def score_scene(g, ref_g, name: str, rows: slice, isms: dict, params: MapParams, cand: list, free_grid: tuple,
                thresholds: np.ndarray) -> dict:
    """One scene of score_candidates: the baselines', the ungated net's and every candidate's maps fused and
    counted against the reference map -> {"counts": {baseline or "ungated": map_counts}, "grid_counts":
    {(blocker, p_occ, evidence, free threshold): map_counts}, "pr": {candidate or "gaussian": free PR counts},
    "ref_free": the reference's free cells}; integer counts, so any order sums them alike."""
    from occnet.deploy.mapping import fuse_stream, reference_scene, scene_measurements
    sgrid = GridSpec.from_dict(g.attrs["grid"])
    _, l_occ = params.thresholds()
    ref = reference_scene(ref_g, name)
    poses = read_array(g, "frames/pose", rows)
    order = time_order(read_array(g, "frames/timestamp", rows), read_array(g, "frames/channel", rows))
    mgrid = map_grid(poses, sgrid, params.res)
    ref_cls = fuse(ref[0], ref[1], mgrid, GridSpec.from_dict(ref_g.attrs["grid"]), params).classes()
    out = {"counts": {}, "grid_counts": {}, "pr": {}, "ref_free": int((ref_cls == FREE).sum())}

    def count(cls):
        return map_counts(cls, ref_cls, (ref_cls != UNOBSERVED) | (cls != UNOBSERVED))

    def pr_of(m):  # the free PR curve over the map's log-odds thresholds
        return np.stack(free_pr_counts(m.lo, m.seen, ref_cls == FREE, thresholds))
    for b in BASELINES:
        kind, frames = scene_measurements(g, rows, b, "probabilistic", isms.get(b), params)
        mb = fuse_stream(kind, frames, poses, order, mgrid, sgrid, params, "probabilistic")
        out["counts"][b] = count(mb.classes())
        if b == "gaussian":
            out["pr"]["gaussian"] = pr_of(mb)
    kind, frames = scene_measurements(g, rows, "net", "probabilistic", None, params)
    ung = replace(params, visibility="none")
    out["counts"]["ungated"] = count(fuse_stream(kind, frames, poses, order, mgrid, sgrid, ung, "probabilistic").classes())
    clusters = read_array(g, "inputs", rows)
    for b, p, e in cand:
        gp_ = replace(params, visibility="gated", blocker=b, blocker_p_occ=p, gated_evidence=e)
        m = fuse_stream(kind, frames, poses, order, mgrid, sgrid, gp_, "probabilistic", clusters)
        out["pr"][(b, p, e)] = pr_of(m)
        for t in free_grid:
            out["grid_counts"][(b, p, e, t)] = count(map_classes(m.lo, m.seen, logit(t), l_occ))
    return out


def _pooled(per_scene: list) -> dict:
    """Scores of the scenes' summed counts, with each scene's own scores under "scenes"."""
    total = None
    for c in per_scene:
        total = add_counts(total, c)
    return _scores(total) | {"scenes": [_scores(c) for c in per_scene]}


def gate_record(sweep: dict, pred, store) -> dict:
    """gate.json's content: the chosen parameters (GATE_FIELDS), the criterion, the bar (and the baselines'
    scores it is made of) and the whole table."""
    r = sweep["rows"][sweep["chosen"]]
    return {"gate": {"visibility": "gated"} | {k: r[k] for k in GATE_FIELDS[1:]},
            "meets_bar": meets_bar(r), "criterion": CRITERION, "chosen": r,
            "gaussian": sweep["gaussian"], "bar": sweep["bar"], "baselines": sweep["baselines"],
            "ungated": sweep["ungated"], "pred": str(pred), "store": str(store),
            "scenes": sweep["scenes"], "rows": sweep["rows"]}


def load_gate_params(path) -> dict:
    """The gate parameters (GATE_FIELDS -> value) of a gate.json written by `occ map --choose-gate`
    (path: the file or the folder holding it); DataError (one line) when missing or not such a file."""
    from labelgen.common.errors import DataError, OccError
    f = Path(path)
    if f.is_dir():
        f = f / GATE_FILE
    try:
        gate = json.loads(f.read_text())["gate"]
        out = {k: gate[k] for k in GATE_FIELDS}
        MapParams(**out)  # its own range checks
        return out
    except FileNotFoundError:
        raise DataError(f"gate_params {f}: no such file (choose the gate first: occ map --choose-gate on a "
                        f"val-split prediction store)", param="gate_params", value=str(f)) from None
    except (KeyError, TypeError, ValueError, OccError) as e:  # JSONDecodeError is a ValueError
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DataError(f"gate_params {f}: not a gate.json of occ map --choose-gate ({type(e).__name__}: {msg})",
                        param="gate_params", value=str(f)) from None
