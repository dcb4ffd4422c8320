"""Lidar ground truth in radar target frames (Sless et al. 2019, "Labeling procedure").

Per scene, once: every lidar sweep is brought into its ego frame, the ground and the ego's own
body are removed by a height band and a box, points inside moving-object boxes are dropped,
and the rest is binned into a fine global raster that counts, per 0.1 m cell, how many
*distinct sweeps* hit it. All returns (ground included) also feed a concave hull of lidar
coverage. Per target frame: the raster is summed into the radar grid (4 x 4 samples a cell), thresholded, cleaned by
dilation / hole filling / erosion, ray traced from the radar, and masked by the radar's field
of view and the hull. Points never leave numba kernels one frame at a time, so the cost per
target frame is independent of how many lidar points the scene has.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numba as nb
import numpy as np
import shapely

from .grid import DEFAULT_GRID, FREE, IGNORE, OCCUPIED, UNOBSERVED, GridSpec
from .geometry import invert_transform, yaw_of_quat
from .nuscenes_io import DataError, Scene, read_lidar
from .raytrace import raytrace


@dataclass(frozen=True)
class LabelParams:
    """Parameters of the labelling procedure. Heights in the ego frame (m, z=0 is the ground)."""

    # 0.3 m clears road-surface returns and lidar range noise on a flat road; 2.5 m keeps
    # everything a radar at ~0.5 m height can hit (cars, walls) but drops overhanging foliage/signs.
    z_min: float = 0.3
    z_max: float = 2.5
    # The ego's own body (ego frame, nuScenes origin = rear axle): returns off it are not the world.
    ego_box: tuple = (-1.5, 4.2, -1.1, 1.1)
    remove_moving: bool = True      # drop points inside boxes of moving annotated objects
    moving_margin: float = 0.3      # m added to each side of a moving box
    moving_min_displacement: float = 1.0  # m between first and last keyframe => moving
    fine_res: float = 0.1           # m, global hit raster
    samples_per_cell: int = 4       # per axis: the raster is sampled 4x4 times per grid cell
    # A cell's count is the sum of the fine raster's distinct-sweep counts at its 4 x 4 sample points
    # (sweep x 0.1 m cell hits, up to 16 per sweep); it is an obstacle if the count is
    # >= max(min_hits, rel_hits * sweeps in range): a static obstacle is hit by a share of every
    # sweep that sees it, a passing car by a few.
    min_hits: int = 6
    rel_hits: float = 0.3
    seen_range: float = 60.0        # m, a sweep "sees" a cell within this distance of its sensor
    seen_block: int = 4             # cells; sweeps-in-range evaluated per 1.6 m block
    # Nothing static can sit within this distance (m) of a radar on a driving car; a noise hit there
    # would otherwise block every ray of the frame.
    radar_clearance: float = 1.0
    dilate: int = 3                 # kernel sizes in cells (odd)
    erode: int = 3
    fov_near_deg: float = 60.0      # ARS408: near scan +-60 deg up to 70 m, far scan +-9 deg to 250 m
    fov_near_range: float = 70.0
    fov_far_deg: float = 9.0
    fov_far_range: float = 250.0
    hull_voxel: float = 1.0         # m, decimation of lidar returns for the hull
    # Coverage for the hull from every 4th return (rotating with the sweep): hundreds of
    # overlapping sweeps fill the same 1 m voxels, so this loses almost nothing and saves time.
    cover_stride: int = 4
    hull_ratio: float = 0.1         # shapely concave_hull ratio: 0.02 cuts holes into covered road, 0.1 follows the coverage edge
    hull_max_points: int = 40000

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ego_box"] = list(self.ego_box)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LabelParams":
        d = dict(d)
        if "ego_box" in d:
            d["ego_box"] = tuple(d["ego_box"])
        return cls(**d)


# ---------------------------------------------------------------- per-scene aggregation

@nb.njit(cache=True)
def _bin_sweep(pts, sensor_to_ego, ego_to_global, z_min, z_max, ego_box, boxes, x0, y0, fres, hits, last,
               sweep_id, cover_stride, cover_x, cover_y, cover_n, hull_voxel, cover_seen):
    """Bin one lidar sweep (sensor frame, (N, >=3)) into the global distinct-sweep hit raster.

    boxes: (B, 6) moving boxes, global: cx, cy, cos(yaw), sin(yaw), half-length, half-width (m).
    Coverage (all returns, ground included) is taken from every cover_stride-th point, the
    subset rotating with the sweep, and appended as unique hull_voxel cells (global centres).
    """
    H, W = hits.shape
    cw, ch = cover_seen.shape
    inv_f, inv_v = 1.0 / fres, 1.0 / hull_voxel
    m = ego_to_global @ sensor_to_ego  # sensor -> global in one step
    phase = sweep_id % cover_stride
    for n in range(pts.shape[0]):
        px, py, pz = pts[n, 0], pts[n, 1], pts[n, 2]
        ez = sensor_to_ego[2, 0] * px + sensor_to_ego[2, 1] * py + sensor_to_ego[2, 2] * pz + sensor_to_ego[2, 3]
        in_band = z_min <= ez <= z_max
        cover = (n % cover_stride) == phase
        if not (in_band or cover):
            continue
        ex = sensor_to_ego[0, 0] * px + sensor_to_ego[0, 1] * py + sensor_to_ego[0, 2] * pz + sensor_to_ego[0, 3]
        ey = sensor_to_ego[1, 0] * px + sensor_to_ego[1, 1] * py + sensor_to_ego[1, 2] * pz + sensor_to_ego[1, 3]
        if ego_box[0] <= ex <= ego_box[1] and ego_box[2] <= ey <= ego_box[3]:
            continue
        gx = m[0, 0] * px + m[0, 1] * py + m[0, 2] * pz + m[0, 3]
        gy = m[1, 0] * px + m[1, 1] * py + m[1, 2] * pz + m[1, 3]
        if cover:
            vi = int(math.floor((gx - x0) * inv_v))
            vj = int(math.floor((gy - y0) * inv_v))
            if 0 <= vi < cw and 0 <= vj < ch and cover_seen[vi, vj] == 0:
                cover_seen[vi, vj] = 1
                k = cover_n[0]
                cover_x[k] = x0 + (vi + 0.5) * hull_voxel
                cover_y[k] = y0 + (vj + 0.5) * hull_voxel
                cover_n[0] = k + 1
        if not in_band:
            continue
        inside = False
        for b in range(boxes.shape[0]):
            dx, dy = gx - boxes[b, 0], gy - boxes[b, 1]
            u = boxes[b, 2] * dx + boxes[b, 3] * dy
            v = -boxes[b, 3] * dx + boxes[b, 2] * dy
            if abs(u) <= boxes[b, 4] and abs(v) <= boxes[b, 5]:
                inside = True
                break
        if inside:
            continue
        i = int(math.floor((gx - x0) * inv_f))
        j = int(math.floor((gy - y0) * inv_f))
        if 0 <= i < H and 0 <= j < W and last[i, j] != sweep_id:
            last[i, j] = sweep_id
            hits[i, j] += 1


STATIC_ATTRIBUTES = ("parked", "stopped", "standing", "sitting_lying_down", "without_rider")


def moving_instances(scene: Scene, min_displacement: float) -> set:
    """Instances with a `*.moving` attribute, or unattributed ones whose box gets >= min_displacement m
    (horizontal, global frame) from where it was first annotated, at any keyframe (one that drives off and
    comes back moved too).

    Annotated-static instances (parked, stopped, ...) are kept even if their boxes drift: real
    annotations of parked cars wander by up to ~1 m between keyframes.
    """
    first, farthest, moving, static = {}, {}, set(), set()
    for b in scene.boxes:
        if any(a.endswith(".moving") for a in b.attributes):
            moving.add(b.instance)
        if any(a.split(".")[-1] in STATIC_ATTRIBUTES for a in b.attributes):
            static.add(b.instance)
        c0 = first.setdefault(b.instance, b.center)
        farthest[b.instance] = max(farthest.get(b.instance, 0.0), float(np.linalg.norm(b.center[:2] - c0[:2])))
    for inst in first:
        if inst not in static and farthest[inst] >= min_displacement:
            moving.add(inst)
    return moving


class MovingTracks:
    """Keyframe boxes of moving instances, arranged once per scene for interpolation at any time."""

    def __init__(self, scene: Scene, moving: set, margin: float):
        self.margin = margin
        seqs: dict = {}
        for b in scene.boxes:
            if b.instance in moving:
                seqs.setdefault(b.instance, []).append(b)
        self.tracks = []
        for seq in seqs.values():
            ts = np.array([b.timestamp for b in seq], np.int64)
            c = np.array([b.center[:2] for b in seq])
            yaw = np.unwrap(np.array([yaw_of_quat(b.rotation) for b in seq]))  # no jump across +-pi
            size = np.array([b.size[:2] for b in seq])
            self.tracks.append((ts, c, yaw, size))

    def at(self, t: int) -> np.ndarray:
        """(B, 6) global boxes at time t (µs): cx, cy, cos, sin, half-length, half-width (m).

        Linear between keyframes; within half a keyframe interval (0.25 s) outside an instance's
        track the nearest box is used, since nuScenes keyframes bound it.
        """
        out = []
        for ts, c, yaw, size in self.tracks:
            if t < ts[0] - 250_000 or t > ts[-1] + 250_000:
                continue
            k = int(np.searchsorted(ts, t))
            if k == 0 or k == len(ts):
                j = 0 if k == 0 else len(ts) - 1
                cc, yy, ss = c[j], yaw[j], size[j]
            else:
                a = (t - ts[k - 1]) / max(1, ts[k] - ts[k - 1])
                cc = (1 - a) * c[k - 1] + a * c[k]
                yy = (1 - a) * yaw[k - 1] + a * yaw[k]
                ss = (1 - a) * size[k - 1] + a * size[k]
            # nuScenes size is (width, length, height)
            out.append((cc[0], cc[1], math.cos(yy), math.sin(yy), ss[1] / 2 + self.margin, ss[0] / 2 + self.margin))
        return np.array(out, dtype=np.float64).reshape(-1, 6)


def moving_boxes_at(scene: Scene, moving: set, t: int, margin: float) -> np.ndarray:
    """(B, 6) boxes of moving instances at time t (µs); see MovingTracks.at."""
    return MovingTracks(scene, moving, margin).at(t)


@dataclass
class SceneLidar:
    """A scene's aggregated static lidar, global frame: distinct-sweep hit raster + coverage hull."""

    hits: np.ndarray          # (H, W) uint16, fine raster over the scene
    x0: float                 # global x, y of the raster corner (m)
    y0: float
    fine_res: float
    sensor_xy: np.ndarray     # (S, 2) global xy of the lidar at each sweep
    hull: object              # shapely Polygon (global frame) or None when coverage is empty
    n_sweeps: int
    n_points: int


