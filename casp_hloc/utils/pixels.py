"""THE module for pixel-convention conversions.

* hloc / OpenCV / casp_hloc h5 files: pixel centres at integer coordinates; the
  top-left pixel's centre is (0, 0) and its outer corner is (-0.5, -0.5).
* COLMAP: the top-left corner is (0, 0); the top-left pixel's centre is (0.5, 0.5).
* Resizing by a per-axis factor ``scale = size_original / size_resized`` is done about
  the pixel corner: ``x_original = (x_resized + 0.5) * scale - 0.5``.
"""
from __future__ import annotations

import numpy as np


def hloc_to_colmap(xy: np.ndarray) -> np.ndarray:
    """(N, 2) hloc-convention pixels -> COLMAP-convention pixels (+0.5)."""
    return np.asarray(xy, dtype=np.float64) + 0.5


def colmap_to_hloc(xy: np.ndarray) -> np.ndarray:
    """(N, 2) COLMAP-convention pixels -> hloc-convention pixels (-0.5)."""
    return np.asarray(xy, dtype=np.float64) - 0.5


def resized_to_original(xy, scale):
    """Map (N, 2) hloc-convention points of a resized image to the original image.

    ``scale`` = (sx, sy) = (W_orig / W_resized, H_orig / H_resized). Works for numpy
    arrays and torch tensors alike.
    """
    return (xy + 0.5) * scale - 0.5


def original_to_resized(xy, scale):
    """Inverse of :func:`resized_to_original`."""
    return (xy + 0.5) / scale - 0.5


def scaling_matrix(sx: float, sy: float) -> np.ndarray:
    """(3, 3) float64 homography of a resize by (sx, sy) = (W_new / W_old, H_new / H_old) about
    the pixel corner: ``x_new = (x_old + 0.5) * sx - 0.5`` (hloc convention on both sides)."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])


def colmap_to_hloc_matrix() -> np.ndarray:
    """(3, 3) float64 homography of :func:`colmap_to_hloc` (e.g. ``colmap_to_hloc_matrix() @ K``
    turns COLMAP-convention intrinsics into hloc-convention ones)."""
    return np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
