"""COLMAP databases: creation (from a model or by importing images), keypoints (the +0.5
shift applied), raw or pre-verified matches, counts."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import pycolmap

from .cameras import check_camera_params, to_colmap
from .model import open_reconstruction
from .version import colmap_logging

CAMERA_MODES = ("auto", "single", "per_folder", "per_image")


def camera_mode_name(mode) -> str:
    """``mode`` as one of :data:`CAMERA_MODES`: our names, hloc's ``pycolmap.CameraMode`` members
    (``CameraMode.SINGLE``) or their names in any case (``"SINGLE"``)."""
    name = str(getattr(mode, "name", mode)).lower()
    if name not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES} (or pycolmap.CameraMode), "
                         f"got {mode!r}")
    return name


def _reset(database_path: Path) -> None:
    """Remove the database (and its -wal/-shm files) and make its folder."""
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(database_path) + suffix)
        if p.exists():
            p.unlink()
    database_path.parent.mkdir(parents=True, exist_ok=True)


def create_database_from_model(model_dir: str | Path, database_path: str | Path) -> dict[str, int]:
    """(Re)create ``database_path`` mirroring the model's camera, rig, frame and image ids
    (what ``triangulate_points`` needs). Returns {image name: image_id}."""
    database_path = Path(database_path)
    rec = open_reconstruction(model_dir)
    _reset(database_path)
    with pycolmap.Database.open(str(database_path)) as db:
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in rec.images.values():
            db.write_image(image, use_image_id=True)
    return {im.name: iid for iid, im in rec.images.items()}


def import_images(database_path: str | Path, image_dir: str | Path, image_names: list[str],
                  camera_mode: str = "auto", camera_model: str = "SIMPLE_RADIAL",
                  camera_params: str | None = None, verbose: bool = False) -> dict[str, int]:
    """(Re)create the database and import ``image_names`` (relative to ``image_dir``) with
    COLMAP's image reader (EXIF focal prior or 1.2*max(W,H)). ``camera_mode``: auto |
    single | per_folder | per_image; ``camera_params``: e.g. "f,cx,cy,k" (COLMAP
    convention). Returns {name: image_id}; raises if an image could not be imported."""
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got '{camera_mode}'")
    check_camera_params(camera_model, camera_params)
    database_path = Path(database_path)
    _reset(database_path)
    pycolmap.Database.open(str(database_path)).close()
    opts = {"camera_model": camera_model}
    if camera_params:
        opts["camera_params"] = str(camera_params)
    mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    with colmap_logging(verbose):
        pycolmap.import_images(str(database_path), str(image_dir), camera_mode=mode,
                               image_names=list(image_names), options=opts)
    with pycolmap.Database.open(str(database_path)) as db:
        out = {im.name: im.image_id for im in db.read_all_images()}
    missing = [n for n in image_names if n not in out]
    if missing:
        hint = (" (camera_mode='single' needs images of one size)" if camera_mode == "single"
                else "")
        raise ValueError(f"COLMAP did not import {len(missing)} image(s) from {image_dir}, e.g. "
                         f"{missing[:3]}{hint}")
    return out


def import_keypoints(database_path: str | Path, name_to_id: Mapping[str, int],
                     keypoints: Iterable[tuple[str, np.ndarray]]) -> int:
    """Write keypoints per image: rows ``(name, (K,2) hloc-convention pixels)`` (+0.5 applied
    here). Returns the number of images written."""
    n = 0
    with pycolmap.Database.open(str(database_path)) as db:
        with pycolmap.DatabaseTransaction(db):
            for name, kp in keypoints:
                if name not in name_to_id:
                    raise ValueError(f"Keypoints given for '{name}', which is not in the database")
                kp = np.asarray(kp)
                if kp.ndim != 2 or kp.shape[1] != 2:
                    raise ValueError(f"Keypoints of '{name}' must be (K,2), got {kp.shape}")
                db.write_keypoints(name_to_id[name], to_colmap(kp).astype(np.float32))
                n += 1
    return n


def _config(name: str) -> "pycolmap.TwoViewGeometryConfiguration":
    """Two-view geometry configuration by name ("calibrated", "uncalibrated", ...)."""
    try:
        return getattr(pycolmap.TwoViewGeometryConfiguration, name.upper())
    except AttributeError:
        raise ValueError(f"Unknown two-view geometry configuration '{name}'") from None


def two_view_geometry(inliers: np.ndarray, config) -> "pycolmap.TwoViewGeometry":
    """A verified two-view geometry of inlier matches (M,2) with ``config``."""
    tvg = pycolmap.TwoViewGeometry()
    tvg.inlier_matches = np.asarray(inliers, np.uint32).reshape(-1, 2)
    tvg.config = config  # never UNDEFINED: pycolmap 4.2 ignores those
    return tvg


def import_matches(database_path: str | Path, name_to_id: Mapping[str, int],
                   matches: Iterable[tuple[str, str, np.ndarray]],
                   geometry_config: str | None = None) -> dict:
    """Write raw matches: rows ``(name0, name1, (M,2) int [idx0, idx1])``. A pair given twice
    (either orientation) is written once. With ``geometry_config`` (e.g. "calibrated",
    "uncalibrated") the matches are also written as verified two-view geometries with that
    configuration (skipping verification). Returns counts."""
    cfg = _config(geometry_config) if geometry_config else None
    done = set()
    stats = {"pairs": 0, "matches": 0, "skipped_duplicates": 0, "empty": 0}
    with pycolmap.Database.open(str(database_path)) as db:
        with pycolmap.DatabaseTransaction(db):
            for n0, n1, m in matches:
                i0, i1 = _pair_ids(name_to_id, n0, n1)
                key = (min(i0, i1), max(i0, i1))
                if key in done:
                    stats["skipped_duplicates"] += 1
                    continue
                done.add(key)
                m = np.asarray(m, np.int64).reshape(-1, 2)
                if len(m) == 0:
                    stats["empty"] += 1
                    continue
                if m.min() < 0:
                    raise ValueError(f"Pair ({n0}, {n1}): negative keypoint index in matches")
                m = m.astype(np.uint32)
                db.write_matches(i0, i1, m)
                if cfg is not None:
                    db.write_two_view_geometry(i0, i1, two_view_geometry(m, cfg))
                stats["pairs"] += 1
                stats["matches"] += len(m)
    return stats


def _pair_ids(name_to_id: Mapping[str, int], n0: str, n1: str) -> tuple[int, int]:
    for n in (n0, n1):
        if n not in name_to_id:
            raise ValueError(f"Pair ({n0}, {n1}): image '{n}' is not in the database")
    i0, i1 = name_to_id[n0], name_to_id[n1]
    if i0 == i1:
        raise ValueError(f"Pair ({n0}, {n1}) matches an image with itself")
    return i0, i1


def database_stats(database_path: str | Path) -> dict:
    """Counts of a database. ``num_verified_pairs`` counts pairs with at least one inlier
    match (COLMAP's own counter, kept as ``num_geometry_rows``, also counts failed ones)."""
    with pycolmap.Database.open(str(database_path)) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
        return {"num_images": db.num_images(), "num_cameras": db.num_cameras(),
                "num_keypoints": db.num_keypoints(),
                "num_matched_pairs": db.num_matched_image_pairs(),
                "num_matches": db.num_matches(),
                "num_verified_pairs": int(sum(1 for n in inliers if n > 0)),
                "num_geometry_rows": db.num_verified_image_pairs(),
                "num_inlier_matches": db.num_inlier_matches()}


def verified_pairs(database_path: str | Path, min_inliers: int = 1) -> dict[tuple[str, str], int]:
    """``{(name0, name1): inlier matches}`` of the pairs the database's verification kept with
    at least ``min_inliers`` inliers (names in sorted order within a pair)."""
    with pycolmap.Database.open(str(database_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    out = {}
    for pair_id, n in zip(pair_ids, inliers):
        if n >= max(min_inliers, 1):
            a, b = (names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
            out[(a, b) if a < b else (b, a)] = int(n)
    return out


def image_and_camera_ids(database_path: str | Path) -> dict[str, tuple[int, int]]:
    """{image name: (image_id, camera_id)} of a COLMAP database (e.g. hloc's ``aachen.db``, whose
    ids a converted reference model keeps)."""
    database_path = Path(database_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"COLMAP database does not exist: {database_path}")
    with pycolmap.Database.open(str(database_path)) as db:
        return {im.name: (int(im.image_id), int(im.camera_id)) for im in db.read_all_images()}
