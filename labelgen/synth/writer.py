"""The synthetic dataroot on disk: nuScenes tables and sensor files; the one place it is written.

Frames: world geometry, ego poses and annotations are global (metres, z up, ground z = 0);
sensor files hold points in their sensor frame, as nuScenes does. Timestamps: integer µs.

Determinism: scene i draws its world and sensors from SeedSequence([seed, i]), its radar model from
[seed, i, 1] and its body's attitude from [seed, i, 2]; tokens are hashes of
(seed, scene, kind, index); JSON keys are sorted. Same arguments -> same bytes.
Stationary ego: scene i has a standing ego iff i % 10 == stationary_offset(seed) (one in ten).
"""
from __future__ import annotations

import hashlib
import json
import math
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from ..common.atomic import atomic_dir, remove_stale_temporaries
from ..common.errors import ConfigError, DataError, check_int
from ..common.locks import output_lock
from ..geometry import make_transform, quat_of_rot, quat_z, yaw_of_rot, yaw_transform
from ..grid import RADAR_CHANNELS
from .lidar import LIDAR_AZ_STEPS, LIDAR_HZ, simulate_lidar
from .radar import DEFAULT_RADAR, PCD_DTYPE, PCD_FIELDS, RADAR_GAIN_DB, RADAR_HZ, RadarModel, draw_radar_model, simulate_radar
from .world import (World, build_world, draw_attitude, driving_side, dynamic_state, ego_state, is_stationary_scene,
                    scene_type)

# ---------------------------------------------------------------- constants copied from real nuScenes

# sensor.json of nuScenes v1.0 (global tokens).
SENSORS = {
    "LIDAR_TOP": "dc8b396651c05aedbb9cdaae573bb567",
    "RADAR_FRONT": "47fcd48f71d75e0da5c8c1704a9bfe0a",
    "RADAR_FRONT_RIGHT": "232a6c4dc628532e81de1c57120876e9",
    "RADAR_FRONT_LEFT": "1f69f87a4e175e5ba1d03e2e6d9bcd27",
    "RADAR_BACK_LEFT": "df2d5b8be7be55cca33c8c92384f2266",
    "RADAR_BACK_RIGHT": "5c29dee2f70b528a817110173c2e71b9",
}
# Extrinsics (sensor -> ego) of log n015-2018-10-08-15-36-50+0800: translation m, rotation wxyz.
CALIB = {
    "LIDAR_TOP": ([0.943713, 0.0, 1.84023],
                  [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817]),
    "RADAR_FRONT": ([3.412, 0.0, 0.5], [0.9999984769132877, 0.0, 0.0, 0.0017453283658983088]),
    "RADAR_FRONT_LEFT": ([2.422, 0.8, 0.78], [0.7171539204983457, 0.0, 0.0, 0.6969148113750004]),
    "RADAR_FRONT_RIGHT": ([2.422, -0.8, 0.77], [0.7010337393110511, 0.0, 0.0, -0.7131281065471795]),
    "RADAR_BACK_LEFT": ([-0.562, 0.628, 0.53], [0.04876260733128922, 0.0, 0.0, 0.9988103964848657]),
    "RADAR_BACK_RIGHT": ([-0.562, -0.618, 0.53], [0.0339401344459428, 0.0, 0.0, -0.9994238676726663]),
}
ATTRIBUTES = {
    "vehicle.moving": "cb5118da1ab342aa947717dc53544259",
    "vehicle.stopped": "c3246a1e22a14fcb878aa61e69ae3329",
    "vehicle.parked": "58aa28b1c2a54dc88e169808c07331e3",
    "cycle.with_rider": "a14936d865eb4216b396adae8cb3939c",
    "cycle.without_rider": "5a655f9751944309a277276b8f473452",
    "pedestrian.sitting_lying_down": "03aa62109bf043afafdea7d875dd4f43",
    "pedestrian.standing": "4d8821270b4a47e3a8a300cbec48188e",
    "pedestrian.moving": "ab83627ff28b465b85c427162dec722f",
}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
# (token, name, index) of the nuScenes categories the synthetic world uses.
CATEGORIES = {
    "human.pedestrian.adult": ("1fa93b757fc74fb197cdd60001ad8abf", 2, "Adult subcategory."),
    "movable_object.barrier": ("653f7efbb9514ce7b81d44070d6208c1", 9, "Temporary road barrier."),
    "vehicle.bicycle": ("fc95c87b806f48f8a1faea2dcc2222a4", 14, "Human or electric powered 2-wheeled vehicle."),
    "vehicle.bus.rigid": ("fedb11688db84088883945752e480c2c", 16, "Rigid bus subcategory."),
    "vehicle.car": ("fd69059b62a3469fbaef25340c0eab7f", 17, "Vehicle designed primarily for personal use."),
    "vehicle.motorcycle": ("dfd26f200ade4d24b540184e16050022", 21, "Motorcycles, vespas and scooters."),
    "vehicle.truck": ("6021b5187b924d64be64a702e5570edf", 23, "Vehicles primarily designed to haul cargo."),
}
_PNG_1x1 = bytes.fromhex("89504e470d0a1a0a0000000d49484452000000010000000108000000003a7e9b55"
                         "0000000a49444154789c63600000000200014 8afa4710000000049454e44ae426082".replace(" ", ""))