MAX_RASTER_CELLS = 4e8  # 0.1 m cells: a 2 x 2 km scene; a 20 s nuScenes scene spans a few hundred metres


def aggregate_scene(scene: Scene, params: LabelParams = LabelParams(), lidar_channel: str = "LIDAR_TOP",
                    max_range: float = 120.0) -> SceneLidar:
    """Read every lidar sweep of the scene once and build the static hit raster and coverage hull."""
    sweeps = scene.sweeps.get(lidar_channel, [])
    if not sweeps:
        raise DataError(f"scene {scene.name}: no {lidar_channel} sweeps")
    ego_xy = np.array([s.ego_to_global[:2, 3] for s in sweeps])
    pad = max_range + 5.0
    x0, y0 = ego_xy[:, 0].min() - pad, ego_xy[:, 1].min() - pad
    fres = params.fine_res
    H = int(math.ceil((ego_xy[:, 0].max() + pad - x0) / fres))
    W = int(math.ceil((ego_xy[:, 1].max() + pad - y0) / fres))
    if H * W > MAX_RASTER_CELLS:  # an ego pose kilometres off: refuse rather than allocate gigabytes
        raise DataError(f"scene {scene.name}: the {lidar_channel} ego poses span {H * fres:.0f} x {W * fres:.0f} m, "
                        f"expected a scene of at most a few km (an ego_pose translation is wrong?)")
    hits = np.zeros((H, W), np.uint16)
    last = np.full((H, W), -1, np.int32)
    cw = int(math.ceil(H * fres / params.hull_voxel)) + 1
    ch = int(math.ceil(W * fres / params.hull_voxel)) + 1
    cover_seen = np.zeros((cw, ch), np.uint8)
    cover_x = np.empty(cw * ch, np.float64)
    cover_y = np.empty(cw * ch, np.float64)
    cover_n = np.zeros(1, np.int64)
    moving = moving_instances(scene, params.moving_min_displacement) if params.remove_moving else set()
    tracks = MovingTracks(scene, moving, params.moving_margin) if moving else None
    ego_box = np.array(params.ego_box, np.float64)
    n_points = 0
    sensor_xy = np.empty((len(sweeps), 2))
    for k, sw in enumerate(sweeps):
        try:
            pts = read_lidar(sw.path)
        except DataError as e:
            raise DataError(f"scene {scene.name}: {e}") from None
        n_points += pts.shape[0]
        boxes = tracks.at(sw.timestamp) if tracks else np.zeros((0, 6))
        _bin_sweep(pts, sw.sensor_to_ego, sw.ego_to_global, params.z_min, params.z_max, ego_box, boxes,
                   x0, y0, fres, hits, last, k, params.cover_stride, cover_x, cover_y, cover_n,
                   params.hull_voxel, cover_seen)
        sensor_xy[k] = sw.sensor_to_global[:2, 3]
    hull = coverage_hull(np.stack([cover_x[:cover_n[0]], cover_y[:cover_n[0]]], 1), params)
    return SceneLidar(hits, x0, y0, fres, sensor_xy, hull, len(sweeps), n_points)


