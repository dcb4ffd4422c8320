"""Label statistics of a store: per scene and range band, the share of cells of each class.

Used to check that the synthetic world's variety covers a real scene: per band (0-30, 30-60,
60-86 m, by the cell-centre range of each grid row, sensor frame) the real scene's fractions of
free / occupied / unobserved cells should lie inside the 10th-90th percentile range of the
synthetic scenes' fractions. Shares are of all the band's cells, ignore included, so the four
classes sum to one.
"""
from __future__ import annotations

import numpy as np

from .grid import FREE, IGNORE, OCCUPIED, UNOBSERVED, GridSpec, range_bands
from .store import read_array

CLASSES = (("free", FREE), ("occupied", OCCUPIED), ("unobserved", UNOBSERVED), ("ignore", IGNORE))
COVERED = ("free", "occupied", "unobserved")  # the classes the coverage check is about


def bands(grid: GridSpec) -> list[tuple[str, np.ndarray]]:
    """(name, boolean row mask) per range band (labelgen.grid.range_bands)."""
    out = []
    for name, a, b in range_bands(grid):
        rows = np.zeros(grid.rows, bool)
        rows[a:b] = True
        out.append((name, rows))
    return out


def scene_frames(g, scenes=None) -> np.ndarray:
    """Boolean mask over a store's frames: those of the scene names `scenes` (None: every frame)."""
    scene = read_array(g, "frames/scene")
    if scenes is None:
        return np.ones(len(scene), bool)
    names = list(g.attrs["scenes"])
    return np.isin([names[i] for i in scene], list(scenes))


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
    scene = read_array(g, "frames/scene")
    out = {}
    for i, name in enumerate(names):
        idx = np.flatnonzero(scene == i)
        if idx.size:  # a scene's frames are contiguous in the store
            out[name] = band_fractions(read_array(g, "labels", slice(int(idx[0]), int(idx[-1]) + 1)), grid)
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


def radar_stats(g, grid: GridSpec, max_frames: int | None = None) -> dict:
    """Statistics of the radar clusters of a store against its labels, from the target sweep's
    clusters (age 0, static-filtered, target sensor frame) inside the grid:

    points: clusters per frame; in_class: share of them in free / occupied / unobserved / ignore
    cells (clusters in free cells are false alarms as the lidar labels see them); occ_hit: share
    of occupied cells holding a cluster (a detection-rate proxy); persist: share of clusters with a
    cluster of the previous sweep (age 1) within 1 m; nn_median_m: median distance of those pairs
    (measurement noise of both sweeps plus pose error); rcs_mean / rcs_sd (dBsm); rcs_corr: the
    correlation of RCS within those pairs (how much of a cluster's RCS persists).
    """
    off = read_array(g, "points/offsets")
    n = len(off) - 1 if max_frames is None else min(len(off) - 1, max_frames)
    pts = slice(0, int(off[n]))
    xy, age, rcs = (read_array(g, f"points/{f}", pts) for f in ("xy", "age", "rcs"))
    labels = read_array(g, "labels", slice(0, n))
    cls, cells = np.zeros(4), np.zeros(4)
    npts, occ_hit, pairs, persist_n, nn, ra, rb, cur_rcs = [], [], 0, 0, [], [], [], []
    for f in range(n):
        s = slice(int(off[f]), int(off[f + 1]))
        p, a, q = xy[s], age[s], rcs[s]
        r, c, inside = grid.to_cells(p.astype(np.float64))
        cur = (a == 0) & inside
        npts.append(int(cur.sum()))
        cur_rcs.append(q[cur])
        lab = labels[f]
        hit_cls = lab[r[cur], c[cur]]
        for i, (_, code) in enumerate(CLASSES):
            cls[i] += (hit_cls == code).sum()
            cells[i] += (lab == code).sum()
        occ = lab == OCCUPIED
        if occ.any():
            hit = np.zeros(grid.shape, bool)
            hit[r[cur], c[cur]] = True
            occ_hit.append(float((hit & occ).sum()) / float(occ.sum()))
        prev = (a == 1) & inside
        if prev.any() and cur.any():
            d = np.hypot(*(p[cur][:, None, :] - p[prev][None, :, :]).transpose(2, 0, 1))
            j = d.argmin(1)  # nearest cluster of the previous sweep
            dm = d[np.arange(len(j)), j]
            close = dm < 1.0
            pairs += int(cur.sum())
            persist_n += int(close.sum())
            nn.append(dm[close])
            ra.append(q[cur][close])
            rb.append(q[prev][j[close]])
        elif cur.any() and (a >= 1).any():
            pairs += int(cur.sum())
    all_rcs = np.concatenate(cur_rcs) if cur_rcs else np.zeros(0)
    ra, rb = (np.concatenate(ra), np.concatenate(rb)) if ra else (np.zeros(0), np.zeros(0))
    tot = max(cls.sum(), 1)
    return {"frames": n, "points": float(np.mean(npts)) if npts else 0.0,
            "in_class": {name: float(v / tot) for (name, _), v in zip(CLASSES, cls)},
            "per_cell": {name: float(v / m) if m else float("nan") for (name, _), v, m in zip(CLASSES, cls, cells)},
            "occ_hit": float(np.mean(occ_hit)) if occ_hit else float("nan"),
            "persist": float(persist_n / pairs) if pairs else float("nan"),
            "nn_median_m": float(np.median(np.concatenate(nn))) if nn else float("nan"),
            "rcs_mean": float(all_rcs.mean()) if all_rcs.size else float("nan"),
            "rcs_sd": float(all_rcs.std()) if all_rcs.size else float("nan"),
            "rcs_corr": float(np.corrcoef(ra, rb)[0, 1]) if ra.size > 2 else float("nan")}