# Every radar .pcd of nuScenes (all of scene-0916's) ends in 3726 zero bytes after its POINTS
# records; nuscenes-devkit's RadarPointCloud.from_file asserts that bytes follow the last point.
RADAR_PCD_PADDING = 3726

SAMPLE_HZ = 2.0                        # nuScenes keyframes
EPOCH_US = 1_600_000_000_000_000      # scene i starts at EPOCH_US + i * SCENE_SPACING_US
SCENE_SPACING_US = 10_000_000_000
# m from the ego: movable objects annotated at a keyframe. Not the lidar's 100 m: 99 % of scene-0916's
# 2424 annotations lie within 69.9 m of the ego (the farthest at 80.7 m), so farther movers go unannotated
# there too, and their few hits stay under the labels' per-cell sweep threshold.
ANNOTATION_RANGE = 70.0
# synth_scene is this world's own table (the devkit ignores it): each scene's type, driving side and radar model
_TABLES = ("log", "scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance", "synth_scene")


def _token(seed: int, scene: int, kind: str, index: int) -> str:
    """32-hex token from (seed, scene, kind, index): stable across runs and machines."""
    return hashlib.blake2b(f"{seed}/{scene}/{kind}/{index}".encode(), digest_size=16).hexdigest()


def empty_sweep_record() -> np.ndarray:
    """The one record nuScenes writes for a radar sweep without clusters: float fields NaN, integers 0
    (the devkit reads a NaN in the first record as zero points; it refuses WIDTH 0)."""
    rec = np.zeros(1, PCD_DTYPE)
    for f in PCD_DTYPE.names:
        if PCD_DTYPE[f].kind == "f":
            rec[f] = np.nan
    return rec


def write_pcd(path, rec: np.ndarray) -> None:
    """Binary PCD v0.7 with the 18 nuScenes radar fields, header and trailing padding as in the real files.
    No records (an empty sweep) is written as nuScenes writes it: `empty_sweep_record`, WIDTH = POINTS = 1."""
    if len(rec) == 0:
        rec = empty_sweep_record()
    n = len(rec)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              "FIELDS " + " ".join(f for f, _ in PCD_FIELDS) + "\n"
              "SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1\n"
              "TYPE F F F I I F F F F F I I I I I I I I\n"
              "COUNT 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.astype(PCD_DTYPE, copy=False).tobytes())
        f.write(bytes(RADAR_PCD_PADDING))


def _sweep_times(rng, hz: float, t_lo: float, t_hi: float, phase: float, jitter_s: float) -> np.ndarray:
    """Sweep times (s) in [t_lo, t_hi] at rate hz, starting at phase, with small timing jitter."""
    period = 1.0 / hz
    n0 = math.floor((t_lo - phase) / period)
    k = np.arange(n0, math.ceil((t_hi - phase) / period) + 1)
    t = phase + k * period + rng.uniform(-jitter_s, jitter_s, len(k))
    return t[(t >= t_lo) & (t <= t_hi)]


