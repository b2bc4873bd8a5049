"""The ONLY module of casp_hloc that imports pycolmap (tested against pycolmap 4.2.1).

Everything else in the package talks to COLMAP through the plain-numpy functions here:
cameras are dicts ``{"model": str, "width": int, "height": int, "params": (P,) float64}``
(COLMAP model names and parameter orders), poses are ``cam_from_world`` ``(R (3,3), t (3,))``
numpy arrays, models are read into :class:`SfMModel`.

Pixel convention: every keypoint argument and every 2D coordinate returned by this module
is in the **hloc convention** (pixel centres at integer coordinates); the +0.5 shift to
COLMAP's convention is applied here, in exactly one place (:func:`_to_colmap`), via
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
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
from collections import OrderedDict, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np
import pycolmap

from .utils.pixels import colmap_to_hloc, hloc_to_colmap

logger = logging.getLogger("casp_hloc")

TESTED_PYCOLMAP = ("4.0", "5.0")  # [min, max) range tested; 4.2.1 pinned in CI
CAMERA_MODES = ("auto", "single", "per_folder", "per_image")
INVALID_ID = -1


def check_version() -> None:
    """Log a warning (on every call) if the installed pycolmap is outside the tested range."""
    v = tuple(int(x) for x in pycolmap.__version__.split(".")[:2])
    lo = tuple(int(x) for x in TESTED_PYCOLMAP[0].split("."))
    hi = tuple(int(x) for x in TESTED_PYCOLMAP[1].split("."))
    if not (lo <= v < hi):
        logger.warning("pycolmap %s is outside the tested range [%s, %s)",
                       pycolmap.__version__, *TESTED_PYCOLMAP)


# ----------------------------------------------------------------------------- logging
@contextlib.contextmanager
def colmap_logging(verbose: bool = False) -> Iterator[None]:
    """Silence COLMAP (glog) output unless ``verbose``. Restores the previous verbosity on
    exit, but leaves ``logtostderr`` on: with it off, glog writes log files into the system
    temp dir (one set per process), which nobody wants from a library."""
    lg = pycolmap.logging
    old = (lg.minloglevel, lg.stderrthreshold)
    lg.logtostderr = True
    lg.minloglevel = 0 if verbose else 2
    lg.stderrthreshold = 0 if verbose else 2
    try:
        yield
    finally:
        lg.minloglevel, lg.stderrthreshold = old


def _seed(seed: int | None) -> None:
    if seed is not None:
        pycolmap.set_random_seed(int(seed))


# ----------------------------------------------------------------------------- cameras, poses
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
    return {"model": cam.model_name, "width": int(cam.width), "height": int(cam.height),
            "params": np.asarray(cam.params, np.float64).copy()}


def _rigid(R, t) -> "pycolmap.Rigid3d":
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)),
                            np.asarray(t, np.float64).reshape(3))


def _pose(T: "pycolmap.Rigid3d") -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(T.rotation.matrix()), np.asarray(T.translation).copy()


def _to_colmap(xy: np.ndarray) -> np.ndarray:
    """The one +0.5 shift: hloc-convention (N,2) -> COLMAP-convention float64."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return hloc_to_colmap(xy)


def normalize_points(camera: Mapping, xy: np.ndarray) -> np.ndarray:
    """hloc-convention pixels (N,2) -> normalised image-plane coordinates (N,2) (undistorted)."""
    cam = make_camera(camera)
    if len(xy) == 0:
        return np.zeros((0, 2))
    return np.asarray(cam.cam_from_img(_to_colmap(xy)))


