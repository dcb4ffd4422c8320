"""Radar model: an ARS408-like cluster list per sweep (~13 Hz), ray cast against the world.

Clusters come from fixed scattering centres on each surface, one per resolution cell, so they recur from
sweep to sweep as real ones do; foliage (RADAR_TRANSPARENT) stops the lidar but only attenuates the radar, which
returns from inside it and from what stands behind it; under vehicle bodies the radar sees what stands
behind them. Output records
are in the radar's sensor frame (x forward, y left, m; velocities m/s; z = 0), as nuScenes stores them.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from .cast import FACE_X, cast_rays, path_through, surface_normals
from .world import K_CANOPY, K_CAR, K_HEDGE, K_TRUCK

RADAR_HZ = 13.0
RADAR_MAX_POINTS = 125          # the ARS408 reports at most 125 clusters per sweep
RADAR_FAN_DEG = np.arange(-60.0, 60.0001, 0.25)  # ray fan that finds first surfaces, sensor frame
R_REF = 140.0                # range (m) at which a 0 dBsm target has detection probability 1/2
CLUSTER_SPACING = (0.35, 0.7)  # per-box factor on the kinds' cluster spacing
# Real clusters come back sweep after sweep from the same scattering centres (corners, window
# frames, wheel arches): measured on scene-0916, 42 % of the points of a keyframe have one within
# 1 m in the keyframe 0.5 s before. So clusters sit at fixed places on each surface and most of
# their RCS is fixed too; RCS_PERSIST is the correlation of a cluster's RCS between sweeps.
RCS_PERSIST = 0.85
AZ_RESOLUTION_DEG = 0.5      # clusters closer in azimuth than this merge
CLUTTER_PER_SWEEP = 0.75      # mean random false alarms per radar sweep (rain, side lobes)
SCATTER_PD = 0.08             # detection probability per sweep of a visible road-surface scatterer in range
SCATTER_RANGE = 60.0          # m
GHOSTS_PER_SWEEP = 18.0       # mean returns per sweep from behind a detected surface
# Per-channel sensitivity (dB): the five are one sensor (ARS408-21), so one gain; R_REF sets its sensitivity.
# Gain hardly sets the cluster count: -16 dB on every channel moved FRONT / FL / FR 120 / 63 / 115 to 116 / 49 /
# 104 clusters per sweep (radar-only sweeps at every 4th keyframe time of seed 0's keep-left scenes among 0-9):
# within 60 m nearly every centre clears the SNR, and the RCS report floor and the geometry set the count.
RADAR_GAIN_DB = {"RADAR_FRONT": 0.0, "RADAR_FRONT_LEFT": 0.0, "RADAR_FRONT_RIGHT": 0.0,
                 "RADAR_BACK_LEFT": 0.0, "RADAR_BACK_RIGHT": 0.0}
# A cluster is one scattering centre of an object, not the whole object: RADAR_KINDS' means are whole-target
# RCS (a car about 10 dBsm at 77 GHz), and a car returns 2-4 clusters, each a share of it (-3 to -6 dB). The
# median reported RCS of keyframe clusters is 2.5 dBsm on scene-0916, against 5.0-7.0 per channel without this
# offset and 1.0-2.5 with it (the same sweeps as above); foliage volume clusters keep their sigma0-based RCS.
CLUSTER_RCS_DB = -6.0
# Foliage (hedges, shrubs, tree crowns) is partly transparent at 77 GHz: the one-way specific attenuation
# through vegetation is 0.4 dB/m measured at 73 GHz (Rappaport & Deng, ICC 2015, "73 GHz wideband
# millimeter-wave foliage and ground reflection measurements"; they cite 2.5 dB/m for pecan trees in leaf,
# 0.75 bare, and 2-4 dB/m at 38 GHz for dry leaves), so each scene draws its rate from 0.4-2.5 dB/m
# (RadarModel.foliage_db_per_m). The radar casts through foliage; what stands behind it loses
# 2 x rate x depth dB, and the foliage itself returns volume clusters from inside it.
RADAR_TRANSPARENT = (K_HEDGE, K_CANOPY)
# Foliage volume backscatter: sigma0 about -10 dB (m^2/m^2) for trees at millimetre waves near grazing
# (Ulaby & Dobson, Handbook of Radar Scattering Statistics for Terrain, 1989), times the foliage face seen in one
# near-scan azimuth cell: r x 3.2 deg (the ARS408's near-scan azimuth resolution at boresight, datasheet) wide
# and 1.8 m high (hedges 1-2 m; a crown's lower part in the beam): RCS -10 + 10 log10(0.1 r) dBsm at range r
# (m), a cluster's depth inside the foliage drawn from the two-way penetration profile exp(-2 a d).
FOLIAGE_SIGMA0_DB, FOLIAGE_CELL_M2_PER_M = -10.0, 1.8 * math.radians(3.2)
# Vehicle bodies stand 0.15-0.3 m over the road: the ARS408 sees under them (the road bounce), so it reports
# the next object behind a car, "the vehicle in front of the vehicle in front" of ACC radars. Cast from the
# level layer only (the path runs under the body), with a two-way loss drawn per scene
# (RadarModel.under_body_loss_db). The measured statistic is the share of keyframe clusters within 70 m in the
# shadow of an annotated vehicle (labelgen.synth.stats.vehicle_shadow_share, printed by bench/synth_stats.py):
# 0.362 on scene-0916, 0.171 on seed 0's scenes 0-9 without this path, 0.355 with 10-20 dB (0.363 on their lots).
# The path exists where the bounce clears the body: from a radar h m up, the ray that meets the road at x_b
# passes under a body c m above the road from x_b (1 - c / h) on, so a vehicle entered at d and left at d + w
# lets it under when d h / (h - c) >= d + w (bounce beyond the body; a lower bounce needs the far leg under it
# too). Clearance c: passenger cars 0.15-0.2 m, trucks and buses about 0.3 m.
VEHICLE_KINDS = (K_CAR, K_TRUCK)
UNDER_BODY_CLEARANCE_M = {K_CAR: 0.2, K_TRUCK: 0.3}
# Per world kind (labelgen.synth.world K_*): RCS mean and sd (dBsm), cluster spacing along the
# visible surface (m; 0 = compact target) and expected clusters of a compact target.
RADAR_KINDS = np.array([
    # rcs_mu, rcs_sd, spacing, clusters
    [12.0, 5.0, 1.5, 0.0],    # building façade
    [9.0, 5.0, 1.5, 0.0],     # wall
    [4.0, 5.0, 2.0, 0.0],     # fence
    [11.0, 4.0, 2.5, 0.0],    # guard rail
    [-20.0, 1.0, 0.0, 0.0],   # kerb (below the radar beam anyway)
    [3.0, 3.0, 0.0, 1.0],     # pole
    [1.0, 3.0, 0.0, 1.0],     # tree trunk
    [-10.0, 3.0, 1.5, 0.0],   # tree canopy (foliage: RCS from FOLIAGE_SIGMA0_DB, see RADAR_TRANSPARENT)
    [10.0, 4.0, 3.2, 0.0],    # car
    [16.0, 4.0, 1.5, 0.0],    # truck / bus
    [-6.0, 3.0, 0.0, 1.0],    # pedestrian
    [4.0, 3.0, 0.0, 1.0],     # barrier
    [-10.0, 3.0, 1.5, 0.0],   # hedge / shrub (foliage: RCS from FOLIAGE_SIGMA0_DB, see RADAR_TRANSPARENT)
    [-12.0, 3.0, 1.0, 0.0],   # terrain: an earth slope at grazing incidence, opaque but rarely over the RCS floor
])
# kind -> membership, indexed by a box's kind: the same booleans np.isin gives, without its per-call cost
_TRANSPARENT_KIND = np.isin(np.arange(len(RADAR_KINDS)), RADAR_TRANSPARENT)
_VEHICLE_KIND = np.isin(np.arange(len(RADAR_KINDS)), VEHICLE_KINDS)
_MU, _SD, _SPACING, _CLUSTERS = range(4)
SPECULAR_SPACING = 1.4       # kinds spaced wider than this are walls/façades: specular

PCD_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("dyn_prop", "i1"), ("id", "<i2"), ("rcs", "<f4"),
              ("vx", "<f4"), ("vy", "<f4"), ("vx_comp", "<f4"), ("vy_comp", "<f4"),
              ("is_quality_valid", "i1"), ("ambig_state", "i1"), ("x_rms", "i1"), ("y_rms", "i1"),
              ("invalid_state", "i1"), ("pdh0", "i1"), ("vx_rms", "i1"), ("vy_rms", "i1")]
PCD_DTYPE = np.dtype(PCD_FIELDS)



@dataclass(frozen=True)
class RadarModel:
    """One scene's radar: the sensor model's free parameters (the defaults are the fixed model of
    earlier worlds). A real ARS408 varies from unit to unit, mounting to mounting and day to day
    (bumper paint, rain, road surface), so each scene draws its own (see draw_radar_model)."""

    gain_db: float = 0.0            # added to every channel's sensitivity (RADAR_GAIN_DB)
    pd_width_db: float = 2.0        # width of the logistic detection curve around SNR 0 dB
    rcs_sd_scale: float = 1.0       # on every kind's RCS spread (RADAR_KINDS sd)
    rcs_persist: float = RCS_PERSIST
    clutter_scale: float = 1.0      # on random false alarms and road-surface scatterer detection
    ghost_scale: float = 1.0        # on returns from behind the first surface
    range_noise_scale: float = 1.0  # on the range noise 0.1 m + 0.15 % of range
    az_noise_scale: float = 1.0     # on the azimuth noise 0.4 deg (far) / 0.8 deg (near)
    foliage_db_per_m: float = 1.0   # one-way attenuation through foliage (dB/m)
    under_body_loss_db: float = 15.0  # two-way loss of the path under a vehicle body (dB)

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULT_RADAR = RadarModel()

# Per-scene ranges of RadarModel, each from a sensor specification or a statistic of scene-0916
# (bench/synth_stats.py, labelgen.store_stats.radar_stats on keyframe stores, measured against the
# fixed default model on the 30-scene world; none is chosen by a score):
# - gain: the five channels of scene-0916 report 33-104 clusters per keyframe sweep, and under the
#   fixed per-channel gains the synthetic/real point-count ratio spans 0.74-1.43 per channel;
#   +-3 dB moves a channel's count by about that much.
# - pd width: ARS408 detection is a threshold on a fluctuating SNR (Swerling-like targets); 1-3 dB
#   brackets the default 2 dB, and it sets how often a fixed centre returns: the share of clusters
#   with one of the previous keyframe within 1 m is 0.49 on scene-0916 against 0.41 with the default.
# - RCS spread: in-grid clusters' RCS sd is 6.5 dB on scene-0916 against 7.3 dB with the default.
# - RCS persistence: the RCS correlation of those 1 m pairs is 0.66 on both; 0.75-0.95 spans it.
# - clutter: false alarms per free cell per sweep are 0.0009 on scene-0916 and 0.0011 with the
#   default; x0.5-2 (log-uniform) covers that and other road surfaces and weather.
# - ghosts: the share of clusters in unobserved cells is 0.47 on scene-0916 (0.26 on the default
#   world's streets, where less lies behind surfaces); x0.5-2 (log-uniform).
# - noise: ARS408-21 datasheet accuracy is 0.10 m (near) to 0.40 m (far) in range and 0.1 deg (far)
#   to 0.3-1 deg (near) in azimuth; the 1 m pair distance is 0.39 m on scene-0916 against 0.36 m
#   with the default, so both scales span x0.75-1.5.
# - foliage: 0.4-2.5 dB/m one way (log-uniform), the measured range at 73 GHz (see RADAR_TRANSPARENT).
# - under-body loss: see VEHICLE_KINDS.
RADAR_MODEL_RANGES = {"gain_db": (-3.0, 3.0), "pd_width_db": (1.0, 3.0), "rcs_sd_scale": (0.8, 1.2),
                      "rcs_persist": (0.75, 0.95), "clutter_scale": (0.5, 2.0), "ghost_scale": (0.5, 2.0),
                      "range_noise_scale": (0.75, 1.5), "az_noise_scale": (0.75, 1.5),
                      "foliage_db_per_m": (0.4, 2.5), "under_body_loss_db": (10.0, 20.0)}
_LOG_UNIFORM = ("clutter_scale", "ghost_scale", "foliage_db_per_m")


def draw_radar_model(rng: np.random.Generator) -> RadarModel:
    """A scene's RadarModel, uniform (log-uniform for the rate scales) over RADAR_MODEL_RANGES."""
    kw = {}
    for name, (lo, hi) in RADAR_MODEL_RANGES.items():
        kw[name] = float(math.exp(rng.uniform(math.log(lo), math.log(hi))) if name in _LOG_UNIFORM
                         else rng.uniform(lo, hi))
    return RadarModel(**kw)

