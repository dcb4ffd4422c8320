"""A map scored against the reference map (the store's lidar ground truth fused by the classes mapper).

Scores (`map_eval.json`, per model, summed over scenes): `miou` free/occupied IoU over the cells the
reference observes (a map UNOBSERVED there is a miss); `false_free_share` of the map's FREE cells,
the share the reference does not call FREE (occupied or never observed by lidar);
`occupied_recall` of the reference's OCCUPIED cells, the share the map calls OCCUPIED;
`miou3` three-class (free, occupied, unobserved) mIoU over every cell that any model of the run or
the reference maps (FREE or OCCUPIED), the reference's unobserved counting as a class.
Where the free space is claimed (`claim_counts`, `claim_scores`): per band of distance from the
radar track (0-10, 10-20, 20-40, 40+ m from the nearest position of any radar of the scene's
frames), the map's free cells, their false-free share and the free recall (share of the
reference's FREE cells the map calls FREE); the free precision-recall curve of the map thresholded
at log-odds t (seen and l < t is free) for t over the clamp range and the map's own threshold; and
`free_precision_at_gaussian_recall`, the best precision of a threshold whose recall reaches the
Gaussian ISM map's free recall (PASCAL VOC's interpolated precision).
"""
from __future__ import annotations

import math

import numpy as np

from labelgen.grid import FREE, OCCUPIED, UNOBSERVED, GridSpec


def map_iou(pred: np.ndarray, ref: np.ndarray) -> dict:
    """IoU of free and occupied over the cells the reference observes (ref FREE or OCCUPIED); a predicted
    UNOBSERVED there counts as a miss. Returns per-class IoU, mIoU (of the two), the confusion and cell count."""
    obs = (ref == FREE) | (ref == OCCUPIED)
    r, p = ref[obs].astype(np.int64), pred[obs].astype(np.int64)
    cm = np.bincount(r * 3 + np.minimum(p, 2), minlength=9).reshape(3, 3)[:2]  # rows: ref free, occupied
    return confusion_iou(cm)


def confusion_iou(cm: np.ndarray) -> dict:
    """(2, 3) confusion (ref free/occupied x predicted free/occupied/unobserved) -> IoU dict."""
    cm = np.asarray(cm, np.int64)
    iou = {}
    for c, name in ((FREE, "free"), (OCCUPIED, "occupied")):
        tp = cm[c, c]
        denom = cm[c].sum() + cm[:, c].sum() - tp
        iou[name] = float(tp / denom) if denom else None
    vals = [v for v in iou.values() if v is not None]
    return {"iou": iou, "miou": float(np.mean(vals)) if vals else None, "confusion": cm.tolist(),
            "cells": int(cm.sum())}


def map_counts(pred: np.ndarray, ref: np.ndarray, mapped: np.ndarray) -> dict:
    """Integer counts behind the map scores of one scene (they add over scenes; `map_scores`):
    confusion (2, 3) over the reference-observed cells (as map_iou), confusion3 (3, 3) ref x map
    (free, occupied, unobserved) over `mapped` (bool: cells any model or the reference maps),
    the map's FREE cells and those the reference calls FREE, the reference's OCCUPIED cells and
    those the map calls OCCUPIED."""
    p, r = np.minimum(pred, 2).astype(np.int64), np.minimum(ref, 2).astype(np.int64)
    obs = r < 2
    cm = np.bincount(r[obs] * 3 + p[obs], minlength=9).reshape(3, 3)[:2]
    cm3 = np.bincount(r[mapped] * 3 + p[mapped], minlength=9).reshape(3, 3)
    free = p == FREE
    occ = r == OCCUPIED
    return {"confusion": cm, "confusion3": cm3, "map_free": int(free.sum()), "map_free_ref_free": int((free & (r == FREE)).sum()),
            "ref_occupied": int(occ.sum()), "ref_occupied_map_occupied": int((occ & (p == OCCUPIED)).sum())}


def add_counts(a: dict | None, b: dict) -> dict:
    return dict(b) if a is None else {k: a[k] + b[k] for k in b}


def map_scores(c: dict) -> dict:
    """map_counts (summed) -> the scores of map_eval.json (module doc): confusion_iou's miou, iou,
    confusion, cells, plus false_free_share, occupied_recall, miou3 (with iou3, confusion3, cells3).
    A score with an empty denominator is None."""
    out = confusion_iou(c["confusion"])
    cm3 = np.asarray(c["confusion3"], np.int64)
    iou3 = {}
    for k, name in enumerate(("free", "occupied", "unobserved")):
        den = cm3[k].sum() + cm3[:, k].sum() - cm3[k, k]
        iou3[name] = float(cm3[k, k] / den) if den else None
    vals = [v for v in iou3.values() if v is not None]
    out.update(false_free_share=float(1 - c["map_free_ref_free"] / c["map_free"]) if c["map_free"] else None,
               occupied_recall=float(c["ref_occupied_map_occupied"] / c["ref_occupied"]) if c["ref_occupied"] else None,
               miou3=float(np.mean(vals)) if vals else None, iou3=iou3, confusion3=cm3.tolist(), cells3=int(cm3.sum()),
               map_free_cells=int(c["map_free"]), ref_occupied_cells=int(c["ref_occupied"]))
    return out


# ---------------------------------------------------------------- where the free space is claimed

DISTANCE_BANDS = (0.0, 10.0, 20.0, 40.0, math.inf)  # m from the radar track
BAND_NAMES = tuple(f"{a:g}-{b:g}" if b != math.inf else f"{a:g}+" for a, b in zip(DISTANCE_BANDS, DISTANCE_BANDS[1:]))
PR_STEPS = 256  # log-odds thresholds of the free-space precision-recall curve, evenly over [l_min, l_max]