# ----------------------------------------------------------------------------- models
@dataclass
class ImageData:
    """One image of a model. ``R, t``: cam_from_world (None if unregistered);
    ``xys`` (N,2) hloc-convention keypoints (empty unless read with ``with_xys``);
    ``point3D_ids`` (N,) int64, -1 = none."""
    image_id: int
    name: str
    camera_id: int
    R: np.ndarray | None
    t: np.ndarray | None
    xys: np.ndarray
    point3D_ids: np.ndarray

    @property
    def registered(self) -> bool:
        return self.R is not None

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass
class SfMModel:
    """A COLMAP model as plain numpy: ``cameras`` {id: camera dict}, ``images`` {id: ImageData},
    3D points as parallel arrays ``point3D_ids`` (P,), ``xyz`` (P,3), ``errors`` (P,),
    ``track_lengths`` (P,), ``colors`` (P,3) uint8 RGB."""
    path: Path | None
    cameras: dict[int, dict]
    images: dict[int, ImageData]
    point3D_ids: np.ndarray
    xyz: np.ndarray
    errors: np.ndarray
    track_lengths: np.ndarray
    colors: np.ndarray | None = None
    _order: np.ndarray | None = field(default=None, repr=False)

    def name_to_id(self) -> dict[str, int]:
        return {im.name: i for i, im in self.images.items()}

    def image_by_name(self, name: str) -> ImageData | None:
        for im in self.images.values():
            if im.name == name:
                return im
        return None

    def lookup_xyz(self, ids: np.ndarray) -> np.ndarray:
        """xyz (N,3) of 3D point ids (N,); raises KeyError on unknown ids."""
        if self._order is None:
            self._order = np.argsort(self.point3D_ids)
        ids = np.asarray(ids, np.int64)
        sorted_ids = self.point3D_ids[self._order]
        pos = np.searchsorted(sorted_ids, ids)
        pos = np.clip(pos, 0, max(0, len(sorted_ids) - 1))
        if len(ids) and (len(sorted_ids) == 0 or not np.all(sorted_ids[pos] == ids)):
            raise KeyError("Unknown 3D point ids")
        return self.xyz[self._order[pos]]