def _visibility(n_pts: int, box: np.ndarray, origin: np.ndarray) -> str:
    """Visibility token from lidar points against the count an unoccluded box would get."""
    dx, dy = box[0] - origin[0], box[1] - origin[1]
    r = max(math.hypot(dx, dy), 1.0)
    phi = math.atan2(dy, dx) - math.atan2(box[7], box[6])
    w_app = abs(2 * box[4] * math.sin(phi)) + abs(2 * box[5] * math.cos(phi))
    h_app = min(box[3], origin[2]) + max(0.0, box[3] - origin[2]) * 0.3
    expected = w_app * h_app / (r * r * (2 * math.pi / LIDAR_AZ_STEPS) * math.radians(1.33))
    f = n_pts / max(expected, 1.0)
    return "1" if f < 0.4 else "2" if f < 0.6 else "3" if f < 0.8 else "4"


@dataclass
class _SceneRun:
    """One scene being simulated: its world, clock, tokens and the records it has produced."""

    out: Path
    seed: int
    index: int
    world: World
    rng: np.random.Generator
    calib_tokens: dict
    tables: dict
    epoch: int = 0
    logfile: str = ""
    stamps: dict = field(default_factory=dict)              # channel -> sweep timestamps (µs)
    sample_stamps: np.ndarray | None = None
    sample_tokens: list = field(default_factory=list)
    lidar_counts: list = field(default_factory=list)        # per sample: lidar points per box
    radar_counts: list = field(default_factory=list)        # per sample: radar points per box
    key_pose: list = field(default_factory=list)            # per sample: LIDAR_TOP position (global)
    radar: RadarModel = DEFAULT_RADAR                       # the scene's radar model

    def tok(self, kind: str, i: int) -> str:
        return _token(self.seed, self.index, kind, i)


def _clock(run: _SceneRun, duration: float) -> None:
    """Sweep timestamps of every channel and the keyframe (sample) timestamps."""
    rng = run.rng
    n_samples = max(1, int(round(duration * SAMPLE_HZ))) + 1
    per_sample = int(round(LIDAR_HZ / SAMPLE_HZ))
    n_lidar = (n_samples - 1) * per_sample + 1
    t_lidar = np.arange(n_lidar) / LIDAR_HZ + np.concatenate([[0.0], rng.uniform(-3e-4, 3e-4, n_lidar - 1)])
    t_last = float(t_lidar[::per_sample][-1])
    times = {"LIDAR_TOP": t_lidar}
    for ch in RADAR_CHANNELS:
        times[ch] = _sweep_times(rng, RADAR_HZ, -0.5 / RADAR_HZ, t_last + 0.5 / RADAR_HZ,
                                 rng.uniform(0.0, 1.0 / RADAR_HZ), 1e-3)
    # microsecond timestamps; times are re-derived from them so files and poses agree exactly
    run.stamps = {ch: run.epoch + np.round(t * 1e6).astype(np.int64) for ch, t in times.items()}
    run.sample_stamps = run.stamps["LIDAR_TOP"][::per_sample]


def _scene_records(run: _SceneRun) -> None:
    """log, sample and scene records."""
    tables, n_samples = run.tables, len(run.sample_stamps)
    log_token = run.tok("log", 0)
    tables["log"].append({"token": log_token, "logfile": run.logfile, "vehicle": "n000",
                          "date_captured": "2020-09-13", "location": "synth-town"})
    tokens = run.sample_tokens = [run.tok("sample", i) for i in range(n_samples)]
    scene_token = run.tok("scene", 0)
    for i, st in enumerate(run.sample_stamps):
        tables["sample"].append({"token": tokens[i], "timestamp": int(st), "scene_token": scene_token,
                                 "prev": tokens[i - 1] if i else "",
                                 "next": tokens[i + 1] if i + 1 < n_samples else ""})
    tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_samples,
                            "first_sample_token": tokens[0], "last_sample_token": tokens[-1],
                            "name": f"scene-{run.index:04d}", "description": run.world.description})


