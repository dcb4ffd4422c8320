"""The classic inverse sensor models on a store: their class codes for frames of a split (ism_predict)
and the grid search of their parameters on the val split (fit_ism), from the store's radar points
(metres, target sensor frame). occnet.eval.evaluate scores and records them.
"""
from __future__ import annotations

import numpy as np

from labelgen.grid import GridSpec
from labelgen.store import read_array
from occnet.eval import baselines
from occnet.learn import metrics
from occnet.learn.store_frames import frame_runs, read_frames

# Gaussian ISM sigmas searched (sigma_r m, sigma_theta deg); the first is the default, see REPORT notes:
# ARS408 accuracy is ~0.1-0.4 m in range and ~0.1-1 deg in azimuth per cluster, but the K-sweep
# window adds ego-motion/pose error and clusters are extended, so 0.5 m (1.25 cells of 0.4 m) and
# 1.5 deg spread a return over a few cells; half and double bracket it.
SIGMA_GRID = ((0.5, 1.5), (0.25, 0.75), (1.0, 3.0))
CHUNK = 512  # frames per evidence chunk (bounds memory at ~30 MB per chunk)


def read_points(g, idx: np.ndarray, offsets: np.ndarray | None = None):
    """Points of frames idx -> (offsets (n+1,), xy (M, 2), sensor_xy (M, 2), age (M,)), metres, target frame."""
    off = read_array(g, "points/offsets") if offsets is None else offsets
    xy, sxy, age, counts = [], [], [], []
    for a, b in frame_runs(idx):
        lo, hi = int(off[a]), int(off[b])
        xy.append(read_array(g, "points/xy", slice(lo, hi)))
        sxy.append(read_array(g, "points/sensor_xy", slice(lo, hi)))
        age.append(read_array(g, "points/age", slice(lo, hi)))
        counts.append(np.diff(off[a:b + 1]))
    cat = (lambda p, shape, dt: np.concatenate(p) if p else np.empty(shape, dt))
    new_off = np.concatenate([[0], np.cumsum(cat(counts, (0,), np.int64))]).astype(np.int64)
    return (new_off, cat(xy, (0, 2), np.float32), cat(sxy, (0, 2), np.float32), cat(age, (0,), np.uint8))


def ism_predict(g, idx: np.ndarray, grid: GridSpec, k: int, p: baselines.ISMParams, chunk: int = CHUNK) -> np.ndarray:
    """Class codes (n, rows, cols) uint8 of frames idx under the classic ISM with parameters p."""
    out = np.empty((len(idx),) + grid.shape, np.uint8)
    off = read_array(g, "points/offsets")
    for s in range(0, len(idx), chunk):
        part = idx[s:s + chunk]
        o, xy, sxy, age = read_points(g, part, off)
        occ, free = baselines.ism_evidence(o, xy, sxy, age, k, grid, p.ism, p.sigma_r or SIGMA_GRID[0][0], p.sigma_theta_deg or SIGMA_GRID[0][1])
        out[s:s + len(part)] = baselines.classify_evidence(occ, free, p.l_occ, p.l_free, p.tau_occ, p.tau_free)
    return out


def fit_ism(g, val_idx: np.ndarray, grid: GridSpec, k: int, ism: str, sigma_grid=SIGMA_GRID,
            p_occ_grid=baselines.P_OCC_GRID, p_free_grid=baselines.P_FREE_GRID) -> tuple[baselines.ISMParams, dict]:
    """Grid search on the val frames maximising val mIoU -> (chosen ISMParams, search record).

    Evidence grids are computed once per sigma setting; every (l_occ, l_free) is a linear
    combination of them and every threshold pair an O(1) look-up (occnet.eval.baselines).
    """
    labels = read_frames(g, "labels", val_idx)
    o, xy, sxy, age = read_points(g, val_idx)
    sigmas = [(None, None)] if ism == "delta" else [tuple(map(float, s)) for s in sigma_grid]
    table, best, best_ev = [], None, None
    for sr, st in sigmas:
        occ, free = baselines.ism_evidence(o, xy, sxy, age, k, grid, ism, sr or SIGMA_GRID[0][0], st or SIGMA_GRID[0][1])
        for row in baselines.grid_search_l(occ, free, labels, p_occ_grid, p_free_grid):
            row = {"sigma_r": sr, "sigma_theta_deg": st, **{k_: v for k_, v in row.items() if k_ != "confusion"}}
            table.append(row)
            if best is None or row["miou"] > best["miou"]:
                best, best_ev = row, (occ, free)
    p = baselines.ISMParams(ism=ism, l_occ=best["l_occ"], l_free=best["l_free"], tau_occ=best["tau_occ"],
                    tau_free=best["tau_free"], sigma_r=best["sigma_r"], sigma_theta_deg=best["sigma_theta_deg"])
    # exact val score of the chosen setting (the search grouped Gaussian OCC to 1/256)
    cm = metrics.confusion(baselines.classify_evidence(*best_ev, p.l_occ, p.l_free, p.tau_occ, p.tau_free), labels)
    record = {"val_frames": int(len(val_idx)), "val": metrics.summary(cm), "objective": "val mIoU",
              "grid": {"p_occ": list(p_occ_grid), "p_free": list(p_free_grid),
                       "sigmas": [list(s) for s in sigmas] if ism == "gaussian" else None,
                       "thresholds": "0 (p=0.5), midpoints between distinct val log-odds (<=256 per side), beyond the extremes"},
                       "table": table}
    return p, record
