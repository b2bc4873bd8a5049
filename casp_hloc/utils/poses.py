"""Pose files and rotation conventions (pure numpy; no pycolmap).

Poses are always ``cam_from_world`` (world-to-camera): ``x_cam = R @ x_world + t``.
Quaternions in this module and in pose files are Hamilton, **w, x, y, z** order
(pycolmap's Python API uses x, y, z, w; :mod:`casp_hloc.colmap` converts).

Pose file format (visuallocalization.net submissions: Aachen Day-Night, InLoc, RobotCar,
CMU; hloc's ``write_poses``): one line per localized image ::

    NAME qw qx qy qz tx ty tz

``NAME`` is the image's basename, or ``camera_folder/basename`` with
``prepend_camera_name=True`` (RobotCar / CMU Seasons). InLoc uses the same layout with
names such as ``IMG_0731.JPG``, so there is no separate InLoc writer; lines starting with
``#`` and blank lines are ignored by the reader.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import io

Pose = tuple[np.ndarray, np.ndarray]  # (qvec wxyz (4,), tvec (3,))


def qvec_to_rotmat(qvec) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> (3,3) rotation matrix (normalises the input)."""
    q = np.asarray(qvec, np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"Invalid quaternion {qvec!r}: expected 4 finite values, not all zero")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_angle(R) -> float:
    """Angle (degrees, in [0, 180]) of the rotation matrix ``R``, exact near 0 and 180:
    ``atan2(|vee(R - R^T)|, trace(R) - 1)`` (= atan2(2 sin, 2 cos)), where ``arccos((trace - 1)
    / 2)`` loses half the digits near 0 (about 1e-6 deg for an identity in float64)."""
    R = np.asarray(R, np.float64)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(np.linalg.norm(w), np.trace(R) - 1.0)))


def rotmat_to_qvec(R) -> np.ndarray:
    """(3,3) rotation -> unit quaternion (w, x, y, z) with w >= 0 (numerically robust)."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"Expected a (3,3) rotation, got shape {R.shape}")
    # symmetric 4x4 whose dominant eigenvector is (x, y, z, w) (Bar-Itzhack's method)
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]],
        [R[0, 1] + R[1, 0], R[1, 1] - R[0, 0] - R[2, 2], R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]],
        [R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(K)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def write_poses(path: str | Path, poses: dict[str, Pose],
                prepend_camera_name: bool = False, decimals: int | None = None) -> Path:
    """Write ``{name: (qvec wxyz, tvec)}`` (cam_from_world) as ``name qw qx qy qz tx ty tz``.

    Names are written as their basename unless ``prepend_camera_name`` (then
    ``parent_folder/basename``); values in full (``repr``) or with ``decimals`` digits after the
    point. Atomic and durable (:func:`casp_hloc.utils.io.write_text`). Returns ``path``."""
    fmt = repr if decimals is None else (lambda v: f"{v:.{decimals}f}")
    path = Path(path)
    lines = []
    seen: dict[str, str] = {}
    for name in sorted(poses):
        qvec, tvec = poses[name]
        q, t = np.asarray(qvec, np.float64), np.asarray(tvec, np.float64)
        finite = np.isfinite(q).all() and np.isfinite(t).all()
        if q.shape != (4,) or t.shape != (3,) or not finite:
            raise ValueError(f"Pose of '{name}' must be finite qvec (4,) and tvec (3,), "
                             f"got {q.shape} / {t.shape}")
        p = Path(name)
        out_name = f"{p.parent.name}/{p.name}" if prepend_camera_name and p.parent.name else p.name
        if out_name in seen:
            raise ValueError(f"Images '{seen[out_name]}' and '{name}' both map to '{out_name}' "
                             "in the poses file (use prepend_camera_name?)")
        seen[out_name] = name
        q = q / np.linalg.norm(q)
        lines.append(" ".join([out_name] + [fmt(float(v)) for v in (*q, *t)]))
    return io.write_text(path, "".join(line + "\n" for line in lines))


def read_poses(path: str | Path) -> dict[str, Pose]:
    """Read a poses file (format above) -> ``{name: (qvec wxyz (4,), tvec (3,))}``.

    Errors name the file and line. Duplicate names raise."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Poses file does not exist: {path}")
    poses: dict[str, Pose] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 'name qw qx qy qz tx ty tz' "
                             f"(8 fields), got {len(parts)}")
        try:
            vals = np.array([float(v) for v in parts[1:]])
        except ValueError as e:
            raise ValueError(f"{path}:{lineno}: non-numeric pose value ({e})") from None
        if parts[0] in poses:
            raise ValueError(f"{path}:{lineno}: duplicate image '{parts[0]}'")
        poses[parts[0]] = (vals[:4], vals[4:])
    return poses