def read_model(path: str | Path, with_points2D: bool = True, with_xys: bool = False) -> SfMModel:
    """Read a COLMAP model directory (binary or text; legacy 3-file models too).

    ``with_points2D``: per-image ``point3D_ids``; ``with_xys``: also the keypoint positions
    (hloc convention), which costs a Python loop over every 2D point."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"COLMAP model directory does not exist: {path}")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except ValueError as e:
        raise ValueError(f"Cannot read a COLMAP model from {path}: {e}") from None
    return _model_from_rec(rec, path, with_points2D, with_xys)


def _model_from_rec(rec, path, with_points2D=True, with_xys=False) -> SfMModel:
    cameras = {cid: camera_to_dict(c) for cid, c in rec.cameras.items()}
    images = {}
    for iid, im in rec.images.items():
        R = t = None
        if im.has_pose:
            R, t = _pose(im.cam_from_world())
        xys, ids = np.zeros((0, 2)), np.zeros((0,), np.int64)
        if with_points2D and im.num_points2D():
            ids = np.full(im.num_points2D(), INVALID_ID, np.int64)
            obs_idx = np.asarray(im.get_observation_point2D_idxs(), np.int64)
            if len(obs_idx):  # only observed points are visited in Python (fast for big models)
                ids[obs_idx] = [p.point3D_id for p in im.get_observation_points2D()]
            if with_xys:
                xys = colmap_to_hloc(np.array([p.xy for p in im.points2D], np.float64))
        images[iid] = ImageData(iid, im.name, im.camera_id, R, t, xys, ids)
    n = rec.num_points3D()
    pids = np.empty(n, np.int64)
    xyz = np.empty((n, 3))
    err = np.empty(n)
    tl = np.empty(n, np.int64)
    col = np.empty((n, 3), np.uint8)
    for k, (pid, p) in enumerate(rec.points3D.items()):
        pids[k], xyz[k], err[k], tl[k], col[k] = pid, p.xyz, p.error, p.track.length(), p.color
    return SfMModel(Path(path) if path else None, cameras, images, pids, xyz, err, tl, col)


def write_model(output_dir: str | Path, cameras: Mapping[int, Mapping],
                images: Iterable[tuple[int, str, int, np.ndarray, np.ndarray]],
                text: bool = False) -> Path:
    """Write a model without 3D points from known poses (e.g. a reference for
    triangulation): ``cameras`` {camera_id: camera dict}; ``images`` rows
    ``(image_id, name, camera_id, R, t)`` with cam_from_world R (3,3), t (3,)."""
    rec = pycolmap.Reconstruction()
    for cid, cam in cameras.items():
        rec.add_camera_with_trivial_rig(make_camera(cam, cid))
    seen = set()
    for image_id, name, camera_id, R, t in images:
        if camera_id not in cameras:
            raise ValueError(f"Image '{name}' refers to unknown camera {camera_id}")
        if name in seen:
            raise ValueError(f"Duplicate image name '{name}'")
        seen.add(name)
        image = pycolmap.Image(name=str(name), camera_id=int(camera_id), image_id=int(image_id))
        rec.add_image_with_trivial_frame(image, _rigid(R, t))
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write)(str(output_dir))
    return output_dir


def model_stats(model: str | Path | SfMModel) -> dict:
    """Summary numbers of a model: images, registered images, points, observations,
    mean track length, mean reprojection error (px)."""
    m = read_model(model, with_points2D=False) if not isinstance(model, SfMModel) else model
    n_obs = int(m.track_lengths.sum())
    return {
        "num_images": len(m.images),
        "num_reg_images": sum(im.registered for im in m.images.values()),
        "num_cameras": len(m.cameras),
        "num_points3D": int(len(m.point3D_ids)),
        "num_observations": n_obs,
        "mean_track_length": float(m.track_lengths.mean()) if len(m.track_lengths) else 0.0,
        "mean_reprojection_error": float(m.errors.mean()) if len(m.errors) else 0.0,
    }


def covisibility(model: SfMModel, image_ids: Iterable[int] | None = None
                 ) -> dict[int, dict[int, int]]:
    """For each image (or those in ``image_ids``): {other_image_id: number of shared 3D points}."""
    obs: dict[int, set] = {}
    for iid, im in model.images.items():
        ids = im.point3D_ids
        obs[iid] = set(ids[ids != INVALID_ID].tolist())
    point_to_images: dict[int, list[int]] = defaultdict(list)
    for iid, pts in obs.items():
        for p in pts:
            point_to_images[p].append(iid)
    wanted = list(model.images) if image_ids is None else list(image_ids)
    out = {}
    for iid in wanted:
        counts: dict[int, int] = defaultdict(int)
        for p in obs.get(iid, ()):
            for j in point_to_images[p]:
                if j != iid:
                    counts[j] += 1
        out[iid] = dict(counts)
    return out


# ----------------------------------------------------------------------------- database
def _remove_db(path: Path) -> None:
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(path) + suffix)
        if p.exists():
            p.unlink()


def create_database_from_model(model_dir: str | Path, database_path: str | Path) -> dict[str, int]:
    """(Re)create ``database_path`` mirroring the model's camera, rig, frame and image ids
    (what ``triangulate_points`` needs). Returns {image name: image_id}."""
    database_path = Path(database_path)
    rec = pycolmap.Reconstruction(str(model_dir))
    _remove_db(database_path)
    database_path.parent.mkdir(parents=True, exist_ok=True)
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


def create_database_with_cameras(database_path: str | Path, images: Iterable[tuple[str, Mapping]],
                                 single_camera: bool = False) -> dict[str, int]:
    """(Re)create a database with known intrinsics: rows ``(name, camera dict)``; one camera
    per image unless ``single_camera`` (then all camera dicts must agree). Cameras are
    flagged as having a prior focal length. Returns {name: image_id}."""
    database_path = Path(database_path)
    _remove_db(database_path)
    database_path.parent.mkdir(parents=True, exist_ok=True)
    out = {}
    with pycolmap.Database.open(str(database_path)) as db:
        shared_id, shared = None, None
        for name, cam in images:
            if name in out:
                raise ValueError(f"Duplicate image name '{name}'")
            c = make_camera(cam)
            c.has_prior_focal_length = True
            if single_camera and shared_id is not None:
                if (c.model_name, c.width, c.height, list(c.params)) != shared:
                    raise ValueError(f"single_camera: '{name}' has different intrinsics than "
                                     "the first image")
                cid = shared_id
            else:
                cid = db.write_camera(c)
                shared_id, shared = cid, (c.model_name, c.width, c.height, list(c.params))
            out[name] = db.write_image(pycolmap.Image(name=str(name), camera_id=cid))
    return out


def import_images(database_path: str | Path, image_dir: str | Path, image_names: list[str],
                  camera_mode: str = "auto", camera_model: str = "SIMPLE_RADIAL",
                  camera_params: str | None = None, verbose: bool = False) -> dict[str, int]:
    """(Re)create the database and import ``image_names`` (relative to ``image_dir``) with
    COLMAP's image reader (EXIF focal prior or 1.2*max(W,H)). ``camera_mode``: auto |
    single | per_folder | per_image; ``camera_params``: e.g. "f,cx,cy,k" (COLMAP
    convention). Returns {name: image_id}; raises if an image could not be imported."""
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got '{camera_mode}'")
    if camera_model not in pycolmap.CameraModelId.__members__:
        raise ValueError(f"Unknown COLMAP camera model '{camera_model}'")
    database_path = Path(database_path)
    _remove_db(database_path)
    database_path.parent.mkdir(parents=True, exist_ok=True)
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
                db.write_keypoints(name_to_id[name], _to_colmap(kp).astype(np.float32))
                n += 1
    return n


def _config(name: str):
    try:
        return getattr(pycolmap.TwoViewGeometryConfiguration, name.upper())
    except AttributeError:
        raise ValueError(f"Unknown two-view geometry configuration '{name}'") from None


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
                for n in (n0, n1):
                    if n not in name_to_id:
                        raise ValueError(f"Pair ({n0}, {n1}): image '{n}' is not in the database")
                i0, i1 = name_to_id[n0], name_to_id[n1]
                if i0 == i1:
                    raise ValueError(f"Pair ({n0}, {n1}) matches an image with itself")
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
                    db.write_two_view_geometry(i0, i1, _geometry(m, cfg))
                stats["pairs"] += 1
                stats["matches"] += len(m)
    return stats


def _geometry(inliers: np.ndarray, config) -> "pycolmap.TwoViewGeometry":
    tvg = pycolmap.TwoViewGeometry()
    tvg.inlier_matches = np.asarray(inliers, np.uint32).reshape(-1, 2)
    tvg.config = config  # never UNDEFINED: pycolmap 4.2 ignores those
    return tvg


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


def database_cameras(database_path: str | Path) -> dict[str, dict]:
    """{image name: camera dict} from a database."""
    with pycolmap.Database.open(str(database_path)) as db:
        cams = {c.camera_id: camera_to_dict(c) for c in db.read_all_cameras()}
        return {im.name: cams[im.camera_id] for im in db.read_all_images()}


def verify_matches(database_path: str | Path, pairs_path: str | Path, max_error: float = 4.0,
                   min_num_inliers: int = 15, max_num_trials: int = 20000,
                   min_inlier_ratio: float = 0.1, seed: int | None = 0,
                   verbose: bool = False) -> dict:
    """COLMAP RANSAC verification (E/F/H) of the imported matches of the pairs in
    ``pairs_path`` (pairs already verified are left alone). Returns database counts."""
    opts = {"min_num_inliers": int(min_num_inliers),
            "ransac": {"max_error": float(max_error), "max_num_trials": int(max_num_trials),
                       "min_inlier_ratio": float(min_inlier_ratio)}}
    if seed is not None:
        opts["ransac"]["random_seed"] = int(seed)
    _seed(seed)
    with colmap_logging(verbose):
        pycolmap.verify_matches(str(database_path), str(pairs_path), options=opts)
    return database_stats(database_path)


def verify_with_known_poses(database_path: str | Path, model_dir: str | Path,
                            max_error: float = 4.0,
                            pairs: Iterable[tuple[str, str]] | None = None,
                            cache_size: int = 256) -> dict:
    """Known-pose epipolar filter: a match is an inlier if both symmetric point-to-epipolar-
    line distances (normalised plane) are below ``max_error`` pixels converted per camera.

    ``pairs`` (image names) are streamed one at a time (default: every matched pair of the
    database, loaded at once: fine for small sets). The database keypoints (COLMAP
    convention, i.e. already +0.5) are normalised with each camera's own model, so both
    sides use one pixel convention. Writes CALIBRATED two-view geometries (replacing
    existing ones); returns per-pair inlier-ratio stats."""
    rec = pycolmap.Reconstruction(str(model_dir))
    cfg = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    name_to_id = {im.name: iid for iid, im in rec.images.items()}
    ratios = []
    kept = total = 0
    with pycolmap.Database.open(str(database_path)) as db:
        cache: OrderedDict[int, np.ndarray] = OrderedDict()

        def normalized(iid):
            if iid in cache:
                cache.move_to_end(iid)
                return cache[iid]
            cam = rec.cameras[rec.images[iid].camera_id]
            kp = db.read_keypoints(iid)[:, :2].astype(np.float64)
            cache[iid] = np.asarray(cam.cam_from_img(kp)) if len(kp) else np.zeros((0, 2))
            if len(cache) > cache_size:
                cache.popitem(last=False)
            return cache[iid]

        def id_pairs():
            if pairs is None:
                pair_ids, all_matches = db.read_all_matches()
                for pid, m in zip(pair_ids, all_matches):
                    yield (*pycolmap.pair_id_to_image_pair(pid), m)
                return
            seen = set()
            for n0, n1 in pairs:
                for n in (n0, n1):
                    if n not in name_to_id:
                        raise ValueError(f"Pair ({n0}, {n1}): '{n}' is not in the model "
                                         f"{model_dir}")
                i0, i1 = sorted((name_to_id[n0], name_to_id[n1]))
                if (i0, i1) in seen or not db.exists_matches(i0, i1):
                    continue
                seen.add((i0, i1))
                yield i0, i1, db.read_matches(i0, i1)

        with pycolmap.DatabaseTransaction(db):
            for i0, i1, m in id_pairs():
                m = np.asarray(m).reshape(-1, 2)
                if i0 not in rec.images or i1 not in rec.images:
                    raise ValueError(f"Database pair ({i0}, {i1}) refers to images not in "
                                     f"{model_dir}")
                im0, im1 = rec.images[i0], rec.images[i1]
                if db.exists_two_view_geometry(i0, i1):
                    db.delete_two_view_geometry(i0, i1)
                if len(m) == 0:
                    continue
                T = im1.cam_from_world() * im0.cam_from_world().inverse()
                E = np.asarray(pycolmap.essential_matrix_from_pose(T))
                x0 = np.c_[normalized(i0)[m[:, 0]], np.ones(len(m))]
                x1 = np.c_[normalized(i1)[m[:, 1]], np.ones(len(m))]
                l1 = x0 @ E.T  # epipolar lines in image 1
                l0 = x1 @ E    # epipolar lines in image 0
                num = np.abs(np.sum(x1 * l1, 1))
                d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
                d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
                thr0 = rec.cameras[im0.camera_id].cam_from_img_threshold(max_error)
                thr1 = rec.cameras[im1.camera_id].cam_from_img_threshold(max_error)
                inl = (d0 <= thr0) & (d1 <= thr1)
                ratios.append(float(inl.mean()))
                kept += int(inl.sum())
                total += len(m)
                db.write_two_view_geometry(i0, i1, _geometry(m[inl], cfg))
    r = np.array(ratios) if ratios else np.zeros(0)
    stats = {"pairs": len(ratios), "matches": total, "inliers": kept,
             "mean_inlier_ratio": float(r.mean()) if len(r) else 0.0,
             "median_inlier_ratio": float(np.median(r)) if len(r) else 0.0,
             "min_inlier_ratio": float(r.min()) if len(r) else 0.0,
             "max_inlier_ratio": float(r.max()) if len(r) else 0.0}
    logger.info("Known-pose verification: %d/%d matches kept over %d pairs, the others farther "
                "than %g px from their epipolar lines (inlier ratio mean %.3f, median %.3f, "
                "min %.3f, max %.3f)", kept, total, stats["pairs"], max_error,
                stats["mean_inlier_ratio"], stats["median_inlier_ratio"],
                stats["min_inlier_ratio"], stats["max_inlier_ratio"])
    return stats


# ----------------------------------------------------------------------------- reconstruction
def _pipeline_options(options: Mapping | None, num_threads: int, seed: int | None) -> dict:
    opts: dict = {"num_threads": int(num_threads)}
    if seed is not None:
        opts.update({"random_seed": int(seed), "mapper": {"random_seed": int(seed)},
                     "triangulation": {"random_seed": int(seed)}})
    for k, v in (options or {}).items():
        if isinstance(v, Mapping) and isinstance(opts.get(k), Mapping):
            opts[k] = {**opts[k], **v}
        else:
            opts[k] = v
    try:
        pycolmap.IncrementalPipelineOptions(opts)
    except Exception as e:  # pycolmap raises TypeError on unknown keys
        raise ValueError(f"Invalid COLMAP IncrementalPipelineOptions {dict(options or {})}: "
                         f"{e}") from None
    return opts


def triangulate_points(model_dir: str | Path, database_path: str | Path, output_dir: str | Path,
                       image_dir: str | Path | None = None, options: Mapping | None = None,
                       refine_intrinsics: bool = False, num_threads: int = -1,
                       seed: int | None = 0, verbose: bool = False) -> Path:
    """Triangulate the verified matches of ``database_path`` with the fixed poses of the
    reference ``model_dir`` (ids must mirror, see :func:`create_database_from_model`);
    write the model (binary) into ``output_dir``. ``options``: IncrementalPipelineOptions."""
    opts = _pipeline_options(options, num_threads, seed)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction(str(model_dir))
    _seed(seed)
    with colmap_logging(verbose):
        pycolmap.triangulate_points(rec, str(database_path), str(image_dir or output_dir),
                                    str(output_dir), clear_points=True, options=opts,
                                    refine_intrinsics=refine_intrinsics)
    return output_dir


@contextlib.contextmanager
def captured_log(path: str | Path, verbose: bool = False) -> Iterator[int]:
    """Write everything COLMAP (glog, INFO and up) prints during the block into ``path``, by
    pointing the process' stderr (fd 2) at the file; ``verbose`` also copies the file to the
    real stderr afterwards. Yields a duplicate of the real stderr's file descriptor (valid
    inside the block) for output that must still reach the terminal (progress bars).
    Anything else the process writes to fd 2 meanwhile lands in the file too."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lg = pycolmap.logging
    old = (lg.minloglevel, lg.stderrthreshold)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "wb") as fh:
        lg.logtostderr = True
        lg.minloglevel = 0
        lg.stderrthreshold = 0
        os.dup2(fh.fileno(), 2)
        try:
            yield saved
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            lg.minloglevel, lg.stderrthreshold = old
    if verbose:
        sys.stderr.write(path.read_text(errors="replace"))
        sys.stderr.flush()


