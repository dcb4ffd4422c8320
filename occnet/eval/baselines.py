"""Classical baselines as pure array kernels: Bayesian log-odds grids with a Delta or Gaussian
inverse sensor model (ISM), the two-threshold posterior-to-class rule and its grid search, and
the ray-trace baseline on the binary input grid.

Frames and units: points and sensor positions are metres in the target radar's sensor frame
(x forward, y left); they become continuous cell coordinates (GridSpec.to_fractional
of the store's grid). Log-odds are natural-log odds; the prior is
p = 0.5, l0 = 0, so an untouched cell stays at 0.

Bayesian filtering: l_t = l_{t-1} + ism_t (l0 = 0), one update per sweep (age slot), oldest
sweep first. Within one sweep a cell is updated once (the per-sweep rule):
    ism_t(cell) = l_occ * G_t(cell)   if G_t(cell) > 0   (occupied evidence wins)
                  l_free              elif a line of sight of the sweep crosses the cell
                  0                   otherwise (unobserved this sweep)
G_t = max over the sweep's returns of the occupied weight w(cell, return) in [0, 1]:
  - Delta ISM: w = 1 in the cell holding the return, else 0; line of sight = the segment
    sensor -> return (its cells before the return cell).
  - Gaussian ISM: w = exp(-(rho - R)^2 / (2 sigma_r^2) - dphi^2 / (2 sigma_theta^2)) at the
    cell centre (rho, phi: range and azimuth from the sensor; R the return's range, dphi the
    azimuth difference), truncated to 0 beyond 3 sigma in either; the return's own cell always
    gets w = 1 (so no return is lost to discretisation; sigma -> 0 gives the Delta ISM).
    Line of sight = the segment sensor -> the point at range R - 2 sigma_r (free margin).
Hence log-odds = l_occ * OCC + l_free * FREE with the ISM-parameter-free evidence grids
OCC = sum_t G_t and FREE = #sweeps that crossed the cell with G_t = 0: the kernels compute
(OCC, FREE) once and any (l_occ, l_free) is a linear combination (this makes the grid search cheap).

Posterior to class: occupied if p > t_occ, free if p < t_free, else unobserved, with
t_free <= 0.5 <= t_occ (the paper's classic prior: the world is unobserved until evidence).
Compared in log-odds: occupied if l > logit(t_occ), free if l < logit(t_free).

Every line walk uses labelgen.raytrace.segment_cells; the ray-trace baseline is labelgen's raytrace.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from labelgen.grid import FREE, N_CLASSES, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.raytrace import raytrace_inputs, segment_cells
ISM_RULE = ("per sweep (oldest first) a cell gets l_occ * G if G > 0, else l_free if a line of sight of the "
            "sweep crosses it, else 0; G = max over the sweep's returns of the occupied weight (Delta: 1 in the "
            "return's cell; Gaussian: exp(-dr^2/2sr^2 - dphi^2/2st^2) truncated at 3 sigma, 1 in the return's "
            "cell); line of sight: sensor -> return (Delta), sensor -> range R - 2 sigma_r (Gaussian); prior l0 = 0")
_TRUNC = 3.0  # Gaussian truncation in sigmas (weights below exp(-4.5) ~ 1% are dropped)


# ----------------------------------------------------------------------------- ISM evidence
@nb.njit(cache=True)
def _frame_evidence(pr, pc, sr, sc, age, k, gaussian, sig_r, sig_t, occ, free):
    """One frame: accumulate OCC (float32) and FREE (uint8) over sweeps age k-1 .. 0.

    pr, pc: return positions, sr, sc: sensor positions, all continuous cells; sig_r in cells,
    sig_t in radians. occ / free (rows, cols) are added to.
    """
    rows, cols = occ.shape
    g = np.zeros((rows, cols), np.float32)  # this sweep's occupied weight G_t
    los = np.zeros((rows, cols), np.uint8)  # this sweep's line-of-sight flag
    seen = np.zeros((rows, cols), np.uint8)  # touched this sweep (for the flush list)
    touched = np.empty(rows * cols, np.int64)
    buf_r = np.empty(rows + cols + 2, np.int64)
    buf_c = np.empty(rows + cols + 2, np.int64)
    n = pr.shape[0]
    for a in range(k - 1, -1, -1):  # oldest sweep first
        nt = 0
        for m in range(n):
            if age[m] != a:
                continue
            dr = pr[m] - sr[m]
            dc = pc[m] - sc[m]
            rng = math.hypot(dr, dc)
            # line of sight: to the return (Delta) or to the return minus the 2 sigma_r margin
            t1 = 1.0
            if gaussian:
                t1 = (rng - 2.0 * sig_r) / rng if rng > 2.0 * sig_r else 0.0
            if t1 > 0.0:
                cnt = segment_cells(sr[m], sc[m], dr, dc, t1, rows, cols, buf_r, buf_c)
                for q in range(cnt):
                    i, j = buf_r[q], buf_c[q]
                    los[i, j] = 1
                    if seen[i, j] == 0:
                        seen[i, j] = 1
                        touched[nt] = i * cols + j
                        nt += 1
            # the return's own cell: full weight
            ri, rj = int(math.floor(pr[m])), int(math.floor(pc[m]))
            if 0 <= ri < rows and 0 <= rj < cols:
                g[ri, rj] = 1.0
                if seen[ri, rj] == 0:
                    seen[ri, rj] = 1
                    touched[nt] = ri * cols + rj
                    nt += 1
            if not gaussian or rng < 1e-9:
                continue
            # Gaussian spread over the truncated range x azimuth sector: rows from its bounding box
            # (sampled on its arcs), columns per row from the wedge's half-planes and the outer circle
            th = math.atan2(dc, dr)
            r_lo = max(rng - _TRUNC * sig_r, 0.0)
            r_hi = rng + _TRUNC * sig_r
            half = _TRUNC * sig_t
            x0, x1 = 1e30, -1e30
            for s in range(-4, 5):
                ca = math.cos(th + half * s / 4.0)
                for rr in (r_lo, r_hi):
                    x0, x1 = min(x0, sr[m] + rr * ca), max(x1, sr[m] + rr * ca)
            pad = 1.0 + r_hi * (1.0 - math.cos(half / 8.0))  # arc bulge between samples
            a0 = max(int(math.floor(x0 - pad)), 0)
            a1 = min(int(math.floor(x1 + pad)), rows - 1)
            wedge = half < 0.5 * math.pi  # a wedge narrower than 180 deg is the intersection of two half-planes
            u1r, u1c = math.cos(th - half), math.sin(th - half)
            u2r, u2c = math.cos(th + half), math.sin(th + half)
            lo2, hi2 = r_lo * r_lo, r_hi * r_hi
            for i in range(a0, a1 + 1):
                qr = i + 0.5 - sr[m]
                disk = hi2 - qr * qr
                if disk < 0.0:
                    continue
                c_lo, c_hi = -math.sqrt(disk), math.sqrt(disk)
                if wedge:
                    # cross(u1, q) >= 0 and cross(q, u2) >= 0, each linear in qc: a * qc >= b
                    for aa, bb in ((u1r, u1c * qr), (-u2r, -u2c * qr)):
                        if aa > 1e-12:
                            c_lo = max(c_lo, bb / aa)
                        elif aa < -1e-12:
                            c_hi = min(c_hi, bb / aa)
                        elif bb > 1e-9:
                            c_hi = -1e30
                if c_hi < c_lo:
                    continue
                # cell centres qc = j + 0.5 - sc inside [c_lo, c_hi], with slack; exact tests follow
                b0 = max(int(math.ceil(c_lo + sc[m] - 0.5 - 1e-6)), 0)
                b1 = min(int(math.floor(c_hi + sc[m] - 0.5 + 1e-6)), cols - 1)
                for j in range(b0, b1 + 1):
                    qc = j + 0.5 - sc[m]
                    rho2 = qr * qr + qc * qc
                    if rho2 < lo2 or rho2 > hi2:
                        continue
                    d_r = math.sqrt(rho2) - rng
                    if abs(d_r) > _TRUNC * sig_r:
                        continue
                    dphi = math.atan2(dr * qc - dc * qr, dr * qr + dc * qc)
                    if abs(dphi) > half:
                        continue
                    w = math.exp(-0.5 * (d_r * d_r / (sig_r * sig_r) + dphi * dphi / (sig_t * sig_t)))
                    if w > g[i, j]:
                        g[i, j] = w
                        if seen[i, j] == 0:
                            seen[i, j] = 1
                            touched[nt] = i * cols + j
                            nt += 1
        # flush the sweep: one update per touched cell, occupied evidence wins over free
        for q in range(nt):
            i, j = touched[q] // cols, touched[q] % cols
            if g[i, j] > 0.0:
                occ[i, j] += g[i, j]
            elif los[i, j]:
                free[i, j] += 1
            g[i, j] = 0.0
            los[i, j] = 0
            seen[i, j] = 0


@nb.njit(cache=True, parallel=True)
def _evidence_batch(offsets, pr, pc, sr, sc, age, k, gaussian, sig_r, sig_t, occ, free):
    for f in nb.prange(offsets.shape[0] - 1):
        a, b = offsets[f], offsets[f + 1]
        _frame_evidence(pr[a:b], pc[a:b], sr[a:b], sc[a:b], age[a:b], k, gaussian, sig_r, sig_t, occ[f], free[f])


def ism_evidence(offsets: np.ndarray, xy: np.ndarray, sensor_xy: np.ndarray, age: np.ndarray, k: int,
                 grid: GridSpec, ism: str, sigma_r: float = 0.5, sigma_theta_deg: float = 1.5):
    """ISM evidence grids of n frames -> (OCC (n, rows, cols) float32, FREE (n, rows, cols) uint8).

    offsets (n+1,): frame f owns point rows offsets[f]:offsets[f+1] of xy / sensor_xy (M, 2,
    metres, target sensor frame) and age (M,) (sweep slot, 0 = target). Only points with
    age < k are used, sweep by sweep, oldest first. ism: 'delta' or 'gaussian' (sigma_r metres,
    sigma_theta degrees; Gaussian only). log-odds = l_occ * OCC + l_free * FREE (module doc).
    A return outside the grid still frees the in-grid part of its line of sight (and its Gaussian
    may reach into the grid); a sensor outside the grid (older sweeps, ego motion) is fine.
    """
    if ism not in ("delta", "gaussian"):
        raise ValueError(f"unknown ISM {ism!r}; expected 'delta' or 'gaussian'")
    if not 1 <= k <= 255:
        raise ValueError(f"k={k}: need 1 <= k <= 255 sweeps")
    if ism == "gaussian" and (sigma_r <= 0 or sigma_theta_deg <= 0):
        raise ValueError("Gaussian ISM needs sigma_r > 0 and sigma_theta_deg > 0")
    _, _, res, rows, cols = grid.params()
    xy = np.asarray(xy, np.float64)
    sxy = np.asarray(sensor_xy, np.float64)
    n = len(offsets) - 1
    occ = np.zeros((n, rows, cols), np.float32)
    free = np.zeros((n, rows, cols), np.uint8)
    _evidence_batch(np.ascontiguousarray(offsets, np.int64),
                    *(np.ascontiguousarray(v) for v in grid.to_fractional(xy)),
                    *(np.ascontiguousarray(v) for v in grid.to_fractional(sxy)),
                    np.ascontiguousarray(age, np.uint8), int(k), ism == "gaussian",
                    float(sigma_r) / res, math.radians(float(sigma_theta_deg)), occ, free)
    return occ, free


def logodds(occ: np.ndarray, free: np.ndarray, l_occ: float, l_free: float) -> np.ndarray:
    """Posterior log-odds (float64) from evidence grids: l_occ * OCC + l_free * FREE (l0 = 0)."""
    return l_occ * occ.astype(np.float64) + l_free * free.astype(np.float64)


def classify(lo: np.ndarray, tau_occ: float, tau_free: float) -> np.ndarray:
    """Log-odds -> uint8 class codes: OCCUPIED if lo > tau_occ, FREE if lo < tau_free, else UNOBSERVED."""
    if tau_free > tau_occ:
        raise ValueError(f"tau_free {tau_free} > tau_occ {tau_occ}: the two classes would overlap")
    out = np.full(lo.shape, UNOBSERVED, np.uint8)
    out[lo > tau_occ] = OCCUPIED
    out[lo < tau_free] = FREE
    return out


@nb.njit(cache=True, parallel=True)
def _classify_evidence(occ, free, l_occ, l_free, tau_occ, tau_free, out):
    n, rows, cols = occ.shape
    for f in nb.prange(n):
        for i in range(rows):
            for j in range(cols):
                lo = l_occ * np.float64(occ[f, i, j]) + l_free * np.float64(free[f, i, j])
                out[f, i, j] = OCCUPIED if lo > tau_occ else (FREE if lo < tau_free else UNOBSERVED)


def classify_evidence(occ: np.ndarray, free: np.ndarray, l_occ: float, l_free: float,
                      tau_occ: float, tau_free: float) -> np.ndarray:
    """classify(logodds(occ, free, l_occ, l_free), tau_occ, tau_free) fused, without float64 temporaries."""
    if tau_free > tau_occ:
        raise ValueError(f"tau_free {tau_free} > tau_occ {tau_occ}: the two classes would overlap")
    out = np.empty(occ.shape, np.uint8)
    _classify_evidence(np.ascontiguousarray(occ, np.float32), np.ascontiguousarray(free, np.uint8),
                       float(l_occ), float(l_free), float(tau_occ), float(tau_free), out)
    return out


def logit(p):
    return np.log(p) - np.log1p(-p)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


# ----------------------------------------------------------------------------- threshold search
def miou_batch(cm: np.ndarray) -> np.ndarray:
    """mIoU of stacked confusion matrices (..., 3, 3), same definition as occnet.learn.metrics.miou."""
    cm = cm.astype(np.float64)
    tp = np.diagonal(cm, axis1=-2, axis2=-1)
    denom = cm.sum(-2) + cm.sum(-1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(denom > 0, tp / denom, np.nan)
        present = np.isfinite(v)
        return np.where(present.any(-1), np.nansum(v, -1) / np.maximum(present.sum(-1), 1), np.nan)


def value_counts(lo: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct log-odds values (U,) sorted and their per-true-class counts (U, 3); IGNORE dropped."""
    lo = np.asarray(lo, np.float64).ravel()
    lab = np.asarray(labels).ravel()
    keep = lab < N_CLASSES
    vals, inv = np.unique(lo[keep], return_inverse=True)
    counts = np.bincount(inv * N_CLASSES + lab[keep].astype(np.int64), minlength=len(vals) * N_CLASSES)
    return vals, counts.reshape(len(vals), N_CLASSES)


