"""nuScenes-format reader: the 13 JSON tables indexed once, per-scene sweep chains, fast sensor files.

Frames: `sensor_to_ego` maps sensor-frame points to the ego frame, `ego_to_global` maps ego
to global, both 4x4 float64 (metres). Timestamps are integer microseconds.
"""
from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numba as nb
import numpy as np

from .common.errors import DataError  # noqa: F401  (re-exported: callers catch it from here too)
from .geometry import make_transform
from .names import check_name, check_relative, name_problem

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")

RADAR_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp",
                "is_quality_valid", "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0",
                "vx_rms", "vy_rms")
# Column index of each radar field in the (N, 18) float32 array, as the devkit orders them.
RADAR_COL = {name: i for i, name in enumerate(RADAR_FIELDS)}
# What the fields the pipeline reads can hold; a value outside (NaN and inf included) is a damaged
# file, not a measurement. Column: (lo, hi, integer-valued). Radar, Continental ARS 408-21 as the
# devkit documents it: range <= 250 m (1000 m admits any real return), cluster RCS -64..63.5 dBsm,
# relative velocity -128..127.75 m/s (compensated: plus the ego's, < 100 m/s), dyn_prop 0-7,
# ambig_state 0-4, invalid_state 0-17. Lidar, Velodyne HDL-32E: range ~100 m, intensity 0-255,
# ring (laser) index an integer.
_RADAR_RANGES = {RADAR_COL["x"]: (-1e3, 1e3, False), RADAR_COL["y"]: (-1e3, 1e3, False),
                 RADAR_COL["z"]: (-1e3, 1e3, False), RADAR_COL["rcs"]: (-64.0, 64.0, False),
                 RADAR_COL["vx_comp"]: (-300.0, 300.0, False), RADAR_COL["vy_comp"]: (-300.0, 300.0, False),
                 RADAR_COL["dyn_prop"]: (0, 7, True), RADAR_COL["ambig_state"]: (0, 4, True),
                 RADAR_COL["invalid_state"]: (0, 17, True)}
_LIDAR_RANGES = {0: (-1e3, 1e3, False), 1: (-1e3, 1e3, False), 2: (-1e3, 1e3, False), 3: (0.0, 255.0, False),
                 4: (0, 255, True)}
_LIDAR_NAMES = ("x", "y", "z", "intensity", "ring")


def _range_table(ranges: dict) -> tuple:
    """A ranges dict -> (columns int64, lo float64, hi float64, integer bool) arrays for `_in_ranges`."""
    cols = sorted(ranges)
    return (np.array(cols, np.int64), np.array([ranges[c][0] for c in cols], np.float64),
            np.array([ranges[c][1] for c in cols], np.float64), np.array([ranges[c][2] for c in cols], np.bool_))


@nb.njit(cache=True)
def _in_ranges(pts, cols, lo, hi, integer):
    """True when every value of the columns lies in its [lo, hi] (NaN does not) and, where integer, is one:
    _check_ranges' test in one pass (the bounds are exact in float32, so the comparison is the same)."""
    for i in range(pts.shape[0]):
        for j in range(cols.shape[0]):
            v = pts[i, cols[j]]
            if not (v >= lo[j] and v <= hi[j]):
                return False
            if integer[j] and v != np.floor(v):  # finite here: not an integer <=> not its own floor
                return False
    return True


def _check_ranges(path, kind: str, pts: np.ndarray, ranges: dict) -> None:
    """DataError naming the file, the field and the first bad value when a column leaves its range."""
    table = _RADAR_TABLE if ranges is _RADAR_RANGES else _LIDAR_TABLE if ranges is _LIDAR_RANGES else _range_table(ranges)
    if pts.dtype == np.float32 and pts.ndim == 2 and _in_ranges(pts, *table):
        return  # the common case: one numba pass; the message below only for a damaged file
    names = _LIDAR_NAMES if kind == "lidar" else RADAR_FIELDS
    for col, (lo, hi, integer) in ranges.items():
        v = pts[:, col]
        bad = ~((v >= lo) & (v <= hi))  # NaN compares False: caught here too
        if integer:
            bad |= v != np.round(v)
        if bad.any():
            first = v[bad][0]
            raise DataError(f"{os.fspath(path)}: {kind} file has {int(bad.sum())} of {len(v)} points with "
                            f"{names[col]} {float(first)!r}, expected {'an integer ' if integer else ''}in [{lo}, {hi}] "
                            f"(finite); damaged?")