_LOG_EVENTS = {
    "initial_pairs_tried": "Registering initial image pair",
    "no_initial_pair": "Discarding reconstruction due to no initial pair",
    "bad_initial_pair": "Discarding reconstruction due to bad initial pair",
    "too_small": "Discarding reconstruction due to insufficient size",
    "kept": "Keeping successful reconstruction",
    "relaxations": "Relaxing the initialization constraints",
    "failed_registrations": "Could not register, trying another image",
    "no_images_with_matches": "No images with matches found in the database",
    "no_model": "Failed to create any sparse model",
}


def mapping_log_summary(path: str | Path) -> dict:
    """Counts of what COLMAP's incremental mapper reported in a log written by
    :func:`captured_log` (keys of ``_LOG_EVENTS``), plus its warning/error messages."""
    counts = dict.fromkeys(_LOG_EVENTS, 0)
    problems: list[str] = []
    path = Path(path)
    if path.is_file():
        with open(path, errors="replace") as fh:
            for line in fh:
                for key, text in _LOG_EVENTS.items():
                    if text in line:
                        counts[key] += 1
                if line[:1] in ("W", "E") and "] " in line:
                    msg = line.split("] ", 1)[1].strip()
                    if msg not in problems:
                        problems.append(msg)
    counts["messages"] = problems[:20]
    return counts