_FAN = np.radians(RADAR_FAN_DEG)
# The ARS408's beam is 20 deg (near scan) / 14 deg (far scan) wide in elevation (datasheet), so from its
# 0.5-0.8 m mounting it sees façades over cars, walls and the crest of a lot's terrain, not only what a level
# ray meets first: the fan is cast level and at these elevations, each layer's first surfaces all candidates.
RADAR_ELEV_DEG = (0.0, 3.0, 6.0, 9.0)
ELEV_HALF_BEAM_DEG = (10.0, 7.0)     # near / far scan: half the datasheet's elevation field of view


def elevation_loss_db(elev, far):
    """Two-way antenna loss (dB) at elevation elev (rad) off the boresight: a Gaussian beam that is 3 dB
    down one way at the edge of the datasheet field of view (6 dB two-way), narrower for the far scan."""
    half = np.radians(np.where(far, ELEV_HALF_BEAM_DEG[1], ELEV_HALF_BEAM_DEG[0]))
    return 6.0 * (np.asarray(elev) / half) ** 2

# ARS408 coverage: far scan +-9 deg to 250 m; near scan to 100 m (nuScenes radars report near-scan clusters
# that far: scene-0916's reach a 99th percentile of 113 m within +-30 deg and 102 m at 30-45 deg) over its
# whole +-60 deg, where the antenna pattern (near_pattern_loss_db) rather than a hard range sets how far it sees.
FAR_SCAN_DEG, NEAR_SCAN_M, FAR_SCAN_GAIN_DB = 9.0, 100.0, 16.0
_FAN_RANGE = np.where(np.abs(RADAR_FAN_DEG) <= FAR_SCAN_DEG, 250.0, NEAR_SCAN_M)
# The near scan's antenna gain falls beyond +-45 deg: the ARS408-21 datasheet gives its near range as 70 m over
# 0...+-45 deg and 20 m at +-60 deg, i.e. 40 log10(70 / 20) = 21.8 dB less two-way gain at 60 deg (range goes
# as gain^(1/2) two-way), taken linear in dB from 45 to 60 deg. The loss enters the SNR, not the reported RCS
# (the radar knows its pattern): on scene-0916 the median RCS of clusters at 10-40 m rises off the boresight,
# 1.0 / 0.0 / 3.5 dBsm (FRONT / side / BACK radars) at 30-40 deg, 9.5 / 3.0 / 10.5 at 55-60 deg: only strong
# targets clear the threshold there (labelgen.synth.stats.near_scan_azimuth). Per 5 deg at 55-60 deg it reports
# 1.15 / 0.90 / 1.39 clusters a sweep; the world gave 3.1 / 4.4 / 3.3 under the hard narrowing to 50 m it had
# (100 m at 40 deg to 50 m at 60) and 2.3 / 3.7 / 2.6 with this loss (seed 0, 20 scenes): this model's detection
# margin near the sensor is larger than the real one's, so the pattern removes fewer clusters than it does there.
NEAR_PATTERN_DEG, NEAR_PATTERN_LOSS_DB = (45.0, 60.0), 40.0 * math.log10(70.0 / 20.0)