def track_distance(mgrid: GridSpec, positions: np.ndarray) -> np.ndarray:
    """Metres (rows, cols) float32 from each map cell centre to the nearest sensor position (positions
    (N, 2), global x, y, m; the radars over the drive), to within one map cell: exact Euclidean
    distance between cell centres (OpenCV's precise distance transform) from the cells holding a position."""
    import cv2
    r, c, inside = mgrid.to_cells(np.asarray(positions, np.float64).reshape(-1, 2))
    src = np.ones(mgrid.shape, np.uint8)
    src[r[inside], c[inside]] = 0
    if inside.sum() == 0:
        return np.full(mgrid.shape, np.inf, np.float32)
    return (cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * mgrid.res).astype(np.float32)


def pr_thresholds(params, fusion: str = "probabilistic") -> np.ndarray:
    """The log-odds thresholds (float64, ascending) of the free PR curve: PR_STEPS evenly over the clamp
    [l_min, l_max] and the maps' own free thresholds: logit(free_thresh), logit(gated_free_thresh) of a
    probabilistic map, 0 of a classes map (FREE l < 0)."""
    _, _, l_min, l_max = params.logodds()
    own = [0.0] if fusion == "classes" else [params.thresholds()[0], params.thresholds(gated=True)[0]]
    return np.unique(np.r_[np.linspace(l_min, l_max, PR_STEPS + 1)[1:], own])


def claim_counts(pred: np.ndarray, ref: np.ndarray, dist: np.ndarray, lo: np.ndarray, seen: np.ndarray,
                 thresholds: np.ndarray) -> dict:
    """Integer counts (they add over scenes; `claim_scores`) of where a map (classes `pred`, log-odds
    `lo`, `seen`) claims free space against the reference classes `ref`: per distance band (`dist`,
    m from the radar track; DISTANCE_BANDS) the map's FREE cells, those the reference calls FREE, the
    reference's FREE and UNOBSERVED cells; per log-odds threshold t the cells a map thresholded at t
    calls free (seen and lo < t) and those of them the reference calls FREE."""
    band = np.digitize(dist, DISTANCE_BANDS[1:-1])  # 0 .. len(bands) - 1
    nb_ = len(BAND_NAMES)
    free, rfree = pred == FREE, ref == FREE
    cnt = lambda m: np.bincount(band[m], minlength=nb_).astype(np.int64)
    map_free, map_free_ref_free = free_pr_counts(lo, seen, rfree, thresholds)
    return {"band_map_free": cnt(free), "band_map_free_ref_free": cnt(free & rfree), "band_ref_free": cnt(rfree),
            "band_ref_unobserved": cnt(ref == UNOBSERVED), "pr_ref_free": int(rfree.sum()),
            "pr_map_free": map_free, "pr_map_free_ref_free": map_free_ref_free}


def free_pr_counts(lo: np.ndarray, seen: np.ndarray, ref_free: np.ndarray, thresholds: np.ndarray):
    """Per log-odds threshold t (int64 each, they add over scenes): the cells a map (log-odds `lo`,
    `seen`) thresholded at t calls free (seen and lo < t), and those of them the reference calls free."""
    v = lo[seen != 0].astype(np.float64)
    vf = lo[(seen != 0) & ref_free].astype(np.float64)
    return (np.searchsorted(np.sort(v), thresholds, "left").astype(np.int64),
            np.searchsorted(np.sort(vf), thresholds, "left").astype(np.int64))


def free_pr_curve(map_free, map_free_ref_free, ref_free: int) -> dict:
    """free_pr_counts (summed) and the reference's free cells -> {precision, recall} per threshold
    (None where a denominator is empty)."""
    ratio = (lambda a, b: float(a / b) if b else None)
    return {"precision": [ratio(int(a), int(b)) for a, b in zip(map_free_ref_free, map_free)],
            "recall": [ratio(int(a), int(ref_free)) for a in map_free_ref_free]}


def claim_scores(c: dict, thresholds: np.ndarray) -> dict:
    """claim_counts (summed) -> {"bands": {band: cells, false_free_share, free_recall, ref_free,
    ref_unobserved}, "free_pr": {thresholds, precision, recall}}; a score with an empty denominator is None."""
    ratio = (lambda a, b: float(a / b) if b else None)
    bands = {}
    for k, name in enumerate(BAND_NAMES):
        mf, tp = int(c["band_map_free"][k]), int(c["band_map_free_ref_free"][k])
        rf = int(c["band_ref_free"][k])
        bands[name] = {"map_free": mf, "false_free_share": None if not mf else 1.0 - tp / mf,
                       "free_recall": ratio(tp, rf), "ref_free": rf, "ref_unobserved": int(c["band_ref_unobserved"][k])}
    curve = free_pr_curve(c["pr_map_free"], c["pr_map_free_ref_free"], c["pr_ref_free"])
    return {"bands": bands, "free_pr": {"thresholds": [float(t) for t in thresholds], **curve}}


def precision_at_recall(curve: dict, recall: float | None) -> float | None:
    """Interpolated precision of a free PR curve at `recall`: the best precision of any threshold whose
    recall reaches it (PASCAL VOC's interpolation); None if no threshold reaches it."""
    if recall is None:
        return None
    ok = [p for p, r in zip(curve["precision"], curve["recall"]) if r is not None and p is not None and r >= recall]
    return max(ok) if ok else None
