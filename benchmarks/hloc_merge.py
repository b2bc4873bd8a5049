"""hloc ``match_dense``-style keypoint aggregation: the comparison baseline of
:mod:`casp_hloc.merge_keypoints` (used by bench_match_pairs.py and tests/test_merge_keypoints.py).

    from hloc_merge import hloc_merge_fn
    merge_keypoints.merge(..., merge_image_fn=hloc_merge_fn(cell_size=8, max_error=2))
"""
from __future__ import annotations

import numpy as np

from casp_hloc.merge_keypoints import snap_to_fixed
from casp_hloc.utils.pixels import colmap_to_hloc, hloc_to_colmap


def hloc_quantize(xy: np.ndarray, step: float) -> np.ndarray:
    """hloc match_dense's snapping: nearest multiple of ``step`` in COLMAP convention, back."""
    return np.round(colmap_to_hloc(np.round(hloc_to_colmap(xy) / step) * step), 2)


def merge_image_hloc_style(xy: np.ndarray, weights: np.ndarray, cell_size: float = 8,
                           max_error: float = 2, max_kps: int | None = None):
    """hloc's cell (``max(cell_size, max_error)``) / bin (``int(max_error)``) aggregation,
    keypoint = centre of the heaviest bin of its cell; with ``max_kps`` the top-k bins by weight
    are kept and every observation is re-assigned to its nearest keypoint within ``max_error``
    (hloc's mapping mode). Returns keypoints (K, 2) and per-observation ids (N,), like
    :func:`casp_hloc.merge_keypoints.merge_image`."""
    xy = np.asarray(xy, np.float64)
    if len(xy) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.int32)
    cells = hloc_quantize(xy, max(cell_size, max_error))
    bins = hloc_quantize(xy, int(max_error))
    _, cell_inv = np.unique(cells, axis=0, return_inverse=True)
    cell_inv = cell_inv.reshape(-1)
    bin_keys, bin_inv = np.unique(np.concatenate([cell_inv[:, None], bins], 1), axis=0,
                                  return_inverse=True)
    bin_inv = bin_inv.reshape(-1)
    bin_w = np.bincount(bin_inv, np.asarray(weights, np.float64))
    # heaviest bin per cell (first in key order on ties)
    order = np.lexsort((np.arange(len(bin_keys)), -bin_w, bin_keys[:, 0]))
    cell_of_bin = bin_keys[order, 0].astype(np.int64)
    first = np.flatnonzero(np.r_[True, cell_of_bin[1:] != cell_of_bin[:-1]])
    keypoints = bin_keys[order[first], 1:3].astype(np.float32)
    if max_kps is None:
        return keypoints, cell_inv.astype(np.int32)
    top = np.argsort(-bin_w[order[first]], kind="stable")[:max_kps]
    keypoints = keypoints[top]
    return keypoints, snap_to_fixed(xy, keypoints, max_error)


def hloc_merge_fn(cell_size: float = 8, max_error: float = 2):
    """The ``merge_image_fn`` of :func:`casp_hloc.merge_keypoints.merge` for this baseline."""

    def merge_image_fn(xy, weights, max_kps):
        return merge_image_hloc_style(xy, weights, cell_size, max_error, max_kps)

    return merge_image_fn