def near_pattern_loss_db(az):
    """Two-way near-scan antenna loss (dB) at azimuth az (rad, sensor frame): 0 within NEAR_PATTERN_DEG[0],
    rising linearly to NEAR_PATTERN_LOSS_DB at NEAR_PATTERN_DEG[1] (and on at that slope beyond)."""
    lo, hi = NEAR_PATTERN_DEG
    return NEAR_PATTERN_LOSS_DB * np.maximum(np.degrees(np.abs(np.asarray(az))) - lo, 0.0) / (hi - lo)

# dyn_prop of static targets and of clutter (a static return too): shares measured on scene-0916.
# The ARS408 calls many static clusters moving (0), oncoming (2) or crossing (6): the static shares
# are those of its 13338 clusters with compensated speed < 1 m/s.
# the fan of every elevation layer, layer by layer (level first): sensor-frame directions, elevations, ranges
_LAYER_ELEV = np.repeat(np.radians(RADAR_ELEV_DEG), len(_FAN))
_LAYER_DIRS = np.stack([np.cos(np.tile(_FAN, len(RADAR_ELEV_DEG))) * np.cos(_LAYER_ELEV),
                        np.sin(np.tile(_FAN, len(RADAR_ELEV_DEG))) * np.cos(_LAYER_ELEV), np.sin(_LAYER_ELEV)], -1)
_LAYER_RANGE = np.tile(_FAN_RANGE, len(RADAR_ELEV_DEG))
_DYN_STATIC = (np.array([1, 3, 0, 2, 6, 4, 5, 7]), np.array([0.527, 0.272, 0.078, 0.063, 0.032, 0.015, 0.010, 0.003]))
# Reported RCS and cluster states, measured on scene-0916's 15,691 keyframe clusters (bench/synth_stats.py
# prints the resulting share passing the state filter per range band against the real lists). The
# weakest reported RCS is exactly -5.0 dBsm and the -5.0 bin (0.5 dB steps) holds half as many as its
# neighbours: a report threshold, not a clip.
RCS_FLOOR = -5.0
# invalid_state 4 ("valid cluster with low RCS") is a sharp threshold: of the clusters in state 0 or 4
# at 15-40 m, all below -8 + 0.2 r dBsm are 4 and all above are 0 (the 50 % point per 5 m band:
# -4.6 / -3.5 / -2.7 / -1.6 / -0.6 dBsm at 17.5 ... 37.5 m), and from 40 m on every cluster below 0 dBsm.
def low_rcs_threshold(r):
    """RCS (dBsm) below which an ARS408 cluster at range r (m) is flagged invalid_state 4."""
    return np.minimum(0.0, -8.0 + 0.2 * np.asarray(r))


