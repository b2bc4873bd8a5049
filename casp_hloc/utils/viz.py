"""Pictures (OpenCV only): matches of an image pair, top-down views of SfM models.

Image points are in hloc pixel coordinates (centres at integers).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .image import write_image


def _to_bgr(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(image * 255.0, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image[:, :, ::-1].copy()


def confidence_colors(scores: np.ndarray) -> np.ndarray:
    """(N,) scores -> (N, 3) BGR uint8, red (low) -> green (high), normalised to the score range."""
    if len(scores) == 0:
        return np.zeros((0, 3), np.uint8)
    s = np.asarray(scores, np.float64)
    s = (s - s.min()) / max(s.max() - s.min(), 1e-12)
    return np.stack([np.zeros_like(s), 255 * s, 255 * (1 - s)], axis=-1).astype(np.uint8)


def draw_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 scores: np.ndarray, max_lines: int = 400, title: str | None = None) -> np.ndarray:
    """Side-by-side picture with match lines coloured by confidence; returns BGR uint8."""
    a, b = _to_bgr(image0), _to_bgr(image1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1] + 10, 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    off = a.shape[1] + 10
    canvas[: b.shape[0], off:] = b
    n = len(kpts0)
    order = np.argsort(-np.asarray(scores))[:max_lines] if n else np.zeros(0, int)
    colors = confidence_colors(np.asarray(scores))
    shift = 4  # fixed-point sub-pixel drawing
    for i in order:
        p = tuple(int(round(v * (1 << shift))) for v in kpts0[i])
        q = (int(round((kpts1[i][0] + off) * (1 << shift))), int(round(kpts1[i][1] * (1 << shift))))
        c = tuple(int(v) for v in colors[i])
        cv2.line(canvas, p, q, c, 1, cv2.LINE_AA, shift)
        cv2.circle(canvas, p, 2 << shift, c, -1, cv2.LINE_AA, shift)
        cv2.circle(canvas, q, 2 << shift, c, -1, cv2.LINE_AA, shift)
    text = title if title is not None else f"{n} matches"
    cv2.putText(canvas, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def save_image(path: Path, image_bgr: np.ndarray) -> Path:
    """Encode ``image_bgr`` by the extension of ``path`` and write it atomically."""
    return write_image(path, image_bgr)


def draw_model(model, path: Path, caption: str, size: int = 800) -> Path:
    """Top-down view (onto the plane orthogonal to the cameras' mean 'up' direction) of the
    3D points (their colours) and cameras (dot + viewing direction) of a
    :class:`casp_hloc.colmap.SfMModel`, with ``caption`` on top, saved to ``path``."""
    cams = [im for im in model.images.values() if im.registered]
    canvas = np.full((size, size, 3), 255, np.uint8)
    if not cams:
        cv2.putText(canvas, "no registered images", (20, size // 2), cv2.FONT_HERSHEY_SIMPLEX,
                    0.8, (0, 0, 200), 2, cv2.LINE_AA)
    else:
        up = np.mean([im.R.T @ np.array([0.0, -1.0, 0.0]) for im in cams], 0)
        up /= max(np.linalg.norm(up), 1e-12)
        a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        centers = np.array([im.center for im in cams])
        pts = model.xyz
        both = np.concatenate([centers, pts]) if len(pts) else centers
        uv = both @ np.stack([a, b], 1)
        lo, hi = np.percentile(uv, 2, 0), np.percentile(uv, 98, 0)
        lo = np.minimum(lo, (centers @ np.stack([a, b], 1)).min(0))
        hi = np.maximum(hi, (centers @ np.stack([a, b], 1)).max(0))
        scale = 0.9 * size / max(float((hi - lo).max()), 1e-9)
        mid = (lo + hi) / 2

        def to_px(x):
            q = (np.asarray(x).reshape(-1, 3) @ np.stack([a, b], 1) - mid) * scale + size / 2
            return np.round(q).astype(int)

        if len(pts):
            cols = (model.colors if model.colors is not None
                    else np.full((len(pts), 3), 80, np.uint8))
            xy = to_px(pts)
            for dx in (-1, 0, 1):  # 3x3 dots, vectorised
                for dy in (-1, 0, 1):
                    x, y = xy[:, 0] + dx, xy[:, 1] + dy
                    ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
                    canvas[y[ok], x[ok]] = cols[ok][:, ::-1]  # RGB -> BGR
        arrow = 0.04 * size / scale
        for im, (x, y) in zip(cams, to_px(centers)):
            d = im.R[2]  # viewing direction in world
            (x2, y2), = to_px(im.center + arrow * d)
            cv2.line(canvas, (x, y), (x2, y2), (200, 60, 0), 2, cv2.LINE_AA)
            cv2.circle(canvas, (x, y), 4, (0, 0, 220), -1, cv2.LINE_AA)
    cv2.putText(canvas, caption, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    return save_image(path, canvas)