def mapping_failure_reason(summary: Mapping, options: Mapping | None = None) -> str:
    """COLMAP's reason (from :func:`mapping_log_summary`) why a mapping run built no model, or
    no large one, in words, with the thresholds involved (``options``: the mapper options)."""
    m = dict((options or {}).get("mapper", {}))
    tri = dict((options or {}).get("triangulation", {}))
    inl = m.get("init_min_num_inliers", 100)
    ang = m.get("init_min_tri_angle", 16.0)
    pose = m.get("abs_pose_min_num_inliers", 30)
    parts = []
    if summary.get("no_images_with_matches"):
        parts.append(f"no image has {options.get('min_num_matches', 15) if options else 15} or "
                     "more verified matches with another (mapper.min_num_matches)")
    if summary.get("bad_initial_pair"):
        two_view = (" (two-view tracks were ignored: triangulation.ignore_two_view_tracks; with "
                    "2 images every track is two-view)" if tri.get("ignore_two_view_tracks", True)
                    else "")
        parts.append(f"{summary['bad_initial_pair']} initial pair(s) were tried and rejected as "
                     f"'bad initial pair': after triangulating the pair (points need a "
                     f"triangulation angle >= mapper.init_min_tri_angle={ang:g} deg, halved by "
                     f"COLMAP's relaxations) and bundle adjustment, fewer than "
                     f"mapper.abs_pose_min_num_inliers={pose} points were left{two_view}")
    if summary.get("no_initial_pair") and not summary.get("initial_pairs_tried"):
        parts.append(f"no initial image pair passed mapper.init_min_num_inliers={inl} verified "
                     f"inliers and a median triangulation angle >= mapper.init_min_tri_angle="
                     f"{ang:g} deg (COLMAP relaxed both by half, twice)")
    if summary.get("too_small"):
        parts.append(f"{summary['too_small']} model(s) were discarded as smaller than "
                     "min_model_size")
    if summary.get("failed_registrations"):
        parts.append(f"{summary['failed_registrations']} image registration(s) failed (fewer "
                     f"than mapper.abs_pose_min_num_inliers={pose} PnP inliers within "
                     f"mapper.abs_pose_max_error={m.get('abs_pose_max_error', 12.0):g} px)")
    if not parts:
        parts.append("COLMAP reported no reason")
    return "; ".join(parts)


