"""`occ render`: a video of one scene of a prediction store, in the report's colours, side by side:

  left    the radar clusters of the latest sweep of each radar (ego frame, x up, 1 px = `px_m` m),
          coloured by radar, on black;
  middle  the net's grid of each of the five radars (argmax class: occupied white, free black,
          unobserved light gray; x (range) up, y (left) to the left, as the report's panels);
  right   the global map fused so far from the net's grids (occnet.deploy.mapping), the ego as a red dot.

One video frame per RADAR_FRONT target frame (every `every`-th). The suffix of `out` picks the format:
.mp4 (H.264 through imageio's ffmpeg plugin; imageio-ffmpeg ships its own binary) or .gif.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from labelgen.common.atomic import temp_path
from labelgen.grid import RADAR_CHANNELS, GridSpec
from labelgen.common.colors import class_rgb
from labelgen.store import read_array

RADAR_RGB = ((255, 80, 80), (80, 200, 80), (80, 140, 255), (240, 200, 60), (200, 90, 230))  # one per channel
VIDEO_FORMATS = {".mp4": "mp4", ".gif": "gif"}  # the suffix of --out picks the container


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    import cv2
    w = max(1, int(round(img.shape[1] * h / img.shape[0])))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 60, 60), 1, cv2.LINE_AA)
    return img


def cluster_panel(xy_ego: np.ndarray, radar: np.ndarray, size: int, half_m: float) -> np.ndarray:
    """Points (M, 2) in the ego frame (m) -> (size, size, 3) image, x up, y left, ego in the centre."""
    img = np.zeros((size, size, 3), np.uint8)
    px = size / (2 * half_m)
    r = (size / 2 - xy_ego[:, 0] * px).astype(np.int64)
    c = (size / 2 - xy_ego[:, 1] * px).astype(np.int64)
    ok = (r >= 1) & (r < size - 1) & (c >= 1) & (c < size - 1)
    for dr in (-1, 0, 1):  # 3x3 dots: a cluster is a point, too small at this scale
        for dc in (-1, 0, 1):
            img[r[ok] + dr, c[ok] + dc] = np.array(RADAR_RGB, np.uint8)[radar[ok] % 5]
    img[size // 2 - 2:size // 2 + 3, size // 2 - 2:size // 2 + 3] = (255, 60, 60)
    return img


def render_scene(pred, scene: str, out, every: int = 1, fps: float | None = None, height: int = 432,
                 half_m: float = 60.0, max_frames: int | None = None, overwrite: bool = False,
                 progress=None) -> dict:
    """Write the video of `scene` of the prediction store `pred` to `out`: H.264 for a .mp4 (the encoder of
    imageio-ffmpeg), an animated GIF for a .gif; the suffix says which, and nothing else is written."""
    from labelgen.common.errors import ConfigError, StoreError, check_int
    from occnet.deploy.fusion import Mapper, MapParams, map_grid, time_order
    from occnet.deploy.pred_store import open_pred, scene_slices
    from labelgen.geometry import invert_transform
    out = Path(out)
    if out.suffix.lower() not in VIDEO_FORMATS:
        raise ConfigError(f"out {out}: expected a .mp4 or .gif file", param="out", value=str(out))
    if out.suffix.lower() == ".mp4" and not _has_encoder():
        raise ConfigError(f"out {out}: no H.264 encoder here (pip install imageio-ffmpeg, the [deploy] extra); "
                          f"or write a .gif", param="out", value=str(out))
    if out.exists() and not overwrite:
        raise StoreError(f"{out}: already exists; pass --overwrite to replace it")
    if every < 1:
        raise ConfigError(f"every {every}: expected a positive number of frames", param="every", value=every)
    if max_frames is not None:
        check_int("max_frames", max_frames)
    g = open_pred(pred)
    slices = scene_slices(g)
    if scene is None:
        scene = next(iter(slices))
    if scene not in slices:
        raise ConfigError(f"scene {scene!r}: not in {pred} (it has {', '.join(list(slices)[:5])})", param="scene", value=scene)
    out.parent.mkdir(parents=True, exist_ok=True)  # an unusable --out fails now, not after the rendering
    rows = slices[scene]
    grid = GridSpec.from_dict(g.attrs["grid"])
    cls = read_array(g, "probs", rows).argmax(1).astype(np.uint8)
    poses, ts, ch = (read_array(g, f"frames/{f}", rows) for f in ("pose", "timestamp", "channel"))
    off = read_array(g, "points/offsets", slice(rows.start, rows.stop + 1))
    a0 = int(off[0])
    pts = slice(a0, int(off[-1]))
    xy, age, radar = (read_array(g, f"points/{f}", pts) for f in ("xy", "age", "radar"))
    off = off - a0
    order = time_order(ts, ch)
    mgrid = map_grid(poses, grid, res=0.4)
    mapper = Mapper(mgrid, grid, MapParams(res=0.4))
    latest: dict[int, int] = {}
    front = [i for i in order if ch[i] == 0][::every]
    if max_frames is not None:
        front = front[:max_frames]
    stops = set(front)
    if not front:
        raise StoreError(f"{pred}: scene {scene} has no RADAR_FRONT frames to render")
    # fps: real time by default (RADAR_FRONT at ~13 Hz, every-th kept)
    if fps is None:
        dt = np.diff(ts[[i for i in order if ch[i] == 0]]).mean() / 1e6 if len(front) > 1 else 1 / 13
        fps = float(np.clip(1.0 / (dt * every), 1.0, 30.0))
    images = []
    for i in order:
        mapper.add(cls[i], poses[i])
        latest[int(ch[i])] = int(i)
        if i not in stops:
            continue
        ego = poses[i]  # RADAR_FRONT pose; the ego frame of the panel is this sensor's frame
        g2s = invert_transform(ego)
        pts, rad = [], []
        for c, j in latest.items():
            sel = slice(int(off[j]), int(off[j + 1]))
            p = xy[sel][age[sel] == 0].astype(np.float64)  # the sweep itself, in its sensor frame
            m = g2s @ poses[j]
            pts.append(p @ m[:2, :2].T + m[:2, 3])
            rad.append(np.full(len(p), c))
        left = _label(cluster_panel(np.concatenate(pts), np.concatenate(rad), height, half_m), "radar clusters")
        grids = []
        for c in range(len(RADAR_CHANNELS)):
            img = class_rgb(cls[latest[c]][::-1, ::-1]) if c in latest else np.full(grid.shape + (3,), 60, np.uint8)
            grids.append(_fit(img, height))
            grids.append(np.full((height, 3, 3), 40, np.uint8))
        mid = _label(np.concatenate(grids, 1), "net grids F FL FR BL BR")
        mimg = class_rgb(mapper.classes().T[::-1])  # x to the right, y up
        er, ec, ins = mgrid.to_cells(ego[None, :2, 3])
        if ins[0]:
            rr, cc = mgrid.cols - 1 - int(ec[0]), int(er[0])
            mimg[max(rr - 3, 0):rr + 4, max(cc - 3, 0):cc + 4] = (255, 40, 40)
        right = _label(_fit(mimg, height), "fused map")
        frame = np.concatenate([left, np.full((height, 4, 3), 40, np.uint8), mid,
                                np.full((height, 4, 3), 40, np.uint8), right], 1)
        pad = (-frame.shape[1]) % 16  # H.264 wants dimensions in multiples of 16
        images.append(np.pad(frame, ((0, (-height) % 16), (0, pad), (0, 0))))
        if progress:
            progress(len(images), len(front))
    return _write_video(images, out, fps) | {"frames": len(images), "scene": scene, "fps": fps}


def _has_encoder() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401  (the bundled H.264 encoder)
        return True
    except ImportError:
        return False


def _write_video(images: list, out: Path, fps: float) -> dict:
    """Encode into a temporary folder beside `out` in the format of its suffix (render_scene checked it),
    then rename into place: a reader never sees half a video."""
    import shutil
    import imageio.v2 as iio
    tmpdir = temp_path(out)
    tmpdir.mkdir()
    fmt = VIDEO_FORMATS[out.suffix.lower()]
    try:
        tmp = tmpdir / out.name
        if fmt == "mp4":
            w = iio.get_writer(str(tmp), format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=16,
                               ffmpeg_log_level="error")
            for im in images:
                w.append_data(im)
            w.close()
        else:
            iio.mimsave(str(tmp), images, format="GIF", duration=1000.0 / fps, loop=0)
        tmp.replace(out)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return {"path": str(out), "format": fmt}
