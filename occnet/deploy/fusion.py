"""Occupancy-grid fusion for `occ map`: one global log-odds map per scene, all five radars fused.

Sensor models (per target frame, in its sensor frame, labelgen GridSpec): `net` the net's stored class
probabilities (p_free, p_occ, p_unobs, temperature-calibrated by `occ calibrate` when the checkpoint
carries a temperature), `delta` / `gaussian` the classic ISMs of occnet.eval.baselines (per-frame evidence
over the frame's K sweeps), `raytrace` labelgen.raytrace on the K-sweep input grid, and the
reference, the store's lidar ground truth. Every model feeds one log-odds map per scene (OctoMap,
Hornung et al. 2013), l0 = 0, clamped after every update:

    l <- clamp(l + d, logit(p_min), logit(p_max)),   p_min 0.12, p_max 0.97 (OctoMap's clamping thresholds)

`--fusion probabilistic` (the default) takes each frame's update d from the model's own evidence:

- net (MapParams.net_update "expected", the default): the net predicts, per cell, what the lidar
  reference would make of it: free (an OctoMap miss), occupied (a hit) or unobserved (no
  measurement). Not knowing which, the mapper adds the expected OctoMap update under the net's
  calibrated distribution:

      d = p_occ * logit(p_hit) + p_free * logit(p_miss) + p_unobs * 0
        = (1 - p_unobs) * (q * logit(p_hit) + (1 - q) * logit(p_miss)),   q = p_occ / (p_occ + p_free)

  so "unobserved" is absence of evidence: it scales the update down and p_unobs = 1 is exactly
  d = 0, never a vote for free. One-hot probabilities give exactly the classes fusion's update, and
  d stays within [logit(p_miss), logit(p_hit)], OctoMap's asymmetric miss / hit. That bound and
  that asymmetry are the point: consecutive windows share K - stride sweeps and the five radars
  overlap, so frames are far from independent and no frame may weigh more than one OctoMap
  measurement; a miss weighs less than a hit so a thin obstacle seen now and then survives the
  free votes of other frames.
  The variant "mixture" reads the frame's posterior as p_unobs * prior + (1 - p_unobs) * q with
  prior 1/2: d = ln((p_occ + p_unobs / 2) / (p_free + p_unobs / 2)), clipped to the same bounds.
  It is kept for comparison: a cell the net calls unobserved with p_free >> p_occ still gets a
  full miss (p_unobs 0.6, p_free 0.35: ln(0.35 / 0.65) = -0.62, clipped to -0.41), so it
  accumulates false free much as argmax fusion does (README, map table).
  Visibility gating (MapParams.visibility "gated", `occ map`'s default; "none", MapParams' own
  default, the plain update of the kernels here, leaves p_free as it is, the maps byte-identical to
  ungated fusion): before the update, p_free is multiplied by the
  cell's visibility w in [0, 1] in that frame (labelgen.visibility: a ray of the frame's radar must
  reach the cell before one of the frame's own radar clusters; blocker "hard" stops at
  p_occ > blocker_p_occ, "soft" weighs it by the transmittance prod (1 - p_occ) of the cells in
  front, "max" by 1 - the largest p_occ in front; "persistent": the blockers are the frame's
  clusters, the persistent returns and the cells with p_occ > blocker_p_occ in this frame (1.0:
  none). The persistent returns are the occupied cells (P(occ) > occupied_thresh) of a second
  OctoMap the mapper keeps of the radar's returns alone, as the ray-trace baseline fuses them (a
  hit on each cluster cell, a miss on each cell in front of a frame's returns; the frames fused
  before this one, any radar): a facade that several frames returned from still blocks in a frame
  whose radar missed it (a reflector is detected in only some sweeps) and from the radars that do
  not see it now, while a return that later rays cross without a return is cleared (moving objects)
  and the net's own p_occ never feeds back into what blocks. It is the beam model's expected range,
  ray cast in the map (Thrun, Burgard, Fox, Probabilistic Robotics, 2005, sec. 6.3,
  beam_range_finder_model: z* by ray casting in m), streaming: the map before the frame;
  the share (1 - w) p_free becomes p_unobs, no evidence. Occupied evidence is not
  gated (gated_evidence "free", the issue's rule) or gated alike but on the frame's own clusters
  ("all": behind a return the net's residual p_occ, 0.1 in a free cell, would otherwise be a
  weak vote for occupied that hundreds of frames sum, now that no free vote balances it). This is OctoMap's (`computeUpdate`) and costmap_2d's (`raytraceFreespace`) rule, free only
  up to the first return: the net's own update has no line of sight, so hundreds of mildly free
  frames agree on free space behind facades and beyond the lidar's reach. The ray-trace baseline
  is line-of-sight by construction (its free cells are exactly the cells the clusters' hard
  visibility reaches, tests/test_visibility.py) and the ISMs put free evidence only on the line of
  sight to a detection: neither is gated again.
  A gated frame carries less free evidence (T p_free) than map_saver's free threshold was made
  for, so a map of gated net frames is free below P = gated_free_thresh, not 0.196. The blocker,
  its p_occ, gated_evidence and gated_free_thresh are chosen on the synthetic val split of the net
  that maps (`occ map --choose-gate`, occnet.deploy.gate, into gate.json; `--gate-params` reads it);
  MapParams' own values are only the defaults of a gated map without a gate.json.
- delta / gaussian: d = l_occ * OCC + l_free * FREE, the ISM's own Bayesian log-odds of the frame
  (occnet.eval.baselines; l_occ, l_free from `occ eval` on the val split or the mapper's hit/miss),
  clipped to [logit(p_miss), logit(p_hit)] for the same reason.
- raytrace (classes only): d = logit(p_hit) on OCCUPIED, logit(p_miss) on FREE, 0 elsewhere.

A probabilistic map cell is OCCUPIED if P(occ) = sigmoid(l) > occupied_thresh 0.65, FREE if
P(occ) < free_thresh 0.196, else UNOBSERVED: ROS map_saver's thresholds, the ones `--export ros`
writes, so a robot loading the map applies the same rule; a cell needs the evidence of about four
full free-voting frames (logit 0.196 = -1.41, a miss is -0.41) before it is called free, one
strong occupied frame (logit 0.65 = 0.62 < 0.85) to be called occupied.

`--fusion classes`, for comparison: each frame's argmax class
(the ISMs classified by their thresholds) is a hit (OCCUPIED) or a miss (FREE), anything else
no measurement; a cell is OCCUPIED if l > 0, FREE if l < 0, UNOBSERVED if it never got a
measurement. The clamp bounds how many contrary frames turn a cell from one bound to the other
((logit .97 - logit .12) / 0.41 = 14 misses, / 0.85 = 7 hits). The reference map is always fused
this way (lidar ground-truth classes), so it is the same under either fusion.

Frames: the global map is a GridSpec over global (x, y), metres, at its own resolution (`map_grid`);
a frame is fused by inverse mapping, streaming: each frame touches only the map cells in the
bounding box of its footprint, and every map cell whose centre falls into the frame's sensor grid
gets that sensor cell's update (one update per map cell per frame); no pass over the whole map.

One kernel (`_fuse_update`) applies every model's update over the frame's footprint; what differs
between the models is only the per-frame update d (`classes_update`, `logodds_update`, `probs_update`),
computed on the sensor grid before the kernel; the net's visibility gate is such a weighting, applied
in `probs_update`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from labelgen.grid import FREE, OCCUPIED, UNOBSERVED, GridSpec
from labelgen.visibility import BLOCKERS

FUSIONS = ("probabilistic", "classes")
NET_UPDATES = ("expected", "mixture")
VISIBILITIES = ("gated", "none")
# labelgen.visibility's blockers of one frame, and "persistent": the returns' own map's occupied cells block too
MAP_BLOCKERS = BLOCKERS + ("persistent",)
GATED_EVIDENCE = ("free", "all")
# a guard against a typo in --res, not a model parameter: 2^27 cells are 512 MB a float32 layer, ~180x a 20 s
# scene's map at 0.2 m; --res 1e-6 failed in numpy with a MemoryError traceback
MAX_MAP_CELLS = 1 << 27


def logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


@dataclass(frozen=True)
class MapParams:
    """OctoMap's log-odds update (probabilities), the probabilistic map's class thresholds
    (probabilities, map_saver's) and the map's cell size (metres)."""

    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    res: float = 0.2
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    net_update: str = "expected"
    # "gated" (occ map's default): free evidence of the net only where a ray of the frame's radar reaches
    # (labelgen.visibility); the gate's fields below are chosen on the val split of the net that maps
    # (occnet.deploy.gate, gate.json); the defaults serve a net without its own gate.json
    visibility: str = "none"
    blocker: str = "hard"
    blocker_p_occ: float = 0.5
    gated_free_thresh: float = 0.4
    # "free": only the net's free evidence is gated (the rule); "all": its occupied evidence too,
    # but on the frame's own clusters (without it p_occ's residue behind a return is a vote for occupied)
    gated_evidence: str = "free"

    def __post_init__(self):
        from labelgen.common.errors import ConfigError
        if not (0.0 < self.p_min < self.p_miss < 0.5 < self.p_hit < self.p_max < 1.0):
            raise ConfigError(f"p_hit {self.p_hit}, p_miss {self.p_miss}, p_min {self.p_min}, p_max {self.p_max}: "
                              f"expected 0 < p_min < p_miss < 0.5 < p_hit < p_max < 1", param="p_hit", value=self.p_hit)
        if not (0.0 < self.free_thresh <= 0.5 <= self.occupied_thresh < 1.0):
            raise ConfigError(f"free_thresh {self.free_thresh}, occupied_thresh {self.occupied_thresh}: expected "
                              f"0 < free_thresh <= 0.5 <= occupied_thresh < 1", param="free_thresh",
                              value=self.free_thresh)
        if self.net_update not in NET_UPDATES:
            raise ConfigError(f"net_update {self.net_update!r}: expected {' or '.join(NET_UPDATES)}",
                              param="net_update", value=self.net_update)
        if self.visibility not in VISIBILITIES:
            raise ConfigError(f"visibility {self.visibility!r}: expected {' or '.join(VISIBILITIES)}",
                              param="visibility", value=self.visibility)
        if self.blocker not in MAP_BLOCKERS or not 0.0 <= self.blocker_p_occ <= 1.0:
            raise ConfigError(f"blocker {self.blocker!r}, blocker_p_occ {self.blocker_p_occ}: expected "
                              f"{' or '.join(MAP_BLOCKERS)} and a probability", param="blocker", value=self.blocker)
        if self.gated_evidence not in GATED_EVIDENCE:
            raise ConfigError(f"gated_evidence {self.gated_evidence!r}: expected {' or '.join(GATED_EVIDENCE)}",
                              param="gated_evidence", value=self.gated_evidence)
        if not 0.0 < self.gated_free_thresh <= 0.5:
            raise ConfigError(f"gated_free_thresh {self.gated_free_thresh}: expected 0 < gated_free_thresh <= 0.5",
                              param="gated_free_thresh", value=self.gated_free_thresh)
        if not self.res > 0:
            raise ConfigError(f"res {self.res}: expected a positive cell size in metres", param="res", value=self.res)

    def logodds(self) -> tuple[float, float, float, float]:
        return logit(self.p_hit), logit(self.p_miss), logit(self.p_min), logit(self.p_max)

    def thresholds(self, gated: bool = False) -> tuple[float, float]:
        """(free, occupied) class thresholds of a probabilistic map as log-odds; gated: of a map of
        visibility-gated net frames, free below gated_free_thresh (its frames carry less free evidence)."""
        return logit(self.gated_free_thresh if gated else self.free_thresh), logit(self.occupied_thresh)

    def to_dict(self) -> dict:
        return asdict(self)


def footprint(pose: np.ndarray, grid: GridSpec) -> np.ndarray:
    """The 4 corners (4, 2) in the global frame (m) of a sensor grid at pose (sensor -> global 4x4)."""
    c = np.array([[grid.x_min, grid.y_min], [grid.x_min, grid.y_max], [grid.x_max, grid.y_min], [grid.x_max, grid.y_max]])
    return c @ pose[:2, :2].T + pose[:2, 3]


def map_grid(poses: np.ndarray, grid: GridSpec, res: float, margin: float = 2.0) -> GridSpec:
    """A global-frame GridSpec (x, y metres) at `res` covering every frame's sensor grid, edges on multiples of res."""
    pts = np.concatenate([footprint(p, grid) for p in poses]) if len(poses) else np.zeros((1, 2))
    lo = np.floor((pts.min(0) - margin) / res) * res
    hi = np.ceil((pts.max(0) + margin) / res) * res
    # round to a whole number of cells (GridSpec checks it), without float drift
    nx, ny = int(round((hi[0] - lo[0]) / res)), int(round((hi[1] - lo[1]) / res))
    if nx * ny > MAX_MAP_CELLS:
        from labelgen.common.errors import ConfigError
        least = math.sqrt(nx * ny / MAX_MAP_CELLS) * res
        raise ConfigError(f"res {res:g}: the map of {hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m would be {nx} x {ny} "
                          f"cells, more than {MAX_MAP_CELLS}; expected a cell size of at least {least:.3g} m",
                          param="res", value=res)
    return GridSpec(x_min=float(lo[0]), x_max=float(lo[0] + nx * res), y_min=float(lo[1]), y_max=float(lo[1] + ny * res),
                    res=float(res))


@nb.njit(cache=True)
def _sensor_cell(i, j, rot, trans, sparams, mparams):
    """Sensor-grid (row, col) under map cell (i, j)'s centre, or (-1, -1) outside the sensor grid."""
    sx0, sy0, sres, srows, scols = sparams
    gx = mparams[0] + (i + 0.5) * mparams[2] - trans[0]
    gy = mparams[1] + (j + 0.5) * mparams[2] - trans[1]
    # global -> sensor: R^T (g - t)
    sx = rot[0, 0] * gx + rot[1, 0] * gy
    sy = rot[0, 1] * gx + rot[1, 1] * gy
    r = int(math.floor((sx - sx0) / sres))
    c = int(math.floor((sy - sy0) / sres))
    if r < 0 or r >= srows or c < 0 or c >= scols:
        return -1, -1
    return r, c


@nb.njit(cache=True)
def _row_span(i, rot, trans, sparams, mparams, j0, j1):
    """Columns [ja, jb) of map row i (within [j0, j1)) whose centres can fall into the sensor grid: the
    rotated rectangle's chord through the row, one cell of margin (each cell is still checked exactly
    by _sensor_cell), so a frame costs its footprint, not its bounding box."""
    sx0, sy0, sres, srows, scols = sparams
    mres = mparams[2]
    gx = mparams[0] + (i + 0.5) * mres - trans[0]
    lo_g, hi_g = -1e300, 1e300  # gy interval (global y - trans y, m)
    for axis in range(2):
        coef = rot[1, axis]  # sensor coordinate `axis` = rot[0, axis] * gx + rot[1, axis] * gy
        const = rot[0, axis] * gx
        lower = sx0 if axis == 0 else sy0
        upper = lower + (srows if axis == 0 else scols) * sres
        if abs(coef) < 1e-12:
            if const < lower or const >= upper:
                return j0, j0
            continue
        t1, t2 = (lower - const) / coef, (upper - const) / coef
        lo_g, hi_g = max(lo_g, min(t1, t2)), min(hi_g, max(t1, t2))
    if lo_g > hi_g:
        return j0, j0
    ja = int(math.floor((lo_g + trans[1] - mparams[1]) / mres - 0.5)) - 1
    jb = int(math.ceil((hi_g + trans[1] - mparams[1]) / mres - 0.5)) + 2
    return max(ja, j0), min(jb, j1)


@nb.njit(cache=True)
def _fuse_update(lo, seen, d, rot, trans, sparams, mparams, i0, i1, j0, j1, l_min, l_max):
    """Add one frame's per-cell log-odds update d (sensor grid, float64) to the log-odds map `lo` over map
    cells rows i0..i1, cols j0..j1 of its footprint, clamped to [l_min, l_max]; a cell whose d is 0 gets
    no measurement. rot (2x2) and trans (2,): sensor -> global; params: GridSpec.params()."""
    for i in range(i0, i1):
        ja, jb = _row_span(i, rot, trans, sparams, mparams, j0, j1)
        for j in range(ja, jb):
            r, c = _sensor_cell(i, j, rot, trans, sparams, mparams)
            if r < 0:
                continue
            x = d[r, c]
            if x == 0.0:  # no evidence: the cell stays as it is
                continue
            lo[i, j] = min(max(lo[i, j] + x, l_min), l_max)
            seen[i, j] = 1


@nb.njit(cache=True)
def _map_blockers(lo, l_occ, out, rot, trans, sparams, mparams, i0, i1, j0, j1):
    """Set out[r, c] = 1 (sensor grid, uint8) where a map cell of the frame's footprint (rows i0..i1, cols
    j0..j1) whose centre falls into sensor cell (r, c) has log-odds above l_occ: the map's occupied cells
    seen from the frame, by the inverse mapping _fuse_update writes with (a sensor cell holds 4 map cells
    at 0.4 / 0.2 m: one occupied map cell blocks it)."""
    for i in range(i0, i1):
        ja, jb = _row_span(i, rot, trans, sparams, mparams, j0, j1)
        for j in range(ja, jb):
            if lo[i, j] <= l_occ:
                continue
            r, c = _sensor_cell(i, j, rot, trans, sparams, mparams)
            if r >= 0:
                out[r, c] = 1


# ---------------------------------------------------------------- per-frame updates (sensor grid)

@nb.njit(cache=True)
def classes_update(cls, l_hit, l_miss):
    """A class grid (uint8) -> d: l_hit on OCCUPIED (1), l_miss on FREE (0), 0 (no measurement) elsewhere."""
    d = np.zeros(cls.shape, np.float64)
    for r in range(cls.shape[0]):
        for c in range(cls.shape[1]):
            v = cls[r, c]
            if v == 1:  # OCCUPIED
                d[r, c] = l_hit
            elif v == 0:  # FREE
                d[r, c] = l_miss
    return d


@nb.njit(cache=True)
def logodds_update(lg, l_hit, l_miss):
    """An ISM's log-odds grid (float32) -> d clipped to [l_miss, l_hit]: no frame weighs more than one hit / miss."""
    d = np.empty(lg.shape, np.float64)
    for r in range(lg.shape[0]):
        for c in range(lg.shape[1]):
            d[r, c] = min(max(lg[r, c], l_miss), l_hit)
    return d


@nb.njit(cache=True)
def probs_update(q, vis, vis_occ, l_hit, l_miss, mode):
    """The net's frame: q (3, rows, cols) uint8 probabilities (free, occupied, unobserved) * 255 -> d;
    vis (rows, cols) float32 the visibility weight of p_free (ones: ungated), vis_occ that of p_occ
    (ones: occupied evidence not gated), the shares (1 - vis) p_free and (1 - vis_occ) p_occ moved to
    p_unobs. mode 0 (expected): d = p_occ * l_hit + p_free * l_miss; mode 1 (mixture):
    d = ln((p_occ + p_unobs / 2) / (p_free + p_unobs / 2)) clipped to [l_miss, l_hit] (module doc);
    p_unobs = 1 (or no probability mass) is d = 0."""
    d = np.zeros(q.shape[1:], np.float64)
    for r in range(q.shape[1]):
        for c in range(q.shape[2]):
            pf, po, pu = float(q[0, r, c]), float(q[1, r, c]), float(q[2, r, c])
            s = pf + po + pu
            w, wo = float(vis[r, c]), float(vis_occ[r, c])
            pu += (1.0 - w) * pf + (1.0 - wo) * po  # what no ray reaches is no evidence (w = wo = 1: ungated)
            pf *= w
            po *= wo
            if s == 0.0 or pu == s:  # p_unobs = 1: no evidence
                continue
            if mode == 0:
                d[r, c] = (po * l_hit + pf * l_miss) / s
            else:
                a, b = po + 0.5 * pu, pf + 0.5 * pu
                if a == b:
                    continue
                d[r, c] = l_hit if b == 0.0 else (l_miss if a == 0.0 else min(max(math.log(a / b), l_miss), l_hit))
    return d


class Mapper:
    """A global log-odds map that fuses frames one at a time (see the module doc): `add_update` a frame's
    per-cell update d; `add` a class grid (`--fusion classes`), `add_logodds` an ISM's log-odds grid and
    `add_probs` the net's probabilities compute d first. Each touches only the map cells of the frame's
    footprint."""

    def __init__(self, mgrid: GridSpec, sensor_grid: GridSpec, params: MapParams = MapParams(),
                 fusion: str = "classes"):
        if fusion not in FUSIONS:
            from labelgen.common.errors import ConfigError
            raise ConfigError(f"fusion {fusion!r}: expected {' or '.join(FUSIONS)}", param="fusion", value=fusion)
        self.mgrid, self.sgrid, self.params, self.fusion = mgrid, sensor_grid, params, fusion
        self.lo = np.zeros(mgrid.shape, np.float32)
        self.seen = np.zeros(mgrid.shape, np.uint8)
        self._l = params.logodds()
        self._ones = None
        self._returns = None  # blocker "persistent": the returns' own log-odds map and its seen mask
        self.gated = False  # True once a visibility-gated net frame is fused: classes() uses gated_free_thresh
        self.n_frames = 0

    def _window(self, pose: np.ndarray):
        """Map rows i0..i1, cols j0..j1 of the bounding box of a frame's footprint, or None off the map."""
        corners = footprint(pose, self.sgrid)
        r, c, _ = self.mgrid.to_cells(np.array([corners.min(0), corners.max(0)]))
        i0, j0 = max(int(r[0]), 0), max(int(c[0]), 0)
        i1, j1 = min(int(r[1]) + 1, self.mgrid.rows), min(int(c[1]) + 1, self.mgrid.cols)
        return None if i0 >= i1 or j0 >= j1 else (i0, i1, j0, j1)

    def add_update(self, d: np.ndarray, pose: np.ndarray) -> None:
        """One frame's per-cell log-odds update d (rows, cols) in its sensor frame (0: no measurement),
        pose sensor -> global (4x4); the map is clamped to [logit p_min, logit p_max] after it."""
        self.n_frames += 1
        self._fuse_into(self.lo, self.seen, d, pose)

    def _fuse_into(self, lo: np.ndarray, seen: np.ndarray, d: np.ndarray, pose: np.ndarray) -> None:
        """add_update's fusion of d at pose into the log-odds map lo and its seen mask (this map's or
        the returns' map of blocker "persistent")."""
        w = self._window(pose)
        if w is None:
            return
        _, _, l_min, l_max = self._l
        _fuse_update(lo, seen, np.ascontiguousarray(d, np.float64),
                     np.ascontiguousarray(pose[:2, :2], np.float64), np.ascontiguousarray(pose[:2, 3], np.float64),
                     self.sgrid.params(), self.mgrid.params(), *w, l_min, l_max)

    def add(self, cls: np.ndarray, pose: np.ndarray) -> None:
        """One frame: class grid (rows, cols) in its sensor frame, pose sensor -> global (4x4)."""
        assert FREE == 0 and OCCUPIED == 1  # classes_update's codes
        l_hit, l_miss, _, _ = self._l
        self.add_update(classes_update(np.ascontiguousarray(cls, np.uint8), l_hit, l_miss), pose)

    def add_logodds(self, d: np.ndarray, pose: np.ndarray) -> None:
        """One frame's log-odds update (rows, cols) float32 in its sensor frame (clipped to one hit / miss)."""
        l_hit, l_miss, _, _ = self._l
        self.add_update(logodds_update(np.ascontiguousarray(d, np.float32), l_hit, l_miss), pose)

    def add_probs(self, q: np.ndarray, pose: np.ndarray, clusters: np.ndarray | None = None) -> None:
        """One frame of the net: (3, rows, cols) uint8 probabilities * 255 (free, occupied, unobserved);
        clusters (rows, cols): the frame's radar input grid, needed when params.visibility is "gated"."""
        l_hit, l_miss, _, _ = self._l
        q = np.ascontiguousarray(q, np.uint8)
        if self._ones is None:
            self._ones = np.ones(self.sgrid.shape, np.float32)
        vis, vis_occ = self._visibility(q, clusters, pose)
        self.add_update(probs_update(q, vis, vis_occ, l_hit, l_miss, NET_UPDATES.index(self.params.net_update)), pose)

    def occupied_in_view(self, pose: np.ndarray, lo: np.ndarray | None = None) -> np.ndarray:
        """uint8 (sensor rows, cols): 1 where the log-odds map `lo` (the returns' map of blocker
        "persistent" by default) as fused so far calls a cell under the frame at `pose` occupied
        (P(occ) > occupied_thresh): the persistent blockers."""
        out = np.zeros(self.sgrid.shape, np.uint8)
        lo = self.returns_map() if lo is None else lo
        w = self._window(pose)
        if w is not None:
            _map_blockers(lo, np.float32(logit(self.params.occupied_thresh)), out,
                          np.ascontiguousarray(pose[:2, :2], np.float64), np.ascontiguousarray(pose[:2, 3], np.float64),
                          self.sgrid.params(), self.mgrid.params(), *w)
        return out

    def returns_map(self) -> np.ndarray:
        """The log-odds map (float32, map grid) of the radar's returns alone that blocker "persistent"
        keeps: each gated frame's clusters are hits, the cells in front of them on their rays misses."""
        if self._returns is None:
            self._returns = np.zeros(self.mgrid.shape, np.float32), np.zeros(self.mgrid.shape, np.uint8)
        return self._returns[0]

    def _add_returns(self, clusters: np.ndarray, pose: np.ndarray) -> None:
        """Fuse a frame's returns into returns_map: every cluster cell OCCUPIED (a hidden one too: each is a
        return), FREE the cells in front of a ray's first cluster (the hard visibility of the clusters alone,
        the ray-trace baseline's free cells: tests/test_visibility.py), the rest UNOBSERVED."""
        from labelgen.visibility import visibility
        vis = visibility(clusters, np.zeros(self.sgrid.shape, np.float32), self.sgrid, "hard")
        cls = np.where(clusters != 0, np.uint8(OCCUPIED), np.where(vis == 1.0, np.uint8(FREE), np.uint8(UNOBSERVED)))
        l_hit, l_miss, _, _ = self._l
        self._fuse_into(self.returns_map(), self._returns[1], classes_update(cls, l_hit, l_miss), pose)

    def _visibility(self, q: np.ndarray, clusters: np.ndarray | None,
                    pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The weights of the frame's p_free and p_occ per sensor cell: ones ungated, else labelgen.visibility
        of the frame's clusters and the net's p_occ for p_free, and for p_occ ones (gated_evidence "free")
        or that visibility with 1 on the cluster cells (gated_evidence "all": a return is a measurement
        wherever it lies, the net's occupied claim behind it is not)."""
        if self.params.visibility == "none":
            return self._ones, self._ones
        if clusters is None:
            raise ValueError("visibility 'gated': add_probs needs the frame's radar input grid (clusters)")
        from labelgen.visibility import visibility
        self.gated = True
        s = q.sum(0, dtype=np.float32)
        p_occ = np.divide(q[1], s, out=np.zeros(s.shape, np.float32), where=s > 0)
        if self.params.blocker == "persistent":  # the returns' map's occupied cells, this frame's p_occ > blocker_p_occ
            block = self.occupied_in_view(pose) | (p_occ > np.float32(self.params.blocker_p_occ))
            vis = visibility(clusters, block.astype(np.float32), self.sgrid, "hard", 0.5)
            self._add_returns(clusters, pose)  # after the gate: the frame blocks by what came before it
        else:
            vis = visibility(clusters, p_occ, self.sgrid, self.params.blocker, self.params.blocker_p_occ)
        if self.params.gated_evidence == "free":
            return vis, self._ones
        return vis, np.where(clusters != 0, np.float32(1.0), vis)

    def classes(self) -> np.ndarray:
        """uint8 class per map cell. classes fusion: OCCUPIED l > 0, FREE l < 0, else UNOBSERVED;
        probabilistic: OCCUPIED above occupied_thresh, FREE below free_thresh (gated_free_thresh for
        visibility-gated net frames), else UNOBSERVED."""
        if self.fusion == "classes":
            return map_classes(self.lo, self.seen)
        return map_classes(self.lo, self.seen, *self.params.thresholds(self.gated))


def map_classes(lo: np.ndarray, seen: np.ndarray | None = None, l_free: float = 0.0, l_occ: float = 0.0) -> np.ndarray:
    """Log-odds -> classes: OCCUPIED l > l_occ, FREE l < l_free, else (and never seen) UNOBSERVED."""
    out = np.full(lo.shape, UNOBSERVED, np.uint8)
    out[lo > l_occ] = OCCUPIED
    out[lo < l_free] = FREE
    if seen is not None:
        out[seen == 0] = UNOBSERVED
    return out


def fuse(frames_cls, poses: np.ndarray, mgrid: GridSpec, sensor_grid: GridSpec, params: MapParams = MapParams()) -> Mapper:
    """Fuse an iterable of class grids with their poses in the given order (time order)."""
    m = Mapper(mgrid, sensor_grid, params)
    for cls, pose in zip(frames_cls, poses):
        m.add(cls, pose)
    return m


def time_order(timestamps: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """Indices that sort frames by time (ties by channel): the order a car would fuse them."""
    return np.lexsort((channel, timestamps))