def incremental_mapping(database_path: str | Path, output_dir: str | Path,
                        image_dir: str | Path | None = None, options: Mapping | None = None,
                        image_names: list[str] | None = None, num_threads: int = 1,
                        seed: int | None = 0, verbose: bool = False,
                        progress: bool = False) -> list[tuple[Path, dict]]:
    """COLMAP incremental mapping. Writes each model to ``output_dir/<k>/`` and COLMAP's log
    to ``output_dir/colmap.log`` (see :func:`mapping_log_summary`); returns
    ``[(model_dir, model_stats)]`` sorted by registered images (largest first); an empty
    list means no model could be built (COLMAP's silent failure made explicit).

    With a ``seed`` and ``num_threads=1`` the result is a function of the database and the
    options only (identical run after run); more threads make COLMAP's multi-threaded parts
    (bundle adjustment, RANSAC) free to order their work differently."""
    opts = _pipeline_options(options, num_threads, seed)
    if image_names:
        opts["image_names"] = list(image_names)
    output_dir = Path(output_dir)
    if output_dir.exists():
        shutil.rmtree(output_dir)
    output_dir.mkdir(parents=True)
    num_images = 0
    if progress:
        with pycolmap.Database.open(str(database_path)) as db:
            num_images = db.num_images()
    _seed(seed)
    with captured_log(output_dir / "colmap.log", verbose) as stderr_fd:
        bar = stream = None
        kwargs = {}
        if progress:
            from tqdm import tqdm
            stream = os.fdopen(os.dup(stderr_fd), "w")
            bar = tqdm(total=num_images, desc="Mapping", unit="image", file=stream)
            kwargs["initial_image_pair_callback"] = lambda: bar.update(2)
            kwargs["next_image_callback"] = lambda: bar.update(1)
        try:
            models = pycolmap.incremental_mapping(str(database_path), str(image_dir or output_dir),
                                                  str(output_dir), options=opts, **kwargs)
        finally:
            if bar is not None:
                bar.close()
                stream.close()
    out = []
    for idx, rec in models.items():
        d = output_dir / str(idx)
        d.mkdir(exist_ok=True)
        rec.write(str(d))
        out.append((d, model_stats(_model_from_rec(rec, d, with_points2D=False))))
    out.sort(key=lambda x: (-x[1]["num_reg_images"], -x[1]["num_points3D"], str(x[0])))
    return out