# Near the sensor the ARS408 reports far fewer clusters than the surfaces there offer: scene-0916's radars
# give 0.76 / 2.7 / 5.6 / 6.0 clusters per keyframe sweep at 3-6 / 6-10 / 10-15 / 15-20 m against 2.8 /
# 6.5 / 6.6 / 6.0 from the same model without this loss in the synthetic enclosed lots (fewer obstacles
# near the ego there: occupied share at 0-30 m 0.05 against 0.079), while from 20 m on the real radars
# report as many or more. A share min(1, (r / 14 m)^1.2) of the clusters at range r is reported
# (0.26 / 0.51 / 0.87 at 4.5 / 8 / 12.5 m, the ratios measured 0.27 / 0.42 / 0.84).
NEAR_FIELD_R, NEAR_FIELD_EXP = 14.0, 1.2


def near_field_share(r):
    """Share of the clusters at range r (m) that the radar reports (1 from NEAR_FIELD_R on)."""
    return np.minimum(1.0, np.maximum(np.asarray(r, np.float64), 0.0) / NEAR_FIELD_R) ** NEAR_FIELD_EXP


# Every cluster the ARS408 calls dyn_prop 4 ("unknown", mostly movers) is invalid_state 7 and ambig_state 0
# (1565 of scene-0916's 1580). Of the others, a range-dependent share carries another invalid state (all
# dropped by the devkit's default state filter), the same for weak and strong clusters; the codes in the shares
# measured (11 no local maximum, 9 high child probability, 16 high multi-target probability, 3 far range
# not confirmed in near range, ...). ambig_state 3 (unambiguous) for 0.83-0.96 of them, else 0 / 1 / 2.
STATE_RANGE_EDGES = np.array([0.0, 6.0, 15.0, 100.0])
P_OTHER_INVALID = np.array([0.198, 0.208, 0.305, 0.370])
P_UNAMBIG_VALID = np.array([0.961, 0.947, 0.881, 0.890])
P_UNAMBIG_OTHER = np.array([0.947, 0.831, 0.831, 0.961])
OTHER_INVALID = (np.array([11, 9, 16, 3, 10, 15, 8, 6, 12]),
                 np.array([1679, 977, 908, 288, 158, 111, 27, 27, 2]) / 4177.0)
AMBIGUOUS = (np.array([0, 1, 2]), np.array([315, 1080, 376]) / 1771.0)


def _hash_unit(key: np.ndarray, salt: int) -> np.ndarray:
    """Integer keys -> uniform (0, 1), the same for the same key in every sweep (splitmix64)."""
    h = np.asarray(key).astype(np.uint64) + np.uint64((salt * 0x9E3779B97F4A7C15) % 2 ** 64)
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h = h ^ (h >> np.uint64(31))
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) / float(2 ** 53)


def _hash_normal(key: np.ndarray, salt: int) -> np.ndarray:
    """Integer keys -> standard normal, fixed per key (Box-Muller on two hashes)."""
    u1, u2 = _hash_unit(key, salt), _hash_unit(key, salt + 1)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def _pick(rng, values_probs, n):
    v, p = values_probs
    return v[rng.choice(len(v), size=n, p=p)]


def _first_surfaces(boxes, kinds, sensor_to_global, model: RadarModel = DEFAULT_RADAR, rng=None):
    """Cast the fan at every RADAR_ELEV_DEG layer through foliage. Returns per ray of the level layer the range
    t (m) to its first opaque surface; and per candidate return (the first opaque surfaces of all layers, the
    foliage volume entered on the way, and under vehicle bodies the level layer's next surface): fan ray
    index, box, range (m), cosine of incidence, face, elevation (rad), the global direction of its ray, the
    two-way propagation loss (dB) and the range (m) from its entry point into its box, plus the origin."""
    origin = sensor_to_global[:3, 3].copy()
    fol_mask = _TRANSPARENT_KIND[kinds]
    seen, fol = np.flatnonzero(~fol_mask), np.flatnonzero(fol_mask)
    sub = np.ascontiguousarray(boxes[seen])
    dirs_g = np.ascontiguousarray(_LAYER_DIRS @ sensor_to_global[:3, :3].T)
    t, hit, face = cast_rays(origin, dirs_g, _LAYER_RANGE, sub, False, 720)   # all layers in one call: one binning
    two_way = 2.0 * model.foliage_db_per_m
    fb = np.ascontiguousarray(boxes[fol])
    if len(fol):
        depth, t_in, f_hit, f_face, t_out = path_through(origin, dirs_g, t, fb, 720)
    else:
        depth, f_hit = np.zeros(len(t)), np.full(len(t), -1)
    hits = np.flatnonzero(hit >= 0)
    parts = [(hits, seen[hit[hits]], t[hits], face[hits], two_way * depth[hits], np.zeros(len(hits)))]
    vol = np.flatnonzero(f_hit >= 0)
    if len(vol):
        # a volume cluster at depth d inside the first foliage entered, drawn from the two-way penetration
        # profile exp(-2 a d) (a in Np/m), up to where the ray leaves that box or meets the opaque surface
        alpha2 = two_way * math.log(10.0) / 10.0
        u = rng.random(len(vol)) if rng is not None else np.full(len(vol), 0.5)
        chord = np.minimum(t_out[vol], t[vol]) - t_in[vol]
        d = np.minimum(-np.log1p(-u * (1.0 - np.exp(-alpha2 * chord))) / alpha2, chord)
        parts.append((vol, fol[f_hit[vol]], t_in[vol], f_face[vol], np.zeros(len(vol)), d))
    n_fan = len(_FAN)
    under = hits[(hits < n_fan) & _VEHICLE_KIND[kinds[seen[hit[hits]]]]]
    if len(under):
        veh = seen[_VEHICLE_KIND[kinds[seen]]]
        w = path_through(origin, np.ascontiguousarray(dirs_g[under]), _LAYER_RANGE[under],
                         np.ascontiguousarray(boxes[veh]), 720)[4] - t[under]    # the chord through the body met
        c = np.where(kinds[seen[hit[under]]] == K_TRUCK, UNDER_BODY_CLEARANCE_M[K_TRUCK], UNDER_BODY_CLEARANCE_M[K_CAR])
        h = max(float(origin[2]), 1e-3)
        under = under[t[under] * h / np.maximum(h - c, 1e-6) >= t[under] + w]
    if len(under):
        # the level layer's rays under the vehicle bodies they met: the next opaque surface past every vehicle
        rest = seen[~_VEHICLE_KIND[kinds[seen]]]
        d_u = np.ascontiguousarray(dirs_g[under])
        t2, hit2, face2 = cast_rays(origin, d_u, _LAYER_RANGE[under], np.ascontiguousarray(boxes[rest]), False, 720)
        ok = np.flatnonzero(hit2 >= 0)
        dep2 = path_through(origin, d_u[ok], t2[ok], fb, 720)[0] if len(fol) else np.zeros(len(ok))
        parts.append((under[ok], rest[hit2[ok]], t2[ok], face2[ok], model.under_body_loss_db + two_way * dep2,
                      np.zeros(len(ok))))
    idx, b, r, fc, loss, dr = (np.concatenate([p[k] for p in parts]) for k in range(6))
    ray, elev, dirs_h = idx % n_fan, _LAYER_ELEV[idx], dirs_g[idx]
    nrm = surface_normals(dirs_h, b, fc, boxes)
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", nrm, dirs_h)), 0.0, 1.0)
    return t[:n_fan], ray, b, r, cos_inc, fc, elev, dirs_h, loss, dr, origin