def _candidates(vals: np.ndarray, cum: np.ndarray, side: int, max_n: int) -> np.ndarray:
    """Threshold candidates on one side of 0: 0, the midpoints between distinct values, and beyond the end.

    With more than max_n midpoints, keep max_n of them at evenly spaced cell-count quantiles.
    """
    v = vals[vals > 0] if side > 0 else vals[vals < 0]
    mids = (v[1:] + v[:-1]) / 2.0
    end = np.array([v[-1] + 1.0]) if side > 0 and v.size else (np.array([v[0] - 1.0]) if v.size else np.empty(0))
    if mids.size > max_n:
        # quantiles of the cell count (cum: cumulative counts over vals) keep the dense parts resolved
        w = np.interp(mids, vals, cum)
        sel = np.unique(np.searchsorted(w, np.linspace(w[0], w[-1], max_n)).clip(0, mids.size - 1))
        mids = mids[sel]
    return np.unique(np.concatenate([[0.0], mids, end]))


def search_thresholds(vals: np.ndarray, counts: np.ndarray, max_candidates: int = 256) -> dict:
    """Best (tau_occ, tau_free) in log-odds for mIoU, from value_counts output.

    Exact for every candidate pair: per class, #(lo < tau_free) and #(lo > tau_occ) come from
    cumulative counts, so each pair costs O(1) after one O(U log U) pass. Candidates: 0 (p = 0.5),
    midpoints between distinct values (all, or max_candidates quantiles per side) and one beyond
    the extreme value. Ties: the first pair in (tau_free descending, tau_occ ascending) order.
    """
    vals = np.asarray(vals, np.float64)
    counts = np.asarray(counts, np.int64)
    cum = np.concatenate([np.zeros((1, N_CLASSES), np.int64), np.cumsum(counts, 0)])  # cum[i] = # vals[:i]
    total = cum[-1]
    c_all = cum[1:].sum(1)
    t_occ = _candidates(vals, c_all, +1, max_candidates)
    t_free = _candidates(vals, c_all, -1, max_candidates)[::-1]  # 0 first, then more negative
    lt = cum[np.searchsorted(vals, t_free, "left")]  # (nf, 3): true-class counts with lo < tau_free
    gt = total - cum[np.searchsorted(vals, t_occ, "right")]  # (no, 3): counts with lo > tau_occ
    cm = np.empty((len(t_free), len(t_occ), N_CLASSES, N_CLASSES), np.int64)
    cm[..., FREE] = lt[:, None, :]
    cm[..., OCCUPIED] = gt[None, :, :]
    cm[..., UNOBSERVED] = total - lt[:, None, :] - gt[None, :, :]
    # cm[i, j, true, pred]: rows true class, columns predicted (occnet.learn.metrics convention)
    m = miou_batch(cm)
    m = np.where(np.isnan(m), -np.inf, m)
    i, j = np.unravel_index(int(np.argmax(m)), m.shape)
    return {"tau_occ": float(t_occ[j]), "tau_free": float(t_free[i]), "miou": float(m[i, j]),
            "confusion": cm[i, j], "n_pairs": int(m.size)}