def coverage_hull(xy: np.ndarray, params: LabelParams):
    """Concave hull (global frame) of decimated lidar returns; None if there are too few."""
    if xy.shape[0] < 4:
        return None
    if xy.shape[0] > params.hull_max_points:
        # deterministic thinning keeps the hull cost bounded on long scenes
        xy = xy[:: int(math.ceil(xy.shape[0] / params.hull_max_points))]
    hull = shapely.concave_hull(shapely.multipoints(xy), ratio=params.hull_ratio)
    if hull.geom_type != "Polygon":
        hull = hull.convex_hull if hull.geom_type != "Polygon" else hull
    return hull if hull.geom_type == "Polygon" and hull.area > 0 else None


# ---------------------------------------------------------------- per target frame

@nb.njit(cache=True)
def _sample_counts(hits, x0, y0, fres, sensor_to_global, gx_min, gy_min, res, rows, cols, s,
                   sensor_xy, seen_range, block):
    """Per grid cell: sum of fine-raster hits at s x s sample points, and the number of lidar
    sweeps whose sensor was within seen_range (m) of it, evaluated once per block x block cells
    (the count changes on the scale of metres, not cells)."""
    H, W = hits.shape
    counts = np.zeros((rows, cols), np.int32)
    seen = np.zeros((rows, cols), np.int32)
    inv_f = 1.0 / fres
    r2 = seen_range * seen_range
    m00, m01, m03 = sensor_to_global[0, 0], sensor_to_global[0, 1], sensor_to_global[0, 3]
    m10, m11, m13 = sensor_to_global[1, 0], sensor_to_global[1, 1], sensor_to_global[1, 3]
    for i in range(rows):
        for a in range(s):
            x = gx_min + (i + (a + 0.5) / s) * res
            bx, by = m00 * x + m03, m10 * x + m13
            for j in range(cols):
                acc = 0
                for b in range(s):
                    y = gy_min + (j + (b + 0.5) / s) * res
                    fi = int(math.floor((bx + m01 * y - x0) * inv_f))
                    fj = int(math.floor((by + m11 * y - y0) * inv_f))
                    if 0 <= fi < H and 0 <= fj < W:
                        acc += hits[fi, fj]
                counts[i, j] += acc
    for bi in range(0, rows, block):
        for bj in range(0, cols, block):
            cx = gx_min + (min(bi + block, rows) + bi) * 0.5 * res
            cy = gy_min + (min(bj + block, cols) + bj) * 0.5 * res
            gx = m00 * cx + m01 * cy + m03
            gy = m10 * cx + m11 * cy + m13
            n = 0
            for k in range(sensor_xy.shape[0]):
                dx, dy = gx - sensor_xy[k, 0], gy - sensor_xy[k, 1]
                if dx * dx + dy * dy <= r2:
                    n += 1
            for i in range(bi, min(bi + block, rows)):
                for j in range(bj, min(bj + block, cols)):
                    seen[i, j] = n
    return counts, seen


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Binary (uint8 0/1) mask with background regions not connected to the border filled."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    flood = padded.copy()
    ff_mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff_mask, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return (mask.astype(bool) | holes).astype(np.uint8)


