"""The radar window: which sweeps make target sweep t's K-sweep input, and its streaming form.

A window holds the last K sweeps of the target's radar (`window_start`: never across a silence of
more than MAX_SWEEP_GAP_US) and, with input_radars "all", the other radars' sweeps of the same time
span (`window_sweeps`). `scene_windows` makes every window of a scene as build-dataset and occ
predict both do: targets in time order, every radar's sweeps filtered once into its ring buffer
(`SweepBuffer`), warped and rasterised by labelgen.radar_input; `scene_window_arrays` is them as the
per-frame arrays both stores keep. `window_input` is the per-window reference it is tested byte-equal
against. WindowConfig is what a window depends on; its `sweeps` is applied here (`window_scene`).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .grid import DEFAULT_GRID, RADAR_CHANNELS, GridSpec
from .nuscenes_io import DataError, Scene, Sweep, read_radar
from .radar_input import (RadarParams, filtered_block, input_grids, rasterize_window, stream_window_points,
                          target_indices, window_points)


@dataclass(frozen=True)
class WindowConfig:
    """What a K-sweep radar input depends on: frames (the K list; a window spans the largest),
    stride (sweeps between target frames of one radar), input_radars (self | all), sweeps (all |
    keyframes), radar (the cluster filters) and grid (the sensor-frame grid it is rasterised on)."""

    frames: tuple = (20,)
    stride: int = 1
    input_radars: str = "self"
    sweeps: str = "all"
    radar: RadarParams = field(default_factory=RadarParams)
    grid: GridSpec = DEFAULT_GRID

    @property
    def k_max(self) -> int:
        return max(self.frames)


def check_sweep_files(scene: Scene, channels) -> None:
    """DataError naming the first missing file of a non-keyframe sweep (time order, `channels` in order):
    a dataroot with keyframe blobs only keeps every sample_data row but lacks the sweeps/ files."""
    for ch in channels:
        for sw in scene.sweeps.get(ch, []):
            if not sw.is_key_frame and not sw.path.exists():  # a folder there is the reader's error
                raise DataError(f"{sw.path}: sweep file does not exist, though sample_data {sw.token} of scene "
                                f"{scene.name} lists it (keyframe blobs only?); pass --sweeps keyframes",
                                param="sweeps")


def read_radar_scene(scene: Scene) -> dict:
    """Sweep token -> (N, 18) raw clusters of every radar sweep of the scene (lidar is never read)."""
    raw = {}
    for ch in RADAR_CHANNELS:
        for sw in scene.sweeps.get(ch, []):
            try:
                raw[sw.token] = read_radar(sw.path)
            except DataError as e:
                raise DataError(f"scene {scene.name}: {e}") from None
    return raw


# us: a K-window never reaches across a longer silence of its radar. 1.5 s is the span of the largest
# window (K = 20) at the ARS408's 13 Hz cycle (20 x 77 ms); a radar silent that long was off, and its
# older sweeps show a street that has moved on. Three times the 2 Hz keyframe spacing, so keyframe
# windows (gaps <= 0.53 s in scene-0916, <= 0.58 s in the synthetic world) are never cut.
MAX_SWEEP_GAP_US = 1_500_000


def window_start(own: list, t: int, k_max: int) -> int:
    """Index of the oldest sweep of target t's window: k_max sweeps back, but not across a gap between
    consecutive sweeps longer than MAX_SWEEP_GAP_US."""
    lo = max(0, t - k_max + 1)
    for s in range(t, lo, -1):
        if own[s].timestamp - own[s - 1].timestamp > MAX_SWEEP_GAP_US:
            return s
    return lo


def window_sweeps(scene: Scene, ch_idx: int, t: int, cfg: WindowConfig, raw: dict):
    """(age, channel, sweep, points) of target sweep t's window, oldest first."""
    own = scene.sweeps[RADAR_CHANNELS[ch_idx]]
    lo = window_start(own, t, cfg.k_max)
    items = [(t - s, ch_idx, own[s], raw[own[s].token]) for s in range(lo, t + 1)]
    if cfg.input_radars == "all":
        stamps = np.array([own[s].timestamp for s in range(lo, t + 1)])
        # slot a covers (ts[t-a-1], ts[t-a]]; the earliest slot starts one own period earlier (not across a gap)
        gap = lo > 0 and own[lo].timestamp - own[lo - 1].timestamp > MAX_SWEEP_GAP_US
        start = (own[lo - 1].timestamp if lo > 0 and not gap else
                 stamps[0] - (np.diff(stamps).mean() if len(stamps) > 1 else 75_000))
        for other, name in enumerate(RADAR_CHANNELS):
            if other == ch_idx:
                continue
            for sw in scene.sweeps.get(name, []):
                if start < sw.timestamp <= stamps[-1]:
                    age = int((stamps >= sw.timestamp).sum()) - 1
                    items.append((age, other, sw, raw[sw.token]))
        items.sort(key=lambda it: (-it[0], it[2].timestamp, it[1]))
    return items