_RADAR_TABLE, _LIDAR_TABLE = _range_table(_RADAR_RANGES), _range_table(_LIDAR_RANGES)


QUAT_TOLERANCE = 1e-3   # |norm - 1| a pose or calibration quaternion may have (JSON rounding); more is damage
MAX_EGO_SPEED = 100.0   # m/s between consecutive sweeps of one sensor: 360 km/h, beyond any road vehicle
NEEDED = ("scene", "sample", "sample_data", "sensor", "calibrated_sensor", "ego_pose", "log")
MAX_COORD = 1e7         # m: any translation beyond is not a map coordinate (a nuScenes map spans a few km)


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
    if size == 0:  # nuScenes has no empty lidar sweep (the HDL-32E always sees the ego's own body)
        raise DataError(f"{path}: lidar file is empty, expected points of 5 float32; truncated download?")
    pts = raw.reshape(-1, 5)
    _check_ranges(path, "lidar", pts, _LIDAR_RANGES)
    return pts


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
    dtype, n_points, pos = _pcd_header(blob, path)
    need = n_points * dtype.itemsize
    if len(blob) - pos < need:
        raise DataError(f"{path}: PCD file truncated: header says {n_points} points "
                        f"({need} bytes), found {len(blob) - pos} bytes of data")
    return np.frombuffer(blob, dtype=dtype, count=n_points, offset=pos)


def _pcd_header(blob: bytes, path: str) -> tuple:
    """(record dtype, POINTS, offset of the data) of a PCD file's bytes. The header up to the end of the
    first line holding b"DATA" is looked up in a cache of parsed headers (files of one sensor differ only in
    WIDTH / POINTS): `_parse_pcd_header` of those bytes alone ends exactly there, or raises and the file is
    parsed whole, so the result and every message are the parser's own."""
    d = blob.find(b"DATA")
    e = blob.find(b"\n", d) if d >= 0 else -1
    if e >= 0:
        try:
            return _cached_pcd_header(blob[:e + 1])
        except DataError:
            pass
    return _parse_pcd_header(blob, path)


@functools.lru_cache(maxsize=1024)
def _cached_pcd_header(header: bytes) -> tuple:
    dtype, n_points, pos = _parse_pcd_header(header, "")
    if pos != len(header):  # a DATA line the parser does not stop at: parse the file whole
        raise DataError("header does not end at its first DATA line")
    return dtype, n_points, pos


def _parse_pcd_header(blob: bytes, path: str) -> tuple:
    """(record dtype, POINTS, offset of the data) of a binary PCD v0.7 file's bytes; DataError naming `path`."""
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
        if not len(fields) == len(sizes) == len(types) == len(counts):  # zip would silently drop fields
            raise DataError(f"{path}: malformed PCD header: {len(fields)} FIELDS but {len(sizes)} SIZE, "
                            f"{len(types)} TYPE and {len(counts)} COUNT entries, expected one each")
        if n_points < 0 or any(c < 1 for c in counts) or len(set(fields)) != len(fields):
            raise DataError(f"{path}: malformed PCD header: POINTS {n_points}, COUNT {counts}, FIELDS {fields}; "
                            f"expected POINTS >= 0, counts >= 1, distinct field names")
        if "WIDTH" in header and "HEIGHT" in header:
            w, h = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
            if w * h != n_points:
                raise DataError(f"{path}: malformed PCD header: WIDTH {w} x HEIGHT {h} != POINTS {n_points}")
        dtype = np.dtype([(f, _PCD_TYPES[(t, s)]) if c == 1 else (f, _PCD_TYPES[(t, s)], (c,))
                          for f, s, t, c in zip(fields, sizes, types, counts)])
    except (KeyError, ValueError, IndexError, TypeError):
        raise DataError(f"{path}: malformed PCD header {header}") from None
    return dtype, n_points, pos


def read_radar(path) -> np.ndarray:
    """RADAR `.pcd` -> (N, 18) float32 in RADAR_FIELDS order (sensor frame, m and m/s), unfiltered.

    An empty sweep (a NaN in the first record, as nuScenes writes it; or POINTS 0) gives (0, 18)."""
    rec = read_pcd_structured(path)
    fields, floats_are_columns = _radar_layout(rec.dtype)
    if isinstance(fields, str):
        raise DataError(f"{os.fspath(path)}: {fields}")
    # one cast of the 18 fields, each converted to float32 as a column assignment converts it (a structured
    # cast goes by position: the view holds them in RADAR_FIELDS order)
    out = rec.view(fields).astype(_RADAR_F32).view(np.float32).reshape(rec.shape[0], len(RADAR_FIELDS))
    if floats_are_columns:  # an integer column is never NaN: a NaN in row 0 is one in a float field
        state = _radar_state(out, *_RADAR_TABLE)
        if state == 1:
            return out[:0]
        if state == 0:
            return out
    elif is_empty_sweep(rec):
        return out[:0]
    _check_ranges(path, "radar", out, _RADAR_RANGES)
    return out


