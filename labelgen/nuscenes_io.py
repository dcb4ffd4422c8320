"""nuScenes-format reader: the 13 JSON tables indexed once, per-scene sweep chains, fast sensor files.

Frames: `sensor_to_ego` maps sensor-frame points to the ego frame, `ego_to_global` maps ego
to global, both 4x4 float64 (metres). Timestamps are integer microseconds.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DataError  # noqa: F401  (re-exported: callers catch it from here too)
from .geometry import make_transform

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")

RADAR_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp",
                "is_quality_valid", "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0",
                "vx_rms", "vy_rms")
# Column index of each radar field in the (N, 18) float32 array, as the devkit orders them.
RADAR_COL = {name: i for i, name in enumerate(RADAR_FIELDS)}


# ---------------------------------------------------------------- sensor files

def read_lidar(path) -> np.ndarray:
    """LIDAR_TOP `.pcd.bin` -> (N, 5) float32: x, y, z (sensor frame, m), intensity, ring."""
    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise DataError(f"{path}: lidar file does not exist") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read lidar file ({e.strerror})") from None
    # Check the byte size, not raw.size: np.fromfile silently drops a trailing partial float32.
    if size % 20:
        raise DataError(f"{path}: lidar file is {size} bytes, expected a multiple of 20 "
                        "(5 float32: x y z intensity ring); truncated?")
    return raw.reshape(-1, 5)


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4"}


def read_pcd_structured(path) -> np.ndarray:
    """Binary PCD v0.7 -> structured array of exactly POINTS records (trailing bytes ignored)."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except FileNotFoundError:
        raise DataError(f"{path}: radar file does not exist") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read radar file ({e.strerror})") from None
    header, pos = {}, 0
    for _ in range(20):
        end = blob.find(b"\n", pos)
        if end < 0:
            break
        line = blob[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if line.startswith("#") or not line:
            continue
        key, _, val = line.partition(" ")
        header[key] = val.split()
        if key == "DATA":
            break
    if "DATA" not in header or "FIELDS" not in header:
        raise DataError(f"{path}: not a PCD file (no FIELDS/DATA header lines)")
    if header["DATA"] != ["binary"]:
        raise DataError(f"{path}: PCD data is {' '.join(header['DATA'])!r}, expected 'binary'")
    try:
        fields, sizes, types = header["FIELDS"], [int(s) for s in header["SIZE"]], header["TYPE"]
        n_points = int(header["POINTS"][0])
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        dtype = np.dtype([(f, _PCD_TYPES[(t, s)]) if c == 1 else (f, _PCD_TYPES[(t, s)], (c,))
                          for f, s, t, c in zip(fields, sizes, types, counts)])
    except (KeyError, ValueError, IndexError):
        raise DataError(f"{path}: malformed PCD header {header}") from None
    need = n_points * dtype.itemsize
    if len(blob) - pos < need:
        raise DataError(f"{path}: PCD file truncated: header says {n_points} points "
                        f"({need} bytes), found {len(blob) - pos} bytes of data")
    return np.frombuffer(blob, dtype=dtype, count=n_points, offset=pos)


def read_radar(path) -> np.ndarray:
    """RADAR `.pcd` -> (N, 18) float32 in RADAR_FIELDS order (sensor frame, m and m/s), unfiltered."""
    rec = read_pcd_structured(path)
    missing = [f for f in RADAR_FIELDS if f not in (rec.dtype.names or ())]
    if missing:
        raise DataError(f"{os.fspath(path)}: radar PCD lacks fields {missing}")
    out = np.empty((rec.shape[0], len(RADAR_FIELDS)), np.float32)
    for i, f in enumerate(RADAR_FIELDS):
        out[:, i] = rec[f]
    return out


def radar_quality_mask(points: np.ndarray, invalid_states=(0,), ambig_states=(3,), dynprop_states=tuple(range(7))):
    """Devkit-style default filters (RadarPointCloud.from_file): True where a point passes."""
    inv = np.isin(points[:, RADAR_COL["invalid_state"]], invalid_states)
    amb = np.isin(points[:, RADAR_COL["ambig_state"]], ambig_states)
    dyn = np.isin(points[:, RADAR_COL["dyn_prop"]], dynprop_states)
    return inv & amb & dyn


# ---------------------------------------------------------------- tables

@dataclass
class Sweep:
    """One sample_data record of a scene (keyframe or sweep)."""

    token: str
    channel: str
    timestamp: int
    path: Path
    is_key_frame: bool
    sample_token: str
    sensor_to_ego: np.ndarray
    ego_to_global: np.ndarray

    @property
    def sensor_to_global(self) -> np.ndarray:
        return self.ego_to_global @ self.sensor_to_ego


@dataclass
class Box:
    """An annotation box at one keyframe, global frame: centre (m), size wlh (m), yaw (rad)."""

    instance: str
    timestamp: int
    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray  # quaternion w x y z
    category: str
    attributes: tuple


@dataclass
class Scene:
    name: str
    token: str
    description: str
    location: str
    sweeps: dict = field(default_factory=dict)  # channel -> list[Sweep], by timestamp
    boxes: list = field(default_factory=list)   # list[Box], by timestamp

    def keyframes_only(self) -> "Scene":
        """The scene as a dataroot without `sweeps/` would give it: keyframe sample_data only."""
        kept = {ch: [s for s in sw if s.is_key_frame] for ch, sw in self.sweeps.items()}
        return Scene(self.name, self.token, self.description, self.location,
                     {ch: sw for ch, sw in kept.items() if sw}, list(self.boxes))


class NuScenesIndex:
    """The tables of one dataroot/version, read once and indexed by token."""

    def __init__(self, dataroot, version: str):
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: dataroot does not exist; check `dataroot`", param="dataroot")
        vdir = self.dataroot / version
        if not vdir.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
            raise DataError(f"{vdir}: version folder does not exist (found {found or 'none'}); pass `version`",
                            param="version")
        self.tables = {}
        for name in TABLES:
            p = vdir / f"{name}.json"
            if not p.is_file():
                raise DataError(f"{p}: table {name} is missing")
            try:
                with open(p, "rb") as f:
                    self.tables[name] = json.load(f)
            except json.JSONDecodeError as e:
                raise DataError(f"{p}: not valid JSON ({e.msg} at line {e.lineno})") from None
            except UnicodeDecodeError as e:
                raise DataError(f"{p}: not valid JSON (not UTF-8 text: {e.reason} at byte {e.start})") from None
        t = self.tables
        self.by_token = {name: {r["token"]: r for r in t[name]} for name in TABLES if name != "map"}
        self._sensor_channel = {c["token"]: self.by_token["sensor"][c["sensor_token"]]["channel"]
                                for c in t["calibrated_sensor"]}
        self._scene_of_sample = {s["token"]: s["scene_token"] for s in t["sample"]}
        self._sd_by_scene: dict[str, list] = {}
        for sd in t["sample_data"]:
            self._sd_by_scene.setdefault(self._scene_of_sample[sd["sample_token"]], []).append(sd)
        self._ann_by_scene: dict[str, list] = {}
        for a in t["sample_annotation"]:
            self._ann_by_scene.setdefault(self._scene_of_sample[a["sample_token"]], []).append(a)
        self.scene_by_name = {s["name"]: s for s in t["scene"]}

    @property
    def scene_names(self) -> list[str]:
        return [s["name"] for s in self.tables["scene"]]

    def scene(self, name: str) -> Scene:
        if name not in self.scene_by_name:
            raise DataError(f"{self.dataroot / self.version}: no scene named {name!r}")
        rec = self.scene_by_name[name]
        log = self.by_token["log"].get(rec["log_token"], {})
        scene = Scene(name=name, token=rec["token"], description=rec.get("description", ""),
                      location=log.get("location", ""))
        bt = self.by_token
        for sd in self._sd_by_scene.get(rec["token"], []):
            ch = self._sensor_channel[sd["calibrated_sensor_token"]]
            cs = bt["calibrated_sensor"][sd["calibrated_sensor_token"]]
            ep = bt["ego_pose"][sd["ego_pose_token"]]
            scene.sweeps.setdefault(ch, []).append(Sweep(
                token=sd["token"], channel=ch, timestamp=int(sd["timestamp"]),
                path=self.dataroot / sd["filename"], is_key_frame=bool(sd["is_key_frame"]),
                sample_token=sd["sample_token"],
                sensor_to_ego=make_transform(cs["translation"], cs["rotation"]),
                ego_to_global=make_transform(ep["translation"], ep["rotation"])))
        for ch in scene.sweeps:
            scene.sweeps[ch].sort(key=lambda s: s.timestamp)
        samples = bt["sample"]
        for a in self._ann_by_scene.get(rec["token"], []):
            inst = bt["instance"][a["instance_token"]]
            scene.boxes.append(Box(
                instance=a["instance_token"], timestamp=int(samples[a["sample_token"]]["timestamp"]),
                center=np.asarray(a["translation"], float), size=np.asarray(a["size"], float),
                rotation=np.asarray(a["rotation"], float),
                category=bt["category"][inst["category_token"]]["name"],
                attributes=tuple(bt["attribute"][t]["name"] for t in a["attribute_tokens"])))
        scene.boxes.sort(key=lambda b: b.timestamp)
        return scene
