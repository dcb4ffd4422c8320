"""Label statistics of a store: per scene and range band, the share of cells of each class.

Used to check that the synthetic world's variety covers a real scene: per band (0-30, 30-60,
60-86 m, by the cell-centre range of each grid row, sensor frame) the real scene's fractions of
free / occupied / unobserved cells should lie inside the 10th-90th percentile range of the
synthetic scenes' fractions. Shares are of all the band's cells, ignore included, so the four
classes sum to one.
"""
from __future__ import annotations

import numpy as np

from .grid import FREE, IGNORE, OCCUPIED, UNOBSERVED, GridSpec

BAND_EDGES_M = (0.0, 30.0, 60.0)  # band starts (m); the last band ends at the grid's far edge
CLASSES = (("free", FREE), ("occupied", OCCUPIED), ("unobserved", UNOBSERVED), ("ignore", IGNORE))
COVERED = ("free", "occupied", "unobserved")  # the classes the coverage check is about


def bands(grid: GridSpec) -> list[tuple[str, np.ndarray]]:
    """(name, boolean row mask) per range band, rows chosen by cell-centre x (m)."""
    x = grid.cell_centers()[0][:, 0]
    edges = [e for e in BAND_EDGES_M if e < grid.x_max] + [grid.x_max]
    return [(f"{lo:g}-{hi:g}", (x >= lo) & ((x < hi) | (hi == grid.x_max)))
            for lo, hi in zip(edges[:-1], edges[1:])]


def band_fractions(labels: np.ndarray, grid: GridSpec) -> dict[str, dict[str, float]]:
    """labels (n, rows, cols) uint8 -> {band: {class: share of the band's cells}}."""
    out = {}
    for name, rows in bands(grid):
        counts = np.bincount(labels[:, rows].ravel(), minlength=256)
        n = counts.sum()
        out[name] = {c: float(counts[code]) / n if n else float("nan") for c, code in CLASSES}
    return out


def scene_band_fractions(g, grid: GridSpec) -> dict[str, dict[str, dict[str, float]]]:
    """An open store -> {scene name: band_fractions of its frames}, read scene by scene."""
    names = list(g.attrs["scenes"])
    scene = g["frames/scene"][:]
    out = {}
    for i, name in enumerate(names):
        idx = np.flatnonzero(scene == i)
        if idx.size:  # a scene's frames are contiguous in the store
            out[name] = band_fractions(g["labels"][int(idx[0]):int(idx[-1]) + 1], grid)
    return out


def coverage_rows(synth: dict, real: dict, lo_pct: float = 10, hi_pct: float = 90) -> list[dict]:
    """Per band and class: the real value(s) against the synthetic scenes' percentile range.

    synth, real: scene_band_fractions results. Returns rows {band, class, real, p_lo, p_hi, inside}
    with real the mean over real scenes and inside True when every real scene lies in [p_lo, p_hi].
    """
    rows = []
    for band in next(iter(synth.values())):
        for c in COVERED:
            s = np.array([v[band][c] for v in synth.values()])
            r = np.array([v[band][c] for v in real.values()])
            lo, hi = np.percentile(s, [lo_pct, hi_pct])
            rows.append({"band": band, "class": c, "real": float(r.mean()), "p_lo": float(lo), "p_hi": float(hi),
                         "synth_median": float(np.median(s)), "inside": bool(((r >= lo) & (r <= hi)).all())})
    return rows