def _scattering_centres(boxes, vel, origin, dirs_h, ray, b, r, face, spacing_kind):
    """Extended surfaces: one scattering centre per `spacing` m of each face (box-local coordinate
    along the face), seen by the ray nearest it, none finer than the azimuth resolution.
    Returns the selection mask over the hit rays and each ray's centre key."""
    bx = boxes[b]
    dx = origin[0] + r * dirs_h[:, 0] - bx[:, 0]
    dy = origin[1] + r * dirs_h[:, 1] - bx[:, 1]
    lx, ly = dx * bx[:, 6] + dy * bx[:, 7], -dx * bx[:, 7] + dy * bx[:, 6]
    fx = face == FACE_X
    u = np.where(fx, ly, lx)                                    # m along the face
    side = np.where(fx, 2 * (lx > 0), 1 + 2 * (ly > 0))         # which of the four faces
    spacing = spacing_kind * (CLUSTER_SPACING[0] + (CLUSTER_SPACING[1] - CLUSTER_SPACING[0]) * _hash_unit(b, 7))
    # moving vehicles split into more clusters: wheels and body separate in Doppler
    spacing = spacing * np.where(np.hypot(vel[b, 0], vel[b, 1]) > 0.4, 0.7, 1.0)
    cell = np.floor(u / np.maximum(spacing, 1e-6)).astype(np.int64)
    off_centre = np.abs(u - (cell + 0.5) * spacing)
    key = (b * 8 + side) * 100003 + cell
    order = np.lexsort((off_centre, key))
    first = np.zeros(len(b), bool)
    if len(b):
        first[order[np.r_[True, key[order][1:] != key[order][:-1]]]] = True
    sel_ext = (spacing_kind > 0) & first
    # azimuth resolution: of two selected rays of one box closer than it, the later one merges
    min_gap = max(1, int(round(AZ_RESOLUTION_DEG / (RADAR_FAN_DEG[1] - RADAR_FAN_DEG[0]))))
    cand = np.flatnonzero(sel_ext)
    cand = cand[np.lexsort((ray[cand], b[cand]))]
    close = (b[cand][1:] == b[cand][:-1]) & (ray[cand][1:] - ray[cand][:-1] < min_gap)
    sel_ext[cand[1:][close]] = False
    return sel_ext, key


# The ARS408 reports one cluster per resolution cell of its range x azimuth x Doppler map (datasheet: range
# resolution 0.39 m near scan, 1.79 m far scan; azimuth resolution 1.6 deg far scan, 3.2 deg near scan at
# boresight, 4.5 deg at +-45 deg and 12.3 deg at +-60 deg; velocity resolution 0.43 km/h near, 0.37 far). Of two
# detections of one scan closer than a cell in range and azimuth with about the same radial velocity, the
# weaker is not reported. Measured on scene-0916's near-scan clusters of a keyframe: 3-4 % have another within
# 0.4 m in range and 1 deg in azimuth (0-30, 30-60, 60+ m: 0.043 / 0.035 / 0.030 within +-30 deg), against
# 15 / 24 / 28 % in the world without this rule, whose façade and car centres (0.5-2 m apart) each made a
# cluster (labelgen.synth.stats.cluster_neighbours).
RANGE_RES_M = (0.39, 1.79)                           # near, far scan
AZ_RES_NEAR = (np.array([0.0, 45.0, 60.0]), np.array([3.2, 4.5, 12.3]))   # |azimuth| deg -> resolution deg
AZ_RES_FAR_DEG = 1.6
VEL_RES_MS = (0.43 / 3.6, 0.37 / 3.6)


def azimuth_resolution_deg(az, far):
    """ARS408 azimuth resolution (deg) at azimuth az (rad, sensor frame) of the near (far False) or far scan."""
    near = np.interp(np.degrees(np.abs(np.asarray(az, np.float64))), *AZ_RES_NEAR)
    return np.where(far, AZ_RES_FAR_DEG, near)


@nb.njit(cache=True)
def _resolve(r, az, vr, snr, far, az_res, rres_near, rres_far, vres_near, vres_far):
    n = r.shape[0]
    order = np.argsort(-snr)
    keep = np.zeros(n, np.bool_)
    kept = np.empty(n, np.int64)
    m = 0
    for q in range(n):
        i = order[q]
        rres = rres_far if far[i] else rres_near
        vres = vres_far if far[i] else vres_near
        free = True
        for p in range(m):
            j = kept[p]
            if far[j] == far[i] and abs(r[j] - r[i]) < rres and abs(vr[j] - vr[i]) < vres \
                    and abs(az[j] - az[i]) < max(az_res[i], az_res[j]):
                free = False
                break
        if free:
            keep[i] = True
            kept[m] = i
            m += 1
    return keep


