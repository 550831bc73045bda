"""What every entity of the Foxglove scene is made of: the frame names, the foot colours,
and numpy values as Foxglove messages (timestamps, vectors, poses, colours), rotations
between directions, the terrain plane's normal and meshes as binary STL (pure)."""

from __future__ import annotations

import math
import struct

import numpy as np
from foxglove import messages as fm

FRAME_WORLD = "world"
# The free-flyer base (q[:7]) under one name for every robot: what the layout follows.
FRAME_BASE = "robot_base"
# Foot colours (config foot order), also used by the layout's force plot.
FOOT_COLOURS = ((0.90, 0.30, 0.20), (0.20, 0.60, 0.90), (0.30, 0.75, 0.30), (0.85, 0.65, 0.10))


def timestamp(ns: int) -> fm.Timestamp:
    """Foxglove timestamp of ``ns`` [ns robot time]."""
    return fm.Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def to_vector3(p: np.ndarray) -> fm.Vector3:
    """A 3-vector as a Foxglove Vector3."""
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def to_point3(p: np.ndarray) -> fm.Point3:
    """A point as a Foxglove Point3."""
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def to_quaternion(q_xyzw: np.ndarray) -> fm.Quaternion:
    """A quaternion (x y z w) as a Foxglove Quaternion."""
    return fm.Quaternion(
        x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]), w=float(q_xyzw[3])
    )


def to_pose(position: np.ndarray, q_xyzw: np.ndarray = (0.0, 0.0, 0.0, 1.0)) -> fm.Pose:
    """A position and orientation (x y z w; default: none) as a Foxglove Pose."""
    return fm.Pose(position=to_vector3(position), orientation=to_quaternion(q_xyzw))


def to_colour(rgb: tuple[float, ...], a: float = 1.0) -> fm.Color:
    """An RGB colour and its opacity as a Foxglove Color."""
    return fm.Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit quaternion (x y z w) of the shortest rotation taking direction ``a`` to ``b``."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    d = float(a @ b)
    if d < -1.0 + 1e-12:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return np.r_[axis, 0.0]
    q = np.r_[np.cross(a, b), 1.0 + d]
    return q / np.linalg.norm(q)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x y z w, w >= 0) of a rotation matrix."""
    import pinocchio as pin

    q = pin.Quaternion(np.asarray(R, float)).coeffs().copy()  # x y z w
    return q if q[3] >= 0 else -q


def incline_normal(incline_deg: float) -> np.ndarray:
    """Normal of the emulator's terrain plane ``z = tan(incline) x`` (pitch about y)."""
    t = math.radians(incline_deg)
    return np.array([-math.sin(t), 0.0, math.cos(t)])


def stl_bytes(vertices: np.ndarray, triangles: np.ndarray) -> bytes:
    """Binary STL of a triangle mesh (80-byte header, count, 50 bytes per triangle)."""
    v = np.asarray(vertices, dtype=np.float32)
    tri = np.asarray(triangles, dtype=np.int64)
    p0, p1, p2 = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)
    record = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["n"] = n
    record["v"] = np.stack([p0, p1, p2], axis=1)
    header = b"sbip link mesh".ljust(80, b" ")
    return header + struct.pack("<I", len(tri)) + record.tobytes()
