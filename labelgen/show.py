"""Pictures of grids for people: paper colours (grid.LABEL_COLORS), x (forward) up, y (left) to the left."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .common.atomic import refuse_existing, write_bytes
from .common.errors import ConfigError, DataError, check_int
from .common.colors import PAPER_GRAY
from .grid import DEFAULT_GRID, RADAR_CHANNELS, GridSpec


def label_image(labels: np.ndarray, scale: int = 3) -> np.ndarray:
    """(rows, cols) label codes -> BGR image, forward up, left on the left."""
    g = PAPER_GRAY[labels][::-1, ::-1]
    img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    return cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def overlay_points(img: np.ndarray, xy: np.ndarray, grid: GridSpec, scale: int = 3, color=(40, 40, 255)) -> np.ndarray:
    """Draw points (M, 2), sensor frame metres, onto a label_image of the same grid."""
    out = img.copy()
    rf, cf = grid.to_fractional(np.asarray(xy, np.float64).reshape(-1, 2))
    for r, c in zip(rf, cf):
        if 0 <= r < grid.rows and 0 <= c < grid.cols:
            px = int((grid.cols - c) * scale)
            py = int((grid.rows - r) * scale)
            cv2.circle(out, (px, py), max(1, scale // 2), color, -1)
    return out


def caption(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((18, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (2, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def hstack_panels(panels: list[np.ndarray], gap: int = 6) -> np.ndarray:
    h = max(p.shape[0] for p in panels)
    cols = []
    for p in panels:
        if p.shape[0] < h:
            p = np.vstack([p, np.full((h - p.shape[0], p.shape[1], 3), 255, np.uint8)])
        cols += [p, np.full((h, gap, 3), 255, np.uint8)]
    return np.hstack(cols[:-1])


def write_png(path: Path, img: np.ndarray) -> Path:
    """Atomic PNG write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise DataError(f"{path}: could not encode the PNG")
    return write_bytes(path, png.tobytes())


def render_scene_labels(dataroot, version, scene, out, n_frames: int = 4, frames: int = 20,
                        grid: GridSpec = DEFAULT_GRID, overwrite: bool = False) -> Path:
    """Ground truth of a few target frames per radar of one scene, radar points of the last `frames` (K) sweeps in red.
    An existing `out` is replaced only with `overwrite`."""
    check_int("n_frames", n_frames)
    check_int("frames", frames)
    refuse_existing(out, overwrite)
    if not Path(out).is_dir() and Path(out).suffix.lower() != ".png":  # it is a PNG whatever its name says (a folder: the writer's line)
        raise ConfigError(f"out {out}: expected a .png file", param="out", value=str(out))
    from .build import BuildConfig
    from .window import read_radar_scene, window_sweeps
    from .lidar_gt import LabelParams, aggregate_scene, label_frame
    from .nuscenes_io import DataError, NuScenesIndex
    from .radar_input import window_points

    index = NuScenesIndex(dataroot, version)
    name = scene or index.scene_names[0]
    scene = index.scene(name)
    # the distinct target frames a radar has (from its K-th sweep on); more panels would repeat them, and
    # --n-frames 100000 took every byte of memory before any was drawn
    distinct = [max(len(v) - (frames - 1), 1) for ch in RADAR_CHANNELS if (v := scene.sweeps.get(ch))]
    if distinct and n_frames > min(distinct):
        raise ConfigError(f"n_frames {n_frames}: expected at most {min(distinct)}, the target frames of a radar "
                          f"of scene {name} at frames {frames}", param="n_frames", value=n_frames)
    agg = aggregate_scene(scene, LabelParams())
    raw = read_radar_scene(scene)
    cfg = BuildConfig(frames=(frames,))
    rows = []
    for ch_idx, ch in enumerate(RADAR_CHANNELS):
        own = scene.sweeps.get(ch, [])
        if not own:
            continue
        picks = np.linspace(min(frames - 1, len(own) - 1), len(own) - 1, n_frames).astype(int)
        panels = []
        for t in picks:
            lab = label_frame(agg, own[t].sensor_to_global, cfg.labels, grid)
            wp = window_points(window_sweeps(scene, ch_idx, int(t), cfg, raw), own[t], cfg.radar)
            panels.append(caption(overlay_points(label_image(lab), wp.xy, grid), f"{ch} #{t}"))
        rows.append(hstack_panels(panels))
    if not rows:
        raise DataError(f"scene {name}: no radar sweeps to show")
    width = max(r.shape[1] for r in rows)
    rows = [np.hstack([r, np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)]) for r in rows]
    sep = np.full((8, width, 3), 255, np.uint8)
    img = np.vstack([x for r in rows for x in (r, sep)][:-1])
    return write_png(Path(out), img)