def resolve_cells(r, az, vr, snr, far):
    """Mask of the detections reported, one per resolution cell: strongest (snr, dB) first, each detection
    not within a cell (RANGE_RES_M in range r, m; azimuth_resolution_deg in azimuth az, rad; VEL_RES_MS in
    compensated radial velocity vr, m/s) of a stronger one of its scan (far) already reported."""
    far = np.asarray(far, np.bool_)
    res = np.radians(azimuth_resolution_deg(az, far))
    return _resolve(np.asarray(r, np.float64), np.asarray(az, np.float64), np.asarray(vr, np.float64),
                    np.asarray(snr, np.float64), far, res, RANGE_RES_M[0], RANGE_RES_M[1], VEL_RES_MS[0],
                    VEL_RES_MS[1])


def _detections(boxes, kinds, vel, sensor_to_global, gain_db, rng, model: RadarModel = DEFAULT_RADAR):
    """Target detections: scattering centres and compact targets that pass the radar equation, one per
    resolution cell of each scan (resolve_cells).

    Returns ray range t of every fan ray, and per detection: box, range (m), RCS (dBsm), SNR (dB),
    azimuth (rad, sensor frame), centre key and whether the far scan detected it."""
    t, ray, b, r, cos_inc, face, elev, dirs_h, loss, dr, origin = _first_surfaces(boxes, kinds, sensor_to_global,
                                                                                  model, rng)
    kt = RADAR_KINDS[kinds[b]]
    ext = kt[:, _SPACING] > 0
    sel_ext, key = _scattering_centres(boxes, vel, origin, dirs_h, ray, b, r, face, kt[:, _SPACING])
    foliage = _TRANSPARENT_KIND[kinds[b]]
    # a box's volume clusters are centres of their own (keys apart from its face's), drawn once per sweep
    key = np.where(foliage & (dr > 0), key + 50021, key)
    r = r + dr
    # compact targets: `clusters` detections expected from all rays that hit the object
    nhits = np.bincount(b, minlength=len(boxes))[b]
    sel_pt = (~ext) & (rng.random(len(b)) < kt[:, _CLUSTERS] / np.maximum(nhits, 1))
    sel = sel_ext | sel_pt
    key = np.where(ext[sel], key[sel], b[sel])
    ray, b, r, kt, cos_inc, elev = ray[sel], b[sel], r[sel], kt[sel], cos_inc[sel], elev[sel]
    loss, foliage = loss[sel], foliage[sel]
    z_fixed = _hash_normal(key, 11)
    fluct = kt[:, _SD] * model.rcs_sd_scale * math.sqrt(1.0 - model.rcs_persist ** 2) * rng.standard_normal(len(b))
    z = model.rcs_persist * z_fixed
    mu = np.where(foliage, FOLIAGE_SIGMA0_DB + 10.0 * np.log10(FOLIAGE_CELL_M2_PER_M * np.maximum(r, 1.0)),
                  kt[:, _MU] + CLUSTER_RCS_DB)
    rcs = mu + kt[:, _SD] * model.rcs_sd_scale * z + fluct
    specular = kt[:, _SPACING] > SPECULAR_SPACING
    rcs = np.where(specular, rcs + 10.0 * np.log10(np.maximum(cos_inc, 0.1)), rcs)  # specular walls
    az = _FAN[ray]
    # radar equation: SNR falls 40 dB per decade of range. The two scans detect independently and report
    # their own clusters: of scene-0916's far-scan clusters within 30 m, 58 % have a near-scan one within 1 m
    # (26 % at 30-70 m, 5 % beyond 100 m, where the near scan ends). The near scan reaches NEAR_SCAN_M; the
    # far scan, +-FAR_SCAN_DEG to 250 m, has FAR_SCAN_GAIN_DB more antenna gain and a narrower elevation beam.
    n = len(b)
    base = rcs - 40.0 * np.log10(np.maximum(r, 1.0) / R_REF) + gain_db - loss
    snr_n = base - elevation_loss_db(elev, np.zeros(n, bool)) - near_pattern_loss_db(az)
    snr_f = base + FAR_SCAN_GAIN_DB - elevation_loss_db(elev, np.ones(n, bool))
    det_n = (r <= NEAR_SCAN_M) & (rng.random(n) < 1.0 / (1.0 + np.exp(-snr_n / model.pd_width_db)))
    det_f = (np.abs(az) <= np.radians(FAR_SCAN_DEG)) & (rng.random(n) < 1.0 / (1.0 + np.exp(-snr_f / model.pd_width_db)))
    i = np.concatenate([np.flatnonzero(det_n), np.flatnonzero(det_f)])
    far = np.r_[np.zeros(int(det_n.sum()), bool), np.ones(int(det_f.sum()), bool)]
    snr = np.r_[snr_n[det_n], snr_f[det_f]]
    # one cluster per resolution cell of each scan, the cell's dominant centre: the strongest without the RCS's
    # per-sweep part, so the same centre wins sweep after sweep; the compensated radial velocity separates movers
    u = dirs_h[sel][i, :2]
    vr = np.einsum("ij,ij->i", vel[b[i]], u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9))
    k = resolve_cells(r[i], az[i], vr, snr - fluct[i], far)
    i, far = i[k], far[k]
    return t, b[i], r[i], rcs[i], snr[k], az[i], key[i], far


def _ghosts(r, rcs, key, rng, model: RadarModel = DEFAULT_RADAR):
    """Returns from behind the first surface, weaker, same bearing: multipath off walls and
    façades, and the road bounce under car bodies that lets the ARS408 see the next object.
    Returns the source detection indices, ranges (m) and RCS (dBsm)."""
    ng = min(int(rng.poisson(GHOSTS_PER_SWEEP * model.ghost_scale)), len(r))
    gi = rng.choice(len(r), size=ng, replace=False) if ng else np.zeros(0, np.int64)
    # the multipath geometry is fixed, so a scattering centre's ghost comes back at the same depth
    g_r = r[gi] + 1.0 + 19.0 * _hash_unit(key[gi], 13) + rng.normal(0.0, 0.3, ng)
    g_rcs = rcs[gi] - 4.0 - 8.0 * _hash_unit(key[gi], 17)
    return gi, g_r, g_rcs