def _sense(run: _SceneRun, ch: str, st: int, rel: str, key: int | None, calib: np.ndarray) -> np.ndarray:
    """Simulate one sweep of channel `ch` at timestamp st (µs), write its file; returns ego -> global."""
    world, rng, n_static = run.world, run.rng, len(run.world.static)
    t = (int(st) - run.epoch) * 1e-6
    ego_T, ego_v, yaw_rate = ego_state(world, t)
    dyn_boxes, dyn_kinds, dyn_vel = dynamic_state(world, t)
    boxes = np.ascontiguousarray(np.concatenate([world.static, dyn_boxes]))
    kinds = np.concatenate([world.static_kind, dyn_kinds])
    s2g = ego_T @ calib
    if ch == "LIDAR_TOP":
        pts, hit = simulate_lidar(boxes, kinds, s2g, rng)
        pts.tofile(run.out / rel)
        if key is not None:
            run.lidar_counts[key] = np.bincount(hit[hit >= 0], minlength=len(boxes))
            run.key_pose[key] = s2g[:3, 3].copy()
    else:
        vel = np.concatenate([np.zeros((n_static, 2)), dyn_vel])
        lever = s2g[:2, 3] - ego_T[:2, 3]
        sensor_vel = ego_v + yaw_rate * np.array([-lever[1], lever[0]])
        # the radar is cast level: its beam is 14-20 degrees tall, so the body's tilt of a degree changes what it
        # sees by little, where its few central rays, tilted down, would meet the flat ground at 40 m and see
        # nothing beyond (its points, x y in the sensor frame, land about 2.5 cm (1 degree) to 7 cm (2 degrees)
        # from where the tilted frame puts them at 86 m: a fraction of the 0.4 m cell)
        level = yaw_transform(float(ego_T[0, 3]), float(ego_T[1, 3]), 0.0, yaw_of_rot(ego_T)) @ calib
        rec, pb = simulate_radar(boxes, kinds, vel, level, sensor_vel, RADAR_GAIN_DB[ch], n_static, rng, world.scatter,
                                 run.radar)
        write_pcd(run.out / rel, rec)
        if key is not None:
            run.radar_counts[key] += np.bincount(pb[pb >= 0], minlength=len(boxes))
    return ego_T


def _channel(run: _SceneRun, ch: str) -> None:
    """Every sweep of one channel: files, ego_pose and sample_data records."""
    ts, sample_stamps = run.stamps[ch], run.sample_stamps
    key_of = {int(np.argmin(np.abs(ts - st))): si for si, st in enumerate(sample_stamps)}  # sweep -> sample
    nearest = np.abs(ts[:, None] - sample_stamps[None, :]).argmin(1)
    calib = make_transform(*CALIB[ch])
    sd_tokens = [run.tok(f"sd/{ch}", i) for i in range(len(ts))]
    for i, st in enumerate(ts):
        is_key = i in key_of
        name = f"{run.logfile}__{ch}__{int(st)}" + (".pcd.bin" if ch == "LIDAR_TOP" else ".pcd")
        rel = f"{'samples' if is_key else 'sweeps'}/{ch}/{name}"
        ego_T = _sense(run, ch, st, rel, key_of.get(i), calib)
        run.tables["ego_pose"].append({"token": sd_tokens[i], "timestamp": int(st),
                                       "rotation": [float(v) for v in quat_of_rot(ego_T[:3, :3])],
                                       "translation": [float(ego_T[0, 3]), float(ego_T[1, 3]), 0.0]})
        run.tables["sample_data"].append({
            "token": sd_tokens[i], "sample_token": run.sample_tokens[key_of.get(i, int(nearest[i]))],
            "ego_pose_token": sd_tokens[i], "calibrated_sensor_token": run.calib_tokens[ch],
            "timestamp": int(st), "fileformat": "pcd", "is_key_frame": bool(is_key), "height": 0, "width": 0,
            "filename": rel, "prev": sd_tokens[i - 1] if i else "",
            "next": sd_tokens[i + 1] if i + 1 < len(ts) else ""})


def _annotation(run: _SceneRun, oi: int, si: int, bx: np.ndarray, bi: int, att: str) -> dict:
    """One sample_annotation record (prev/next filled in later)."""
    n_l, n_r = int(run.lidar_counts[si][bi]), int(run.radar_counts[si][bi])
    return {
        "token": run.tok("ann", oi * 10_000 + si), "sample_token": run.sample_tokens[si],
        "instance_token": run.tok("instance", oi), "visibility_token": _visibility(n_l, bx, run.key_pose[si]),
        "attribute_tokens": [ATTRIBUTES[att]] if att else [],
        "translation": [round(float(bx[0]), 4), round(float(bx[1]), 4), round(float((bx[2] + bx[3]) / 2), 4)],
        "size": [round(float(2 * bx[5]), 3), round(float(2 * bx[4]), 3), round(float(bx[3] - bx[2]), 3)],
        "rotation": [float(v) for v in quat_z(math.atan2(bx[7], bx[6]))],
        "num_lidar_pts": n_l, "num_radar_pts": n_r, "prev": "", "next": ""}