SHARE_CLASSES = ("unobserved", "occupied", "free")   # the cluster-against-label shares of the realism check


def radar_label_shares(g, grid: GridSpec, scenes=None) -> dict[str, dict[str, dict[str, float]]]:
    """Per target radar (frames/channel; "ALL" pools them) and range band (bands(); "all" the whole grid):
    the target sweep's clusters (age 0, static-filtered, in the grid) against the labels, as radar_stats
    counts them: the share of them in unobserved / occupied / free cells, occ_hit (the frames' mean share
    of the band's occupied cells that hold a cluster; frames without one in the band skipped), n (the
    clusters counted), occ_cells (the band's lidar-occupied cells per frame) and hit_cells (of those, the
    ones holding a cluster, per frame): occ_hit is about hit_cells / occ_cells, so it falls with the occupied
    area the lidar labels as well as with the radar. scenes: only the frames of these scene names (default all)."""
    off = read_array(g, "points/offsets")
    xy, age = read_array(g, "points/xy"), read_array(g, "points/age")
    chan, labels = read_array(g, "frames/channel"), read_array(g, "labels")
    names = list(g.attrs["channels"])
    band_rows = bands(grid) + [("all", np.ones(grid.shape[0], bool))]
    codes = {"unobserved": UNOBSERVED, "occupied": OCCUPIED, "free": FREE}
    keys = [names[c] for c in sorted(set(chan.tolist()))] + ["ALL"]
    take = scene_frames(g, scenes)
    cnt = {k: {b: dict.fromkeys(SHARE_CLASSES, 0) | {"n": 0, "frames": 0, "occ_cells": 0, "hit_cells": 0}
               for b, _ in band_rows} for k in keys}
    hits = {k: {b: [] for b, _ in band_rows} for k in keys}
    for f in np.flatnonzero(take):
        s = slice(int(off[f]), int(off[f + 1]))
        r, c, inside = grid.to_cells(xy[s].astype(np.float64))
        cur = (age[s] == 0) & inside
        r, c = r[cur], c[cur]
        lab = labels[f]
        hit = np.zeros(grid.shape, bool)
        hit[r, c] = True
        occ = lab == OCCUPIED
        cls = lab[r, c]
        for b, rows in band_rows:
            in_b = rows[r]
            occ_b = occ & rows[:, None]
            for k in (names[int(chan[f])], "ALL"):
                d = cnt[k][b]
                d["n"] += int(in_b.sum())
                d["frames"] += 1
                d["occ_cells"] += int(occ_b.sum())
                d["hit_cells"] += int((hit & occ_b).sum())
                for name in SHARE_CLASSES:
                    d[name] += int((cls[in_b] == codes[name]).sum())
                if occ_b.any():
                    hits[k][b].append(float((hit & occ_b).sum()) / float(occ_b.sum()))
    out = {}
    for k in keys:
        out[k] = {}
        for b, _ in band_rows:
            d = cnt[k][b]
            tot = d["n"]
            out[k][b] = {name: d[name] / tot if tot else float("nan") for name in SHARE_CLASSES}
            out[k][b]["occ_hit"] = float(np.mean(hits[k][b])) if hits[k][b] else float("nan")
            out[k][b]["n"] = float(tot)
            for name in ("occ_cells", "hit_cells"):
                out[k][b][name] = d[name] / d["frames"] if d["frames"] else float("nan")
    return out


SPACING_EDGES_M = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, np.inf)   # bins of cluster_spacing (m)