# ----------------------------------------------------------------------------- localization
def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: Mapping,
                           max_error: float = 12.0, min_inlier_ratio: float = 0.1,
                           refine_focal_length: bool = False, refine_extra_params: bool = False,
                           seed: int | None = 0, return_covariance: bool = False,
                           estimate_focal_length: bool = False) -> dict | None:
    """LO-RANSAC P3P + refinement (``pycolmap.estimate_and_refine_absolute_pose``).

    ``points2D`` (N,2) hloc-convention pixels (+0.5 applied here), ``points3D`` (N,3),
    ``camera`` dict (not modified). Returns None when fewer than 3 correspondences or no
    model is found, else ``{"R", "t"(cam_from_world), "qvec" (wxyz), "num_inliers",
    "inlier_mask" (N,) bool, "camera" (refined copy)}`` (+ "covariance" (6,6)). The caller
    applies its own minimum-inlier rule. ``estimate_focal_length``: P4Pf (the camera's focal
    length is only the start; the estimate is in the returned "camera")."""
    p2d = _to_colmap(points2D)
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
    R, t = _pose(ret["cam_from_world"])
    out = {"R": R, "t": t, "qvec": np.asarray(ret["cam_from_world"].rotation.quat)[[3, 0, 1, 2]],
           "num_inliers": int(ret["num_inliers"]),
           "inlier_mask": np.asarray(ret["inlier_mask"], bool), "camera": camera_to_dict(cam)}
    if return_covariance:
        out["covariance"] = np.asarray(ret["covariance"])
    return out


