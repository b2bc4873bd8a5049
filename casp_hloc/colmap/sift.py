"""COLMAP's CPU SIFT, keypoints moved to the hloc convention."""
from __future__ import annotations

import numpy as np
import pycolmap

from ..utils.pixels import colmap_to_hloc
from .version import colmap_logging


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