def window_input(scene: Scene, ch_idx: int, t: int, cfg: WindowConfig, raw: dict):
    """Target sweep t of radar RADAR_CHANNELS[ch_idx] -> (WindowPoints in its sensor frame, {K: binary
    grid}), filtering and warping every sweep of the window again: the per-window reference that
    `scene_windows` (what build-dataset and occ predict run) is tested byte-equal against.

    raw: sweep token -> (N, 18) clusters of every radar sweep the window may take (`read_radar_scene`).
    """
    wp = window_points(window_sweeps(scene, ch_idx, t, cfg, raw), scene.sweeps[RADAR_CHANNELS[ch_idx]][t], cfg.radar)
    return wp, input_grids(wp, list(cfg.frames), cfg.grid)


def window_scene(scene: Scene, cfg: WindowConfig) -> Scene:
    """The scene as its windows read it: keyframe sample_data only when cfg.sweeps is 'keyframes'
    (a dataroot without sweeps/, the real scene's 2 Hz regime), else every sweep."""
    return scene.keyframes_only() if cfg.sweeps == "keyframes" else scene


def scene_targets(scene: Scene, cfg: WindowConfig) -> list[tuple[int, int]]:
    """(channel index, target sweep index in window_scene's sweeps) of every window scene_windows makes,
    in its order; from the scene's index alone (no file read), so a writer knows each scene's frame count
    before it predicts."""
    return _targets(window_scene(scene, cfg), cfg)


def _targets(scene: Scene, cfg: WindowConfig) -> list[tuple[int, int]]:
    """scene_targets of a scene window_scene already gave."""
    return [(ch_idx, t) for ch_idx, name in enumerate(RADAR_CHANNELS)
            for t in target_indices(len(scene.sweeps.get(name, [])), cfg.k_max, cfg.stride)]


def scene_windows(scene: Scene, cfg: WindowConfig, raw: dict, buffer: SweepBuffer | None = None):
    """Every target sweep of every radar (windows every cfg.stride sweeps) -> (channel index, target
    index, WindowPoints, {K: grid}), channel by channel: the network input as build-dataset and
    occ predict both make it, byte-equal to `window_input`, from the streaming window.

    Targets are processed in time order (every radar's sweeps arrive as on the vehicle, so each
    sweep is filtered once into its radar's ring buffer), then returned in channel order; the
    target index is into window_scene's sweeps (keyframes only under cfg.sweeps 'keyframes').
    raw: sweep token -> (N, 18) clusters (`read_radar_scene`). buffer: a SweepBuffer to reuse/inspect.
    """
    scene = window_scene(scene, cfg)
    targets = _targets(scene, cfg)
    stamp = [scene.sweeps[RADAR_CHANNELS[ch]][t].timestamp for ch, t in targets]
    order = sorted(range(len(targets)), key=lambda i: (stamp[i], targets[i][0]))
    # which sweeps each window takes (indices and raw arrays, nothing copied), then the stream over them
    windows = {i: window_sweeps(scene, *targets[i], cfg, raw) for i in order}
    # 'all' windows hold ~K sweeps of each other radar besides the own K: twice K covers rate differences
    buffer = buffer or SweepBuffer(cfg.radar, 2 * cfg.k_max + 2)
    ks = list(cfg.frames)
    out = [None] * len(targets)
    for i in order:
        ch_idx, t = targets[i]
        items = [(age, ch, buffer.get(ch, sw, pts)) for age, ch, sw, pts in windows[i]]
        wp = stream_window_points(items, scene.sweeps[RADAR_CHANNELS[ch_idx]][t])
        out[i] = (ch_idx, t, wp, rasterize_window(wp, ks, cfg.grid))
    return out