@dataclass(frozen=True)
class ISMParams:
    """Chosen classic-ISM parameters: ISM log-odds (l_occ > 0, l_free < 0), Gaussian sigmas, thresholds (log-odds)."""

    ism: str
    l_occ: float
    l_free: float
    tau_occ: float
    tau_free: float
    sigma_r: float | None = None  # metres, Gaussian only
    sigma_theta_deg: float | None = None  # degrees, Gaussian only

    def to_dict(self) -> dict:
        d = asdict(self)
        # probabilities too, as the paper states thresholds; logit beyond ~36 is 1.0 in float64
        d.update(p_occ=float(sigmoid(self.l_occ)), p_free=float(sigmoid(self.l_free)),
                 t_occ=float(sigmoid(self.tau_occ)), t_free=float(sigmoid(self.tau_free)))
        return d


# ISM probabilities searched (log-odds = logit(p)): occupied 0.6 .. 0.95, free 0.45 .. 0.1.
P_OCC_GRID = (0.6, 0.7, 0.8, 0.9, 0.95)
P_FREE_GRID = (0.45, 0.4, 0.35, 0.3, 0.2, 0.1)


OCC_QUANT = 256  # search-only OCC resolution (1/256 of one full-weight return); exact for the Delta ISM


def grid_search_l(occ: np.ndarray, free: np.ndarray, labels: np.ndarray,
                  p_occ_grid=P_OCC_GRID, p_free_grid=P_FREE_GRID, max_candidates: int = 256) -> list[dict]:
    """For each (p_occ, p_free): best thresholds and their val mIoU on evidence grids of the val frames.

    Cells are grouped once by (OCC rounded to 1/OCC_QUANT, FREE): the Gaussian ISM's continuous OCC
    would otherwise make every cell distinct. Each setting then costs O(U log U) in the U groups.
    The rounding moves log-odds by at most l_occ / 512, so a reported 'miou' is that of the grouped
    values; callers re-score the chosen setting exactly.
    """
    lab = np.asarray(labels).ravel()
    keep = lab < N_CLASSES
    q = np.rint(np.asarray(occ, np.float64).ravel()[keep] * OCC_QUANT).astype(np.uint64)
    f = np.asarray(free, np.uint8).ravel()[keep].astype(np.uint64)
    ukey, inv = np.unique((q << np.uint64(8)) | f, return_inverse=True)
    cnt = np.bincount(inv * N_CLASSES + lab[keep].astype(np.int64), minlength=len(ukey) * N_CLASSES).reshape(-1, N_CLASSES)
    uo = (ukey >> np.uint64(8)).astype(np.float64) / OCC_QUANT
    uf = (ukey & np.uint64(255)).astype(np.float64)
    out = []
    for po in p_occ_grid:
        for pf in p_free_grid:
            l_occ, l_free = float(logit(po)), float(logit(pf))
            vals, vinv = np.unique(l_occ * uo + l_free * uf, return_inverse=True)
            vc = np.stack([np.bincount(vinv, weights=cnt[:, c], minlength=len(vals)) for c in range(N_CLASSES)], 1)
            vc = np.rint(vc).astype(np.int64)  # float64 sums of counts are exact below 2^53
            best = search_thresholds(vals, vc, max_candidates)
            out.append({"p_occ": po, "p_free": pf, "l_occ": l_occ, "l_free": l_free, **best})
    return out


# ----------------------------------------------------------------------------- ray trace baseline
def raytrace_baseline(inputs: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Binary input grids (n, rows, cols) -> class codes (n, rows, cols) uint8 by labelgen's raytrace
    from the radar origin (GridSpec.origin_cell): free before the first occupied input cell along a
    ray, that run occupied, unobserved after. Batched in parallel over frames (same kernel as raytrace).
    It is labelgen.raytrace.raytrace_inputs, whose FREE cells are also the net's visibility channel."""
    return raytrace_inputs(inputs, grid)
