"""Absolute pose (PnP) of a query camera from 2D-3D correspondences."""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pycolmap

from .cameras import camera_to_dict, make_camera, pose_from_rigid, to_colmap
from .version import colmap_logging


def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: Mapping,
                           max_error: float = 12.0, min_inlier_ratio: float = 0.1,
                           refine_focal_length: bool = False, refine_extra_params: bool = False,
                           seed: int | None = 0, return_covariance: bool = False,
                           estimate_focal_length: bool = False) -> dict | None:
    """LO-RANSAC P3P + refinement (``pycolmap.estimate_and_refine_absolute_pose``).

    ``points2D`` (N,2) hloc-convention pixels (+0.5 applied here), ``points3D`` (N,3),
    ``camera`` dict (not modified). Returns None when fewer than 3 correspondences or no
    model is found, else ``{"R", "t"(cam_from_world), "qvec" (wxyz), "num_inliers",
    "inlier_mask" (N,) bool, "camera" (refined copy), "cam_from_world" (the
    ``pycolmap.Rigid3d``, as hloc's logs hold it)}`` (+ "covariance" (6,6)). The caller
    applies its own minimum-inlier rule. ``estimate_focal_length``: P4Pf (the camera's focal
    length is only the start; the estimate is in the returned "camera")."""
    p2d = to_colmap(points2D)
    p3d = np.asarray(points3D, np.float64).reshape(-1, 3)
    if len(p2d) != len(p3d):
        raise ValueError(f"points2D ({len(p2d)}) and points3D ({len(p3d)}) differ in length")
    if len(p2d) < 3:
        return None
    cam = make_camera(camera)  # fresh copy: refinement mutates it
    est = {"ransac": {"max_error": float(max_error), "min_inlier_ratio": float(min_inlier_ratio)},
           "estimate_focal_length": bool(estimate_focal_length)}
    if seed is not None:
        est["ransac"]["random_seed"] = int(seed)
    ref = {"refine_focal_length": bool(refine_focal_length),
           "refine_extra_params": bool(refine_extra_params)}
    with colmap_logging(False):
        ret = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, cam, estimation_options=est,
                                                         refinement_options=ref,
                                                         return_covariance=return_covariance)
    if ret is None:
        return None
    R, t = pose_from_rigid(ret["cam_from_world"])
    out = {"R": R, "t": t, "qvec": np.asarray(ret["cam_from_world"].rotation.quat)[[3, 0, 1, 2]],
           "num_inliers": int(ret["num_inliers"]),
           "inlier_mask": np.asarray(ret["inlier_mask"], bool), "camera": camera_to_dict(cam),
           "cam_from_world": ret["cam_from_world"]}
    if return_covariance:
        out["covariance"] = np.asarray(ret["covariance"])
    return out