def _clutter(t, sensor_to_global, gain_db, rng, scatter, model: RadarModel = DEFAULT_RADAR):
    """False alarms in front of the first surface and persistent road-surface scatterers:
    ranges (m), azimuths (rad) and RCS (dBsm), sensor frame."""
    nray = len(t)
    # more sensitive channels also raise more false alarms (about x2 per +6 dB)
    nc = int(rng.poisson(CLUTTER_PER_SWEEP * model.clutter_scale * 2.0 ** (gain_db / 6.0)))
    ci = rng.integers(0, nray, nc)
    # false alarms arise near real reflectors (side lobes, multipath), rarely in open near field
    c_r = np.minimum(t[ci], 100.0) * rng.uniform(0.6, 0.98, nc)
    c_rcs = rng.uniform(-12.0, 1.0, nc)
    if scatter is None or not len(scatter):
        return c_r, _FAN[ci], c_rcs
    # scatterers visible (nearer than the first surface on their bearing), in range and in the
    # near field of view, each detected with SCATTER_PD
    loc = (scatter[:, :2] - sensor_to_global[:2, 3]) @ sensor_to_global[:2, :2]
    s_r = np.hypot(loc[:, 0], loc[:, 1])
    s_az = np.arctan2(loc[:, 1], loc[:, 0])
    fan_i = np.clip(np.round((np.degrees(s_az) - RADAR_FAN_DEG[0]) / (RADAR_FAN_DEG[1] - RADAR_FAN_DEG[0])),
                    0, nray - 1).astype(np.int64)
    vis = (np.abs(np.degrees(s_az)) <= RADAR_FAN_DEG[-1]) & (s_r < SCATTER_RANGE) & (s_r > 1.0) & (s_r < t[fan_i])
    vis &= rng.random(len(scatter)) < min(1.0, SCATTER_PD * model.clutter_scale)
    return (np.concatenate([c_r, s_r[vis]]), np.concatenate([_FAN[ci], s_az[vis]]),
            np.concatenate([c_rcs, scatter[vis, 2]]))


def _dyn_prop(rng, n, vr_comp, speed, all_b, kinds, first_dynamic):
    """ARS408 dynamic property per cluster from its true motion and compensated Doppler."""
    dyn = _pick(rng, _DYN_STATIC, n)
    moving = speed > 0.4
    cosang = np.where(moving, vr_comp / np.maximum(speed, 1e-6), 0.0)
    dyn = np.where(moving, np.where(cosang < -0.7, 2, np.where(cosang > 0.7, 0, 6)), dyn)
    # the ARS408 often calls a mover "crossing" when its clusters' Doppler is split (wheels, body)
    dyn = np.where(moving & (dyn == 0) & (rng.random(n) < 0.2), 6, dyn)
    # and, most often, "unknown": 58.6 % of scene-0916's clusters with compensated speed >= 1 m/s
    dyn = np.where(moving & (rng.random(n) < 0.586), 4, dyn)
    stopped = (all_b >= 0) & (kinds[np.maximum(all_b, 0)] == K_CAR) & (speed <= 0.4) & (all_b >= first_dynamic)
    dyn = np.where(stopped, 7, dyn)
    return dyn


def _cluster_states(rng, r, rcs, dyn):
    """ARS408 invalid_state and ambig_state per cluster from its range r (m), reported RCS (dBsm) and dyn_prop.

    As scene-0916's 15,691 keyframe clusters show them (not drawn apart from the geometry, since the
    devkit's default state filter keeps only invalid_state 0 and ambig_state 3): dyn_prop 4 is state 7 and
    ambiguous; of the others a range-dependent share carries one of OTHER_INVALID, and of the rest
    every cluster weaker than low_rcs_threshold(r) is 4, "valid cluster with low RCS", the others 0."""
    n = len(r)
    b = np.clip(np.searchsorted(STATE_RANGE_EDGES, r, side="right") - 1, 0, len(STATE_RANGE_EDGES) - 1)  # r < 0: band 0
    other = rng.random(n) < P_OTHER_INVALID[b]
    inv = np.where(other, _pick(rng, OTHER_INVALID, n), np.where(rcs < low_rcs_threshold(r), 4, 0))
    unamb = rng.random(n) < np.where(other, P_UNAMBIG_OTHER[b], P_UNAMBIG_VALID[b])
    amb = np.where(unamb, 3, _pick(rng, AMBIGUOUS, n))
    unknown = dyn == 4
    return np.where(unknown, 7, inv), np.where(unknown, 0, amb)


def _records(rng, all_r, all_az, all_rcs, all_b, kinds, vel, sensor_to_global, sensor_vel, first_dynamic,
             model: RadarModel = DEFAULT_RADAR):
    """Noisy measurements of the reported clusters as PCD records, sorted by range, and their box ids."""
    R2 = sensor_to_global[:2, :2]
    n = len(all_r)
    # measurement noise: range 0.1-0.4 m, azimuth ~0.5-1 deg
    rn = all_r + rng.normal(0.0, 1.0, n) * (0.1 + 0.0015 * all_r) * model.range_noise_scale
    azn = all_az + rng.normal(0.0, 1.0, n) * np.radians(np.where(all_r > 70.0, 0.4, 0.8)) * model.az_noise_scale
    ux, uy = np.cos(all_az), np.sin(all_az)          # line of sight, sensor frame
    u_g = np.stack([ux, uy], -1) @ R2.T              # line of sight, global frame
    v_t = np.where(all_b[:, None] >= 0, vel[np.maximum(all_b, 0)], 0.0)
    vr_comp = np.einsum("ij,ij->i", v_t, u_g)
    vr_raw = vr_comp - u_g @ sensor_vel
    vr_comp = vr_comp + rng.normal(0.0, 0.08, n)
    vr_raw = vr_raw + rng.normal(0.0, 0.08, n)
    speed = np.hypot(v_t[:, 0], v_t[:, 1])
    dyn = _dyn_prop(rng, n, vr_comp, speed, all_b, kinds, first_dynamic)
    rec = np.zeros(n, PCD_DTYPE)
    rec["x"], rec["y"] = rn * np.cos(azn), rn * np.sin(azn)
    rec["dyn_prop"] = dyn
    rec["rcs"] = np.round(np.clip(all_rcs, -64.0, 63.5) * 2.0) / 2.0
    rec["vx"], rec["vy"] = vr_raw * ux, vr_raw * uy
    rec["vx_comp"], rec["vy_comp"] = vr_comp * ux, vr_comp * uy
    rec["is_quality_valid"] = 1
    rec["invalid_state"], rec["ambig_state"] = _cluster_states(rng, rn, rec["rcs"], dyn)
    base = np.clip(19 + (rn > 40.0) + (rn > 90.0) + (rng.random(n) < 0.2), 19, 22)
    rec["x_rms"] = base
    rec["y_rms"] = np.clip(base + (rng.random(n) < 0.3), 19, 22)
    rec["vx_rms"] = np.clip(16 + (rn > 60.0) + (rng.random(n) < 0.2), 16, 19)
    rec["vy_rms"] = np.clip(16 + (rn > 60.0) + (rng.random(n) < 0.25), 16, 19)
    rec["pdh0"] = rng.choice([1, 3, 6], size=n, p=[0.55, 0.33, 0.12])
    order = np.argsort(np.hypot(rec["x"], rec["y"]), kind="stable")
    rec = rec[order]
    rec["id"] = np.arange(n)
    return rec, all_b[order]