@nb.njit(cache=True)
def _radar_state(pts, cols, lo, hi, integer):
    """1: an empty sweep (a NaN in the first record), else 0 when _in_ranges, 2 when not."""
    if pts.shape[0]:
        for j in range(pts.shape[1]):
            if np.isnan(pts[0, j]):
                return 1
    return 0 if _in_ranges(pts, cols, lo, hi, integer) else 2


@functools.lru_cache(maxsize=64)
def _radar_layout(dtype: np.dtype) -> tuple:
    """A radar PCD's record dtype -> (a view of its RADAR_FIELDS in that order, or what is wrong with it;
    whether every float field of the record is one of them)."""
    names = dtype.names or ()
    missing = [f for f in RADAR_FIELDS if f not in names]
    if missing:
        return f"radar PCD lacks fields {missing}", False
    for f in RADAR_FIELDS:
        if dtype[f].shape:  # a COUNT > 1 field: one column per field is what the devkit reads
            return f"radar PCD field {f} has COUNT {dtype[f].shape[0]}, expected 1", False
    view = np.dtype({"names": list(RADAR_FIELDS), "formats": [dtype[f] for f in RADAR_FIELDS],
                     "offsets": [dtype.fields[f][1] for f in RADAR_FIELDS], "itemsize": dtype.itemsize})
    return view, all(f in RADAR_COL for f in names if dtype[f].kind == "f")


_RADAR_F32 = np.dtype([(f, "<f4") for f in RADAR_FIELDS])


def is_empty_sweep(rec: np.ndarray) -> bool:
    """True when a radar PCD's records say "no cluster in this sweep": nuScenes writes such a sweep
    as one record whose float fields are NaN, and the devkit (RadarPointCloud.from_file) reads a NaN
    in any field of the first record as zero points. A NaN in any later record stays damage."""
    if rec.shape[0] == 0:
        return False
    first = rec[0]
    return any(rec.dtype[f].kind == "f" and bool(np.isnan(first[f]).any()) for f in rec.dtype.names)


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


def find_version(dataroot) -> str:
    """The one version folder (v1.0-mini, v1.0-trainval, ...) of a dataroot: the sub-folder that
    holds the tables (scene.json). DataError when there is none, or several to choose from."""
    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"{root}: " + ("a file, expected a dataroot folder" if root.exists() else "dataroot does not exist"))
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
    if len(found) != 1:
        raise DataError(f"{root}: expected one version folder holding scene.json, found "
                        f"{', '.join(found) if found else 'none'}" + ("; pass the version explicitly" if found else ""))
    return found[0]