def scene_window_arrays(scene: Scene, cfg: WindowConfig, point_fields: dict) -> dict:
    """Every window of a scene (scene_windows, in its order) as per-frame arrays, from its radar files
    alone: inputs {K: (n, H, W) uint8}, channel (n,) uint8, token (n, 32) uint8, timestamp (n,) int64 us,
    pose (n, 4, 4) float64 (target sensor -> global), offsets (n + 1,) int64 into the points, and
    pt_<field> of each WindowPoints field of point_fields ({field: (dtype, width or None)})."""
    from .store import token_bytes  # the store's token encoding; zarr is imported only by what writes a store
    scene = window_scene(scene, cfg)
    channel, tokens, stamps, poses, offsets = [], [], [], [], [0]
    inputs = {k: [] for k in cfg.frames}
    pts = {f: [] for f in point_fields}
    for ch_idx, t, wp, grids in scene_windows(scene, cfg, read_radar_scene(scene)):
        target = scene.sweeps[RADAR_CHANNELS[ch_idx]][t]
        for k, g in grids.items():
            inputs[k].append(g)
        channel.append(ch_idx)
        tokens.append(target.token)
        stamps.append(target.timestamp)
        poses.append(target.sensor_to_global)
        for f in point_fields:
            pts[f].append(getattr(wp, f))
        offsets.append(offsets[-1] + wp.xy.shape[0])
    n = len(channel)
    H, W = cfg.grid.shape
    out = {"inputs": {k: np.array(inputs[k], np.uint8).reshape(n, H, W) for k in cfg.frames},
           "channel": np.array(channel, np.uint8), "token": token_bytes(tokens),
           "timestamp": np.array(stamps, np.int64), "pose": np.array(poses, np.float64).reshape(n, 4, 4),
           "offsets": np.array(offsets, np.int64)}
    for f, (dt, width) in point_fields.items():
        shape = (0,) if width is None else (0, width)
        out[f"pt_{f}"] = np.concatenate(pts[f]).astype(dt) if pts[f] else np.zeros(shape, dt)
    return out


# ---------------------------------------------------------------- streaming window

@dataclass(frozen=True)
class FilteredSweep:
    """One sweep's clusters that pass `keep_mask`, as the warp reads them (made once per sweep)."""

    sweep: Sweep
    sensor_to_global: np.ndarray  # (4, 4) float64
    block: np.ndarray             # (n, 7) float64, source sensor frame: x y z (m), vx vy 0 (m/s, compensated), rcs (dBsm)


def filter_sweep(sweep: Sweep, points: np.ndarray, params: RadarParams) -> FilteredSweep:
    """Raw (N, 18) clusters of `sweep` -> FilteredSweep (radar_input.filtered_block, made once per sweep)."""
    return FilteredSweep(sweep, sweep.sensor_to_global, filtered_block(points, params))


class SweepBuffer:
    """Per radar channel a ring buffer of its last `capacity` filtered sweeps, keyed by sweep token.

    `get` filters a sweep on its first request and keeps it until `capacity` newer sweeps of the same
    channel arrived; a request for an evicted sweep filters it again (same bytes), so the capacity
    only sets the speed. `n_filtered` counts the sweeps filtered.
    """

    def __init__(self, params: RadarParams, capacity: int):
        self.params = params
        self.capacity = max(1, int(capacity))
        self.rings: dict[int, OrderedDict] = {}
        self.n_filtered = 0

    def get(self, ch: int, sweep: Sweep, points: np.ndarray) -> FilteredSweep:
        ring = self.rings.setdefault(ch, OrderedDict())
        f = ring.get(sweep.token)
        if f is None:
            f = filter_sweep(sweep, points, self.params)
            self.n_filtered += 1
            ring[sweep.token] = f
            while len(ring) > self.capacity:
                ring.popitem(last=False)
        return f