# Which clusters the ARS408 reports when more than RADAR_MAX_POINTS are found: a real cluster list is the near
# scan's clusters by range, then the far scan's by range. In scene-0916's 16 keyframe sweeps at the cap the far
# list is whole (22.3 clusters against 20.5 in sweeps of 100-124), and the near list is neither the strongest
# nor the nearest clusters (RCS p10 -2.9 dBsm, median range 43.0 m, 30 % beyond 60 m, against -2.9 dBsm,
# 41.5 m and 26 % in sweeps of 100-124). So the far scan's clusters are kept and the near scan's are a
# uniform random subset of the rest.
def cap_selection(far, rng, cap: int = RADAR_MAX_POINTS) -> np.ndarray:
    """Sorted indices of the clusters reported out of len(far) > cap candidates: every far-scan one
    (far True; a random `cap` of them should they alone exceed it), then a uniform random subset of the
    others up to `cap` in all (one rng.permutation each of the far and the other candidates)."""
    far = np.asarray(far, bool)
    fi, ni = np.flatnonzero(far), np.flatnonzero(~far)
    fi = fi[rng.permutation(len(fi))[:cap]]
    ni = ni[rng.permutation(len(ni))[:cap - len(fi)]]
    return np.sort(np.concatenate([fi, ni]))


SOURCE_TARGET, SOURCE_GHOST, SOURCE_CLUTTER = 0, 1, 2   # what a reported cluster came from (reported_clusters)


def reported_clusters(boxes, kinds, vel, sensor_to_global, gain_db, rng, scatter=None,
                      model: RadarModel = DEFAULT_RADAR):
    """The clusters one sweep reports, before measurement noise: range (m), azimuth (rad, sensor frame),
    RCS (dBsm), box id (-1 for ghosts and clutter), whether the far scan reported it and its SOURCE_*.
    Arguments as simulate_radar's (gain_db the channel's plus the model's)."""
    t, b, r, rcs, snr, az, key, far = _detections(boxes, kinds, vel, sensor_to_global, gain_db, rng, model)
    gi, g_r, g_rcs = _ghosts(r, rcs, key, rng, model)
    c_r, c_az, c_rcs = _clutter(t, sensor_to_global, gain_db, rng, scatter, model)
    ng, nc = len(gi), len(c_r)
    all_r = np.concatenate([r, g_r, c_r])
    all_az = np.concatenate([az, az[gi], c_az])
    all_rcs = np.concatenate([rcs, g_rcs, c_rcs])
    all_b = np.concatenate([b, -np.ones(ng + nc, np.int64)])
    all_far = np.concatenate([far, np.zeros(ng + nc, bool)])
    src = np.repeat(np.array([SOURCE_TARGET, SOURCE_GHOST, SOURCE_CLUTTER]), [len(r), ng, nc])
    # ghosts and false alarms are peaks of the same range x azimuth map as the targets': one per resolution
    # cell with them, the strongest (a ghost's SNR is its source's less the RCS and range it loses; the targets
    # are one per cell already). A ghost moves as its source; false alarms and scatterers stand still.
    u = np.stack([np.cos(az), np.sin(az)], -1) @ sensor_to_global[:2, :2].T
    vr = np.einsum("ij,ij->i", vel[b], u)
    all_snr = np.concatenate([snr, snr[gi] + g_rcs - rcs[gi] - 40.0 * np.log10(g_r / np.maximum(r[gi], 1.0)),
                              c_rcs - 40.0 * np.log10(np.maximum(c_r, 1.0) / R_REF) + gain_db])
    k = resolve_cells(all_r, all_az, np.concatenate([vr, vr[gi], np.zeros(nc)]), all_snr, all_far)
    all_r, all_az, all_rcs, all_b, all_far, src = (a[k] for a in (all_r, all_az, all_rcs, all_b, all_far, src))
    rep = all_rcs >= RCS_FLOOR                  # the ARS408 reports no cluster weaker than RCS_FLOOR
    rep &= rng.random(len(all_r)) < near_field_share(all_r)
    out = tuple(a[rep] for a in (all_r, all_az, all_rcs, all_b, all_far, src))
    if len(out[0]) > RADAR_MAX_POINTS:
        keep = cap_selection(out[4], rng)
        out = tuple(a[keep] for a in out)
    return out


def simulate_radar(boxes, kinds, vel, sensor_to_global, sensor_vel, gain_db, first_dynamic, rng, scatter=None,
                   model: RadarModel = DEFAULT_RADAR):
    """One radar sweep (ARS408-like cluster list).

    boxes (N, 8) / kinds (N,) / vel (N, 2) global m/s; sensor_to_global 4x4; sensor_vel (2,)
    global m/s of the sensor; boxes from index first_dynamic on are movers (a still one is
    'stopped', dyn_prop 7). Returns the PCD record array (sensor frame: x forward, y left, m;
    velocities m/s in the sensor frame; z = 0) sorted by range, and the box id of each point
    (-1 for clutter and ghosts). scatter: (M, 3) road-surface scatterers, global x, y, rcs.
    model: the scene's RadarModel (its gain_db adds to the channel's gain_db).
    """
    all_r, all_az, all_rcs, all_b, _, _ = reported_clusters(boxes, kinds, vel, sensor_to_global,
                                                            gain_db + model.gain_db, rng, scatter, model)
    return _records(rng, all_r, all_az, all_rcs, all_b, kinds, vel, sensor_to_global, sensor_vel,
                    first_dynamic, model)