class NuScenesIndex:
    """The tables of one dataroot/version, read once and indexed by token."""

    def __init__(self, dataroot, version: str):
        self.dataroot = Path(dataroot)
        self.version = version
        if self.dataroot.exists() and not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: a file, expected a dataroot folder", param="dataroot")
        if not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: no such dataroot; run occ synth first for the synthetic one, or pass --dataroot", param="dataroot")
        vdir = self.dataroot / version
        if not vdir.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
            raise DataError(f"{vdir}: version folder does not exist (found {found or 'none'}); pass --version",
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
        self._vdir = vdir
        for name in TABLES:
            if not isinstance(t[name], list) or not all(isinstance(r, dict) for r in t[name]):
                raise DataError(f"{vdir / (name + '.json')}: expected a JSON list of records (objects)")
        for name in NEEDED:  # without records there, no scene has a sweep: say which table, not "no sweeps"
            if not t[name]:
                raise DataError(f"{vdir / (name + '.json')}: table {name} is empty, expected records")
        self.by_token = {name: self._tokens(name) for name in TABLES if name != "map"}
        self._sensor_channel = {c["token"]: self._name("sensor", self._ref("calibrated_sensor", c, "sensor_token",
                                                                          "sensor"), "channel")
                                for c in t["calibrated_sensor"]}
        self._scene_of_sample = {s["token"]: self._ref("sample", s, "scene_token", "scene")["token"]
                                 for s in t["sample"]}
        self._sd_by_scene: dict[str, list] = {}
        for sd in t["sample_data"]:
            smp = self._ref("sample_data", sd, "sample_token", "sample")
            self._sd_by_scene.setdefault(self._scene_of_sample[smp["token"]], []).append(sd)
        self._ann_by_scene: dict[str, list] = {}
        for a in t["sample_annotation"]:
            smp = self._ref("sample_annotation", a, "sample_token", "sample")
            self._ann_by_scene.setdefault(self._scene_of_sample[smp["token"]], []).append(a)
        self.scene_by_name = {self._name("scene", s, "name"): s for s in t["scene"]}

    # ------------------------------------------------------------ record checks (one line naming table and token)

    def _where(self, table: str, rec) -> str:
        tok = rec.get("token") if isinstance(rec, dict) else None
        return f"{self._vdir / (table + '.json')}: record {tok!r}"

    def _tokens(self, table: str) -> dict:
        out, where = {}, f"{self._vdir / (table + '.json')}"  # the file named once: a Path per record was most of the index's time
        for r in self.tables[table]:
            tok = r.get("token")
            if not isinstance(tok, str) or not tok:
                raise DataError(f"{where}: a record has token {tok!r}, expected a string")
            # stores keep tokens and an export may name files by them: a plain name
            if name_problem(tok) is not None:
                check_name(tok, f"{where}: record {len(out)} token")
            if not tok.isascii():  # stores keep a token as 32 ASCII bytes
                raise DataError(f"{where}: record {len(out)} token is {tok!r}, expected ASCII")
            if tok in out:
                raise DataError(f"{self._where(table, r)} appears twice, expected unique tokens")
            out[tok] = r
        return out

    def _field(self, table: str, rec: dict, key: str, kind=None):
        if key not in rec:
            raise DataError(f"{self._where(table, rec)} has no field {key!r}")
        v = rec[key]
        if kind is int:  # timestamps: integer microseconds (an integral float is accepted, as json gives it)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v == int(v) and v >= 0
            if not ok:
                raise DataError(f"{self._where(table, rec)} {key} is {v!r}, expected integer microseconds >= 0")
            return int(v)
        if kind is not None and not isinstance(v, kind):
            raise DataError(f"{self._where(table, rec)} {key} is {v!r}, expected a {kind.__name__}")
        return v

    def _name(self, table: str, rec: dict, key: str) -> str:
        """A field that may become a file or folder name (labelgen.names.check_name)."""
        return check_name(self._field(table, rec, key, str), f"{self._where(table, rec)} {key}")

    def _ref(self, table: str, rec: dict, key: str, target: str) -> dict:
        tok = self._field(table, rec, key)
        try:
            return self.by_token[target][tok]
        except (KeyError, TypeError):
            raise DataError(f"{self._where(table, rec)} {key} {tok!r} is not in {self._vdir / (target + '.json')} "
                            "(a dangling token)") from None

    def _vector(self, table: str, rec: dict, key: str, n: int) -> np.ndarray:
        v = self._field(table, rec, key)
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (n,) or not np.isfinite(a).all():
            raise DataError(f"{self._where(table, rec)} {key} is {v!r}, expected {n} finite numbers")
        return a

    def _transform(self, table: str, rec: dict) -> np.ndarray:
        t = self._vector(table, rec, "translation", 3)
        q = self._vector(table, rec, "rotation", 4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_TOLERANCE:  # within it: JSON rounding, normalised as the devkit does
            raise DataError(f"{self._where(table, rec)} rotation {list(q)} has norm {norm:.4g}, expected a unit "
                            f"quaternion [w, x, y, z]")
        if np.abs(t).max() > MAX_COORD:
            raise DataError(f"{self._where(table, rec)} translation {list(t)} is beyond {MAX_COORD:g} m, expected "
                            "map coordinates (m)")
        return make_transform(t, q)  # quat_to_rot normalises

    def _ref_token(self, table: str, rec: dict, tok, target: str) -> dict:
        try:
            return self.by_token[target][tok]
        except (KeyError, TypeError):
            raise DataError(f"{self._where(table, rec)} refers to {tok!r}, which is not in "
                            f"{self._vdir / (target + '.json')} (a dangling token)") from None

    @property
    def scene_names(self) -> list[str]:
        return [s["name"] for s in self.tables["scene"]]

    def scene_location(self, name: str) -> str:
        """The location of the scene's log ("" where the log has none)."""
        log = self._ref("scene", self.scene_by_name[name], "log_token", "log")
        loc = log.get("location") or ""
        if not isinstance(loc, str):
            raise DataError(f"{self._where('log', log)} location {loc!r}: expected a string (a place name)")
        return loc

    def scene(self, name: str, channels=None, boxes: bool = True) -> Scene:
        """The scene's sweeps (only those of `channels`, None: every channel) and, with `boxes`, its
        annotation boxes; each record checked as it is read."""
        if name not in self.scene_by_name:
            raise DataError(f"{self.dataroot / self.version}: no scene named {name!r}")
        rec = self.scene_by_name[name]
        log = self._ref("scene", rec, "log_token", "log")
        scene = Scene(name=name, token=rec["token"], description=rec.get("description", ""),
                      location=log.get("location", ""))
        bt = self.by_token
        calib, poses = {}, {}
        for sd in self._sd_by_scene.get(rec["token"], []):
            cs = self._ref("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
            ch = self._sensor_channel[cs["token"]]
            if channels is not None and ch not in channels:
                continue
            ep = self._ref("sample_data", sd, "ego_pose_token", "ego_pose")
            if cs["token"] not in calib:
                calib[cs["token"]] = self._transform("calibrated_sensor", cs)
            if ep["token"] not in poses:
                poses[ep["token"]] = self._transform("ego_pose", ep)
            fname = self._field("sample_data", sd, "filename", str)
            try:
                check_relative(fname, "")
            except DataError:  # the message's record named only when it is needed (a Path per sweep otherwise)
                check_relative(fname, f"{self._where('sample_data', sd)} filename")
            scene.sweeps.setdefault(ch, []).append(Sweep(
                token=sd["token"], channel=ch, timestamp=self._field("sample_data", sd, "timestamp", int),
                path=self.dataroot / fname, is_key_frame=bool(self._field("sample_data", sd, "is_key_frame", bool)),
                sample_token=sd["sample_token"],
                sensor_to_ego=calib[cs["token"]], ego_to_global=poses[ep["token"]]))
        for ch, sweeps in scene.sweeps.items():
            # out of table order is fine (the devkit follows prev/next, which is time order); a repeated
            # timestamp on one channel is not a sweep chain
            sweeps.sort(key=lambda s: s.timestamp)
            for a, b in zip(sweeps, sweeps[1:]):
                if a.timestamp == b.timestamp:
                    raise DataError(f"{self._vdir / 'sample_data.json'}: records {a.token!r} and {b.token!r} of "
                                    f"scene {name} {ch} share timestamp {a.timestamp}, expected one sweep per time")
                step = float(np.linalg.norm(b.ego_to_global[:2, 3] - a.ego_to_global[:2, 3]))
                speed = step / ((b.timestamp - a.timestamp) * 1e-6)
                if speed > MAX_EGO_SPEED:  # a pose kilometres off would put its sweep's points anywhere
                    ea, eb = (self.by_token["sample_data"][x.token]["ego_pose_token"] for x in (a, b))
                    raise DataError(f"{self._vdir / 'ego_pose.json'}: records {ea!r} and {eb!r} (scene {name} {ch}, "
                                    f"consecutive sweeps) are {step:.0f} m apart, {speed:.0f} m/s; expected "
                                    f"a vehicle's motion (< {MAX_EGO_SPEED:g} m/s)")
        samples = bt["sample"]
        for a in self._ann_by_scene.get(rec["token"], []) if boxes else ():
            inst = self._ref("sample_annotation", a, "instance_token", "instance")
            cat = self._ref("instance", inst, "category_token", "category")
            attrs = self._field("sample_annotation", a, "attribute_tokens", list)
            rot = self._vector("sample_annotation", a, "rotation", 4)
            if not np.linalg.norm(rot) > 0:
                raise DataError(f"{self._where('sample_annotation', a)} rotation {list(rot)}: expected a non-zero "
                                "quaternion [w, x, y, z]")
            scene.boxes.append(Box(
                instance=a["instance_token"],
                timestamp=self._field("sample", samples[a["sample_token"]], "timestamp", int),
                center=self._vector("sample_annotation", a, "translation", 3),
                size=self._vector("sample_annotation", a, "size", 3),
                rotation=rot,
                category=self._field("category", cat, "name", str),
                attributes=tuple(self._field("attribute", self._ref_token("sample_annotation", a, t, "attribute"),
                                             "name", str) for t in attrs)))
        scene.boxes.sort(key=lambda b: b.timestamp)
        return scene