def _annotations(run: _SceneRun) -> None:
    """Annotations of annotated objects within ANNOTATION_RANGE of the ego at each keyframe, chained per instance."""
    world, n_static = run.world, len(run.world.static)
    ann_objects = [(i, cat, att) for i, cat, att in world.static_ann] + \
                  [(n_static + j, m.category, m.attribute) for j, m in enumerate(world.movers)]
    ann_boxes = np.array([i for i, _, _ in ann_objects], np.int64)
    inst_anns: dict[int, list] = {}
    ann_records = {}
    for si, st in enumerate(run.sample_stamps):
        dyn_boxes, _, _ = dynamic_state(world, (int(st) - run.epoch) * 1e-6)
        boxes = np.concatenate([world.static, dyn_boxes])
        origin = run.key_pose[si]
        near = np.hypot(boxes[ann_boxes, 0] - origin[0], boxes[ann_boxes, 1] - origin[1]) < ANNOTATION_RANGE
        for oi in np.nonzero(near)[0]:
            bi, _, att = ann_objects[oi]
            rec = _annotation(run, oi, si, boxes[bi], bi, att)
            inst_anns.setdefault(oi, []).append(rec["token"])
            ann_records[rec["token"]] = rec
    for oi in sorted(inst_anns):
        chain = inst_anns[oi]
        for j, atok in enumerate(chain):
            ann_records[atok]["prev"] = chain[j - 1] if j else ""
            ann_records[atok]["next"] = chain[j + 1] if j + 1 < len(chain) else ""
            run.tables["sample_annotation"].append(ann_records[atok])
        run.tables["instance"].append({"token": run.tok("instance", oi),
                                       "category_token": CATEGORIES[ann_objects[oi][1]][0],
                                       "nbr_annotations": len(chain), "first_annotation_token": chain[0],
                                       "last_annotation_token": chain[-1]})


