"""Cameras and poses between plain numpy and pycolmap, and the one +0.5 pixel shift.

Cameras are dicts ``{"model": str, "width": int, "height": int, "params": (P,) float64}``
(COLMAP model names and parameter orders); poses are ``cam_from_world`` ``(R (3,3), t (3,))``.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pycolmap

from ..utils.pixels import hloc_to_colmap


def check_camera_params(camera_model: str, camera_params: str | None) -> None:
    """Refuse an unknown COLMAP camera model, or ``camera_params`` ("f,cx,cy,k", COLMAP's order)
    that are not numbers or not as many as the model has, naming the model's parameters."""
    if camera_model not in pycolmap.CameraModelId.__members__:
        raise ValueError(f"Unknown COLMAP camera model '{camera_model}' (known: "
                         f"{', '.join(sorted(pycolmap.CameraModelId.__members__))})")
    if not camera_params:
        return
    names = pycolmap.Camera(model=camera_model, width=1, height=1).params_info
    try:
        values = [float(v) for v in str(camera_params).split(",")]
    except ValueError:
        raise ValueError(f"camera_params {camera_params!r}: must be comma-separated numbers "
                         f"({camera_model}: {names})") from None
    expected = len(names.split(","))
    if len(values) != expected:
        raise ValueError(f"camera_params {camera_params!r}: {camera_model} takes {expected} "
                         f"values ({names}), got {len(values)}")


def make_camera(camera: Mapping, camera_id: int | None = None) -> "pycolmap.Camera":
    """Camera dict (COLMAP model name, width, height, params) -> pycolmap.Camera (validated)."""
    try:
        model = str(camera["model"])
        width, height = int(camera["width"]), int(camera["height"])
        params = np.asarray(camera["params"], np.float64).ravel()
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"Invalid camera {camera!r}: needs model, width, height, params "
                         f"({e})") from None
    if model not in pycolmap.CameraModelId.__members__:
        raise ValueError(f"Unknown COLMAP camera model '{model}'. "
                         f"Known: {sorted(pycolmap.CameraModelId.__members__)}")
    kw = {} if camera_id is None else {"camera_id": int(camera_id)}
    cam = pycolmap.Camera(model=model, width=width, height=height, params=params.tolist(), **kw)
    if not cam.verify_params():
        raise ValueError(f"Camera model {model} expects parameters '{cam.params_info}', "
                         f"got {len(params)} values: {params.tolist()}")
    if width <= 0 or height <= 0:
        raise ValueError(f"Camera size must be positive, got {width}x{height}")
    return cam


def camera_to_dict(cam: "pycolmap.Camera") -> dict:
    """pycolmap.Camera -> camera dict (params copied)."""
    return {"model": cam.model_name, "width": int(cam.width), "height": int(cam.height),
            "params": np.asarray(cam.params, np.float64).copy()}


def rigid_from_pose(R, t) -> "pycolmap.Rigid3d":
    """cam_from_world numpy ``R (3,3), t (3,)`` -> pycolmap.Rigid3d."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)),
                            np.asarray(t, np.float64).reshape(3))


def pose_from_rigid(T: "pycolmap.Rigid3d") -> tuple[np.ndarray, np.ndarray]:
    """pycolmap.Rigid3d -> numpy ``(R (3,3), t (3,))``."""
    return np.asarray(T.rotation.matrix()), np.asarray(T.translation).copy()


def to_colmap(xy: np.ndarray) -> np.ndarray:
    """The one +0.5 shift: hloc-convention (N,2) -> COLMAP-convention float64."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return hloc_to_colmap(xy)