def clean_obstacles(obstacles: np.ndarray, params: LabelParams) -> np.ndarray:
    """Dilation, hole filling, erosion (paper order) of a binary obstacle grid."""
    out = obstacles.astype(np.uint8)
    if params.dilate > 1:
        out = cv2.dilate(out, np.ones((params.dilate, params.dilate), np.uint8))
    out = fill_holes(out)
    if params.erode > 1:
        # border value 0 would erode obstacles touching the grid edge; replicate keeps them
        out = cv2.erode(out, np.ones((params.erode, params.erode), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return out


def fov_mask(grid: GridSpec, params: LabelParams) -> np.ndarray:
    """True where the radar sees a cell centre: near sector or far sector (sensor frame)."""
    x, y = grid.cell_centers()
    rng = np.hypot(x, y)
    az = np.degrees(np.abs(np.arctan2(y, x)))
    near = (az <= params.fov_near_deg) & (rng <= params.fov_near_range)
    far = (az <= params.fov_far_deg) & (rng <= params.fov_far_range)
    return near | far


def rasterize_polygon(poly, global_to_sensor: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Cells (bool) a global-frame polygon covers, seen in a sensor frame: cv2.fillPoly's, so every cell
    whose centre lies inside and the cells its edge passes through (centres up to about half a cell
    outside: a generous edge, for a hull drawn on 1 m voxels)."""
    out = np.zeros(grid.shape, np.uint8)
    if poly is None:
        return out.astype(bool)
    rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
    shift = 4
    pts_list = []
    for ring in rings:
        xy = ring[:, :2] @ global_to_sensor[:2, :2].T + global_to_sensor[:2, 3]
        r, c = grid.to_fractional(xy)
        r, c = r - 0.5, c - 0.5  # cv2 pixel centres are integer coordinates
        pts_list.append(np.round(np.stack([c, r], 1) * (1 << shift)).astype(np.int32))
    # even-odd fill of exterior + holes; clip far-away coordinates so int32 fixed point cannot overflow
    pts_list = [np.clip(p, -(1 << 26), 1 << 26) for p in pts_list]
    cv2.fillPoly(out, pts_list, 1, lineType=cv2.LINE_8, shift=shift)
    return out.astype(bool)


def label_frame(agg: SceneLidar, sensor_to_global: np.ndarray, params: LabelParams = LabelParams(),
                grid: GridSpec = DEFAULT_GRID, fov: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth grid (rows, cols) uint8 in the target radar frame (sensor_to_global, 4x4)."""
    counts, seen = _sample_counts(agg.hits, agg.x0, agg.y0, agg.fine_res, sensor_to_global,
                                  grid.x_min, grid.y_min, grid.res, grid.rows, grid.cols,
                                  params.samples_per_cell, agg.sensor_xy, params.seen_range, params.seen_block)
    thresh = np.maximum(params.min_hits, params.rel_hits * seen)
    obstacles = clean_obstacles(counts >= thresh, params)
    x, y = grid.cell_centers()
    obstacles[np.hypot(x, y) < params.radar_clearance] = 0
    labels = raytrace(obstacles, grid.origin_cell())
    if fov is None:
        fov = fov_mask(grid, params)
    hull = rasterize_polygon(agg.hull, invert_transform(sensor_to_global), grid)
    labels[~fov | ~hull] = IGNORE
    return labels


__all__ = ["LabelParams", "SceneLidar", "aggregate_scene", "label_frame", "clean_obstacles", "fill_holes",
           "fov_mask", "rasterize_polygon", "moving_instances", "moving_boxes_at", "MovingTracks", "coverage_hull",
           "FREE", "OCCUPIED", "UNOBSERVED", "IGNORE"]