def _scene_tables(out: Path, seed: int, index: int, duration: float, calib_tokens: dict) -> dict:
    """Simulate scene `index`, writing its sensor files under out; returns its table records
    (a worker process's unit of work)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    # the radar model from a stream of its own, so the world's draws keep their order
    radar = draw_radar_model(np.random.default_rng(np.random.SeedSequence([seed, index, 1])))
    kind, side = scene_type(seed, index), driving_side(seed, index)
    world = build_world(rng, is_stationary_scene(seed, index), duration, kind, side)
    # the body's attitude from a stream of its own too
    world = replace(world, attitude=draw_attitude(np.random.default_rng(np.random.SeedSequence([seed, index, 2])),
                                                  is_stationary_scene(seed, index)))
    run = _SceneRun(out, seed, index, world, rng, calib_tokens, {name: [] for name in _TABLES},
                    epoch=EPOCH_US + index * SCENE_SPACING_US, logfile=f"n000-synth-s{seed}-{index:04d}", radar=radar)
    _clock(run, duration)
    _scene_records(run)
    n_samples, n_boxes = len(run.sample_stamps), len(world.static) + len(world.movers)
    run.lidar_counts, run.key_pose = [None] * n_samples, [None] * n_samples
    run.radar_counts = [np.zeros(n_boxes, np.int64) for _ in range(n_samples)]
    for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
        _channel(run, ch)
    _annotations(run)
    run.tables["synth_scene"] = [{"name": f"scene-{index:04d}", "scene_type": kind, "side": side,
                                  "radar": radar.to_dict()}]
    return run.tables


# a ceiling against a typo, not a model parameter: an hour of one scene is ~44 GB of sensor files (12 MB a
# second, measured on a 3-scene 20 s world); 1e9 s failed in numpy with a MemoryError traceback
MAX_DURATION_S = 3600


def _check_args(out: Path, scenes, seed, version, duration, workers, overwrite) -> None:
    for name, v, lo in (("scenes", scenes, 1), ("seed", seed, 0), ("workers", workers, 1)):
        check_int(name, v, lo, numpy=True)
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
        raise ConfigError(f"duration {duration!r}: expected a number of seconds > 0 and at most {MAX_DURATION_S} "
                          f"(nuScenes scenes are 20 s)", param="duration", value=duration)
    if not version or "/" in version or version.startswith("."):
        raise ConfigError(f"version {version!r}: expected a folder name such as v1.0-synth", param="version",
                          value=version)
    if out.exists() and not overwrite:
        raise DataError(f"{out}: already exists; pass --overwrite to replace it", param="overwrite")
    blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:  # parents are created as every writer does; a file in the way is the user's to move
        raise DataError(f"{blocker}: a parent of --out is a file, not a folder", param="out")


def _global_tables(tables: dict, seed: int, calib_tokens: dict, map_token: str) -> None:
    """The tables shared by all scenes: map, sensor, calibrated_sensor, attribute, visibility, category."""
    tables["map"] = [{"token": map_token, "log_tokens": [r["token"] for r in tables["log"]],
                      "category": "semantic_prior", "filename": f"maps/{map_token}.png"}]
    tables["sensor"] = [{"token": tok, "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "radar"}
                        for ch, tok in SENSORS.items()]
    tables["calibrated_sensor"] = [{"token": calib_tokens[ch], "sensor_token": SENSORS[ch],
                                    "translation": list(t), "rotation": list(q), "camera_intrinsic": []}
                                   for ch, (t, q) in CALIB.items()]
    tables["attribute"] = [{"token": tok, "name": name, "description": ""} for name, tok in ATTRIBUTES.items()]
    tables["visibility"] = [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY]
    tables["category"] = [{"token": tok, "name": name, "index": idx, "description": d}
                          for name, (tok, idx, d) in CATEGORIES.items()]


def write_synth(out: Path, scenes: int = 24, seed: int = 0, version: str = "v1.0-synth", duration: float = 20.0,
                overwrite: bool = False, progress: Callable[[int, int], None] | None = None, workers: int = 1,
                skip_existing: bool = False) -> Path | None:
    """Write a synthetic nuScenes dataroot with `scenes` scenes of `duration` s at `out`; returns out,
    or None when `skip_existing` and `out` already holds a dataroot of `version` (nothing is written).

    Atomic: everything is written into a temporary folder beside `out`, which replaces `out`
    only when complete. Same (scenes, seed, version, duration) -> byte-identical files, for any
    number of `workers` (scene i draws only from its own seed; tables are joined in scene order).
    """
    out = Path(out)
    if skip_existing and (out / version / "scene.json").exists():
        return None
    _check_args(out, scenes, seed, version, duration, workers, overwrite)
    with output_lock(out, "the dataroot"):  # one synth at a time into `out`
        return _write_synth(out, int(scenes), int(seed), version, float(duration), progress, workers)


def _write_synth(out: Path, scenes: int, seed: int, version: str, duration: float, progress, workers: int) -> Path:
    remove_stale_temporaries(out)  # what killed earlier runs into `out` left (their pids are gone)
    with atomic_dir(out) as tmp:
        if progress is not None:
            progress(0, scenes)
        for sub in ("samples", "sweeps"):
            for ch in ("LIDAR_TOP",) + RADAR_CHANNELS:
                (tmp / sub / ch).mkdir(parents=True)
        (tmp / "maps").mkdir()
        (tmp / version).mkdir()
        calib_tokens = {ch: _token(seed, -1, "calibrated_sensor", i) for i, ch in enumerate(CALIB)}
        one = partial(_scene_tables, tmp, seed, duration=duration, calib_tokens=calib_tokens)
        per_scene = []
        parallel = workers > 1 and scenes > 1
        with ProcessPoolExecutor(max_workers=min(int(workers), scenes)) if parallel else nullcontext() as pool:
            for t in (pool.map(one, range(scenes)) if parallel else map(one, range(scenes))):  # scene order
                per_scene.append(t)
                if progress is not None:
                    progress(len(per_scene), scenes)
        tables = {name: [r for t in per_scene for r in t[name]] for name in _TABLES}
        map_token = _token(seed, -1, "map", 0)
        (tmp / "maps" / f"{map_token}.png").write_bytes(_PNG_1x1)
        _global_tables(tables, seed, calib_tokens, map_token)
        for name, recs in tables.items():
            with open(tmp / version / f"{name}.json", "w") as f:
                json.dump(recs, f, sort_keys=True, indent=0)
    return out
