"""The ONLY package of casp_hloc that imports pycolmap (tested against pycolmap 4.2.1).

Everything else in casp_hloc talks to COLMAP through the plain-numpy functions re-exported
here (``from casp_hloc import colmap; colmap.read_model(...)``): cameras are dicts
``{"model": str, "width": int, "height": int, "params": (P,) float64}`` (COLMAP model names
and parameter orders), poses are ``cam_from_world`` ``(R (3,3), t (3,))`` numpy arrays,
models are read into :class:`SfMModel`.

One module per concern: :mod:`.version` (version check, COLMAP's log output, seeding),
:mod:`.cameras` (cameras, poses, the +0.5 shift), :mod:`.model`, :mod:`.database`,
:mod:`.verification`, :mod:`.mapping` (triangulation, incremental mapping),
:mod:`.mapping_log` (reading the mapper's log; pure text), :mod:`.pose` (absolute pose),
:mod:`.sift`. Imports run one way: version, cameras < model, database < the rest.

Pixel convention: every keypoint argument and every 2D coordinate returned by this package
is in the **hloc convention** (pixel centres at integer coordinates); the +0.5 shift to
COLMAP's convention is applied in exactly one place (:func:`.cameras.to_colmap`), via
:mod:`casp_hloc.utils.pixels`. Camera parameters (principal points) are COLMAP's.

pycolmap 4.2 pitfalls handled here:
* two-view geometries are always written with an explicit ``config`` (UNDEFINED ones are
  silently dropped by 4.2, which yields 0 triangulated points);
* databases for triangulation mirror the reference model's camera/rig/frame/image ids;
* ``incremental_mapping`` returning ``{}`` becomes an explicit, reported outcome;
* PnP applies its own minimum-inlier rule (pycolmap "succeeds" with 3 points) and never
  mutates the caller's camera;
* COLMAP/glog output is silenced (and glog's temp-dir log files avoided) unless verbose;
  the incremental mapper's log is always captured into a file (:func:`captured_log`), so a
  failed mapping can be explained (:func:`mapping_failure_reason`) without verbose;
* mapping is single-threaded by default: with a seed, the same database gives the same model;
* COLMAP SIFT (:func:`sift_extractor`) for baselines without CasP weights, keypoints moved to
  the hloc convention here.
"""
from .cameras import camera_to_dict, check_camera_params, make_camera
from .database import (CAMERA_MODES, camera_mode_name, create_database_from_model, database_stats,
                       image_and_camera_ids,
                       import_images, import_keypoints, import_matches, verified_pairs)
from .mapping import incremental_mapping, triangulate_points
from .mapping_log import mapping_failure_reason, mapping_log_summary
from .model import (INVALID_ID, ImageData, Reconstruction, SfMModel, covisibility,
                    is_reconstruction, model_stats, read_model, reprojection_errors, write_model,
                    write_model_with_points)
from .pose import estimate_absolute_pose
from .sift import sift_extractor
from .verification import verify_matches, verify_with_known_poses
from .version import TESTED_PYCOLMAP, captured_log, check_version, colmap_logging

__all__ = [
    "CAMERA_MODES", "INVALID_ID", "TESTED_PYCOLMAP", "ImageData", "SfMModel", "camera_to_dict",
    "check_camera_params",
    "captured_log", "check_version", "colmap_logging", "covisibility",
    "create_database_from_model", "database_stats", "estimate_absolute_pose", "image_and_camera_ids",
    "import_images",
    "import_keypoints", "import_matches", "incremental_mapping", "make_camera",
    "mapping_failure_reason", "mapping_log_summary", "model_stats", "read_model",
    "Reconstruction", "is_reconstruction", "camera_mode_name", "reprojection_errors",
    "sift_extractor", "triangulate_points", "verified_pairs", "verify_matches",
    "verify_with_known_poses",
    "write_model", "write_model_with_points",
]
