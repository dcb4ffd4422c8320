"""Rigid-body geometry: quaternions, 4x4 homogeneous transforms and yaw.

Quaternions are nuScenes' [w, x, y, z]. A transform `a_to_b` is a 4x4 float64 matrix mapping
homogeneous points of frame a to frame b (metres). Yaw is the rotation about z (rad, counter-clockwise).
"""
from __future__ import annotations

import math

import numpy as np


def quat_to_rot(q) -> np.ndarray:
    """nuScenes quaternion [w, x, y, z] -> 3x3 rotation matrix."""
    w, x, y, z = (float(v) for v in q)
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0 else 0.0
    return np.array([
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ])


def make_transform(translation, rotation_wxyz) -> np.ndarray:
    """4x4 transform from a translation (m) and a quaternion [w, x, y, z]."""
    t = np.eye(4)
    t[:3, :3] = quat_to_rot(rotation_wxyz)
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (transpose of the rotation, no general inverse)."""
    inv = np.eye(4)
    inv[:3, :3] = t[:3, :3].T
    inv[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return inv


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation by yaw (rad) about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_transform(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """4x4 transform: rotation by yaw (rad) about z, then translation (x, y, z) m."""
    t = np.eye(4)
    t[:3, :3] = rot_z(yaw)
    t[:3, 3] = (x, y, z)
    return t


def quat_z(yaw: float) -> list[float]:
    """Quaternion [w, x, y, z] of a rotation by yaw (rad) about z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def quat_of_rot(r: np.ndarray) -> list[float]:
    """Quaternion [w, x, y, z] (w >= 0) of a 3x3 rotation matrix; quat_to_rot's inverse (Shepperd's method:
    the largest of the four squared components is taken first, so no division is by a near zero)."""
    m = np.asarray(r, dtype=float)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        w = 0.5 * math.sqrt(1.0 + tr)
        q = [w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)]
    else:
        i, j, n = (k - 1, k % 3, (k + 1) % 3)
        v = 0.5 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[n, n], 0.0))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[n, j] - m[j, n]) / (4 * v)
        q[1 + i], q[1 + j], q[1 + n] = v, (m[j, i] + m[i, j]) / (4 * v), (m[n, i] + m[i, n]) / (4 * v)
    if q[0] < 0:
        q = [-v for v in q]
    return [float(v) for v in q]


def rot_pitch_roll(pitch: float, roll: float) -> np.ndarray:
    """3x3 rotation Ry(pitch) @ Rx(roll) (rad): a body's pitch about its y axis (> 0 nose down), then its roll
    about its x axis (> 0 left side up); rot_z(yaw) @ it is a vehicle's ego -> global rotation."""
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


def pitch_roll_of_rot(r: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) in rad of a rotation rot_z(yaw) @ rot_pitch_roll(pitch, roll) (3x3, or the rotation part
    of a 4x4), whatever its yaw: rot_pitch_roll's inverse."""
    return -math.asin(max(-1.0, min(1.0, r[2, 0]))), math.atan2(r[2, 1], r[2, 2])


def yaw_of_rot(r: np.ndarray) -> float:
    """Yaw (rad) of a rotation (3x3, or the rotation part of a 4x4): the heading of its x axis."""
    return math.atan2(r[1, 0], r[0, 0])


def yaw_of_quat(q) -> float:
    """Yaw (rad) of a quaternion [w, x, y, z]."""
    return yaw_of_rot(quat_to_rot(q))