# ----------------------------------------------------------------------------- SIFT
def sift_extractor(max_num_features: int = 4096, max_num_orientations: int = 1,
                   peak_threshold: float | None = None, num_threads: int = 1):
    """A COLMAP SIFT extractor (CPU): returns ``extract(gray (H,W) uint8) -> (keypoints (K,2)
    float32 hloc convention, scales (K,) float32, descriptors (K,128) uint8)``. COLMAP's
    keypoints (top-left pixel corner at 0) are shifted by -0.5 here, the one place SIFT
    keypoints enter the hloc convention."""
    opts = pycolmap.FeatureExtractionOptions(num_threads=int(num_threads), use_gpu=False)
    opts.sift.max_num_features = int(max_num_features)
    opts.sift.max_num_orientations = int(max_num_orientations)
    if peak_threshold is not None:
        opts.sift.peak_threshold = float(peak_threshold)
    with colmap_logging(False):
        ext = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)

    def extract(gray: np.ndarray):
        gray = np.ascontiguousarray(gray, np.uint8)
        if gray.ndim != 2:
            raise ValueError(f"SIFT needs a (H, W) grey image, got shape {gray.shape}")
        with colmap_logging(False):
            kps, desc = ext.extract_from_uint8_array(gray)
        mat = np.asarray(pycolmap.keypoints_to_matrix(kps), np.float64).reshape(-1, 4)
        xy = colmap_to_hloc(mat[:, :2]).astype(np.float32)
        d = np.asarray(desc.data, np.uint8).reshape(-1, 128)
        return xy, mat[:, 2].astype(np.float32), d

    return extract