def nearest_other(xy: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """For each row of queries (indices into xy (n, 2), m): the distance (m) to the nearest other point of
    xy; inf where xy holds no other point."""
    if len(queries) == 0:
        return np.zeros(0)
    d = np.hypot(*(xy[queries][:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    d[np.arange(len(queries)), queries] = np.inf
    return d.min(1)


def cluster_spacing(g, grid: GridSpec, scenes=None) -> dict[str, dict]:
    """Per range band (bands()): how far a target sweep's cluster lies from its nearest neighbour. For each
    cluster of the target sweep (age 0, static-filtered, target sensor frame) inside the grid, the distance (m)
    to the nearest other cluster of that sweep (in the grid or not); {band: {"n": clusters, "shares": share per
    SPACING_EDGES_M bin (a cluster alone in its sweep in the last), "below_2m": share nearer than 2 m}}; a band
    without clusters has n 0 and nan shares. A real radar's far clusters lie farther apart than
    a world that returns several clusters per surface makes them. scenes: only these scene names (default all)."""
    off = read_array(g, "points/offsets")
    xy, age = read_array(g, "points/xy"), read_array(g, "points/age")
    take = scene_frames(g, scenes)
    band_rows = bands(grid)
    dist = {b: [] for b, _ in band_rows}
    for f in np.flatnonzero(take):
        s = slice(int(off[f]), int(off[f + 1]))
        p = xy[s][age[s] == 0].astype(np.float64)
        r, _, inside = grid.to_cells(p)
        d = nearest_other(p, np.flatnonzero(inside))
        for b, rows in band_rows:
            dist[b].append(d[rows[r[inside]]])
    out = {}
    for b, v in dist.items():
        v = np.concatenate(v) if v else np.zeros(0)
        h = np.histogram(v, SPACING_EDGES_M)[0]
        out[b] = {"n": int(len(v)), "shares": (h / len(v)).tolist() if len(v) else [float("nan")] * len(h),
                  "below_2m": float((v < 2.0).mean()) if len(v) else float("nan")}
    return out


def occupied_blobs(g, grid: GridSpec, scenes=None, annotated=None) -> dict[str, dict]:
    """Per range band (bands()): the lidar-occupied objects of a store's labels. Each frame's occupied cells
    are split into 8-connected blobs, each counted in the band of its mean row; {band: {"per_frame": blobs per
    frame, "median_cells": the median blob's cells (0.16 m^2 each at 0.4 m), "blobs": all counted, "hit_share":
    the share of them holding a cluster of the target sweep (age 0)}}. How many separate things the lidar sees
    around a radar, apart from how much of the grid they cover, and how many of them the radar returns from.
    annotated: (N, rows, cols) bool, the cells of each frame under an annotated object (see
    labelgen.synth.stats.annotation_masks); a blob touching one is annotated, and the same four numbers of the
    others come as "unannotated_per_frame", "unannotated_blobs", "unannotated_median_cells" and
    "unannotated_hit_share" (street furniture, posts, trunks and label fragments: what no annotator boxed).
    scenes: only the frames of these scene names (default all)."""
    import cv2
    labels = read_array(g, "labels")
    off, xy, age = read_array(g, "points/offsets"), read_array(g, "points/xy"), read_array(g, "points/age")
    take = scene_frames(g, scenes)
    band_rows = bands(grid)
    band_of_row = np.full(grid.rows, -1)
    for k, (_, rows) in enumerate(band_rows):
        band_of_row[rows] = k
    nb = len(band_rows)
    groups = ("", "unannotated_") if annotated is not None else ("",)
    counts = {p: np.zeros(nb) for p in groups}
    hit_n = {p: np.zeros(nb) for p in groups}
    sizes = {p: [[] for _ in range(nb)] for p in groups}
    for f in np.flatnonzero(take):
        n, lab = cv2.connectedComponents((labels[f] == OCCUPIED).astype(np.uint8), connectivity=8)
        if n <= 1:
            continue
        rr = np.nonzero(lab)[0]
        ids = lab[lab > 0]
        cells = np.bincount(ids, minlength=n)[1:]
        rows_mean = np.bincount(ids, weights=rr, minlength=n)[1:] / cells
        band = band_of_row[np.floor(rows_mean).astype(int)]
        s = slice(int(off[f]), int(off[f + 1]))
        r, c, inside = grid.to_cells(xy[s].astype(np.float64))
        cur = inside & (age[s] == 0)
        hit = np.zeros(n, bool)
        hit[lab[r[cur], c[cur]]] = True
        hit = hit[1:]
        keep = {"": np.ones(n - 1, bool)}
        if annotated is not None:
            touched = np.zeros(n, bool)
            touched[lab[annotated[f] & (lab > 0)]] = True
            keep["unannotated_"] = ~touched[1:]
        for p in groups:
            for k in range(nb):
                m = keep[p] & (band == k)
                counts[p][k] += m.sum()
                hit_n[p][k] += (m & hit).sum()
                sizes[p][k].extend(cells[m].tolist())
    n_frames = max(int(take.sum()), 1)
    out = {}
    for k, (b, _) in enumerate(band_rows):
        out[b] = {}
        for p in groups:
            out[b].update({f"{p}per_frame": float(counts[p][k] / n_frames), f"{p}blobs": int(counts[p][k]),
                           f"{p}median_cells": float(np.median(sizes[p][k])) if sizes[p][k] else float("nan"),
                           f"{p}hit_share": float(hit_n[p][k] / counts[p][k]) if counts[p][k] else float("nan")})
    return out
