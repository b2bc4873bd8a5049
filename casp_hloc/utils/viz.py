"""Match pictures (OpenCV only). Points are in hloc pixel coordinates (centres at integers)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image_bgr):
        raise ValueError(f"Could not write image {path} (unsupported extension?)")
    return path
