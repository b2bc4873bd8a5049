"""Two-view verification of imported matches: COLMAP's RANSAC (E/F/H) or, with known poses,
an epipolar filter that writes CALIBRATED geometries."""
from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pycolmap

from .database import database_stats, two_view_geometry
from .version import colmap_logging, set_seed

logger = logging.getLogger("casp_hloc")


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
    set_seed(seed)
    with colmap_logging(verbose):
        pycolmap.verify_matches(str(database_path), str(pairs_path), options=opts)
    return database_stats(database_path)


def epipolar_inliers(x0: np.ndarray, x1: np.ndarray, E: np.ndarray, thr0: float, thr1: float
                     ) -> np.ndarray:
    """(M,) bool: matched normalised points ``x0``, ``x1`` (M,2) whose distances to their
    epipolar lines under the essential matrix ``E`` (x1^T E x0 = 0) are within ``thr0`` in
    image 0 and ``thr1`` in image 1 (normalised-plane units)."""
    x0 = np.c_[x0, np.ones(len(x0))]
    x1 = np.c_[x1, np.ones(len(x1))]
    l1 = x0 @ E.T  # epipolar lines in image 1
    l0 = x1 @ E    # epipolar lines in image 0
    num = np.abs(np.sum(x1 * l1, 1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return (d0 <= thr0) & (d1 <= thr1)


class KnownPoses:
    """The reference model's poses and cameras, and the database keypoints of its images
    normalised with their own camera (COLMAP convention on both sides); the normalised
    keypoints of the last ``cache_size`` images used are kept."""

    def __init__(self, rec: "pycolmap.Reconstruction", model_dir: str | Path,
                 db: "pycolmap.Database", cache_size: int = 256):
        self.rec, self.model_dir, self.db, self.cache_size = rec, model_dir, db, cache_size
        self.name_to_id = {im.name: iid for iid, im in rec.images.items()}
        self._normalized: OrderedDict[int, np.ndarray] = OrderedDict()

    def image_id(self, name: str, pair: tuple[str, str]) -> int:
        if name not in self.name_to_id:
            raise ValueError(f"Pair ({pair[0]}, {pair[1]}): '{name}' is not in the model "
                             f"{self.model_dir}")
        return self.name_to_id[name]

    def check_pair(self, i0: int, i1: int) -> None:
        if i0 not in self.rec.images or i1 not in self.rec.images:
            raise ValueError(f"Database pair ({i0}, {i1}) refers to images not in "
                             f"{self.model_dir}")

    def normalized(self, iid: int) -> np.ndarray:
        """(K,2) normalised image-plane keypoints of image ``iid``."""
        cache = self._normalized
        if iid in cache:
            cache.move_to_end(iid)
            return cache[iid]
        cam = self.rec.cameras[self.rec.images[iid].camera_id]
        kp = self.db.read_keypoints(iid)[:, :2].astype(np.float64)
        cache[iid] = np.asarray(cam.cam_from_img(kp)) if len(kp) else np.zeros((0, 2))
        if len(cache) > self.cache_size:
            cache.popitem(last=False)
        return cache[iid]

    def inliers(self, i0: int, i1: int, matches: np.ndarray, max_error: float) -> np.ndarray:
        """(M,) bool: the matches (M,2) within ``max_error`` pixels (converted per camera) of
        their epipolar lines in both images."""
        im0, im1 = self.rec.images[i0], self.rec.images[i1]
        T = im1.cam_from_world() * im0.cam_from_world().inverse()
        E = np.asarray(pycolmap.essential_matrix_from_pose(T))
        x0 = self.normalized(i0)[matches[:, 0]]
        x1 = self.normalized(i1)[matches[:, 1]]
        thr0 = self.rec.cameras[im0.camera_id].cam_from_img_threshold(max_error)
        thr1 = self.rec.cameras[im1.camera_id].cam_from_img_threshold(max_error)
        return epipolar_inliers(x0, x1, E, thr0, thr1)


def _matched_pairs(db: "pycolmap.Database", poses: KnownPoses,
                   pairs: Iterable[tuple[str, str]] | None
                   ) -> Iterator[tuple[int, int, np.ndarray]]:
    """``(image_id0, image_id1, matches)`` of every matched pair of the database (read at
    once), or of the matched ones among ``pairs`` (names, streamed; each pair once)."""
    if pairs is None:
        pair_ids, all_matches = db.read_all_matches()
        for pid, m in zip(pair_ids, all_matches):
            yield (*pycolmap.pair_id_to_image_pair(pid), m)
        return
    seen = set()
    for n0, n1 in pairs:
        ids = [poses.image_id(n, (n0, n1)) for n in (n0, n1)]
        i0, i1 = sorted(ids)
        if (i0, i1) in seen or not db.exists_matches(i0, i1):
            continue
        seen.add((i0, i1))
        yield i0, i1, db.read_matches(i0, i1)


def _ratio_stats(ratios: list[float], kept: int, total: int) -> dict:
    r = np.array(ratios) if ratios else np.zeros(0)
    return {"pairs": len(ratios), "matches": total, "inliers": kept,
            "mean_inlier_ratio": float(r.mean()) if len(r) else 0.0,
            "median_inlier_ratio": float(np.median(r)) if len(r) else 0.0,
            "min_inlier_ratio": float(r.min()) if len(r) else 0.0,
            "max_inlier_ratio": float(r.max()) if len(r) else 0.0}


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
    ratios = []
    kept = total = 0
    with pycolmap.Database.open(str(database_path)) as db:
        poses = KnownPoses(rec, model_dir, db, cache_size)
        with pycolmap.DatabaseTransaction(db):
            for i0, i1, m in _matched_pairs(db, poses, pairs):
                m = np.asarray(m).reshape(-1, 2)
                poses.check_pair(i0, i1)
                if db.exists_two_view_geometry(i0, i1):
                    db.delete_two_view_geometry(i0, i1)
                if len(m) == 0:
                    continue
                inl = poses.inliers(i0, i1, m, max_error)
                ratios.append(float(inl.mean()))
                kept += int(inl.sum())
                total += len(m)
                db.write_two_view_geometry(i0, i1, two_view_geometry(m[inl], cfg))
    stats = _ratio_stats(ratios, kept, total)
    logger.info("Known-pose verification: %d/%d matches kept over %d pairs, the others farther "
                "than %g px from their epipolar lines (inlier ratio mean %.3f, median %.3f, "
                "min %.3f, max %.3f)", kept, total, stats["pairs"], max_error,
                stats["mean_inlier_ratio"], stats["median_inlier_ratio"],
                stats["min_inlier_ratio"], stats["max_inlier_ratio"])
    return stats
