"""Photo-like textures of the synthetic scenes: multi-scale procedural noise with colour
gradients, blobs, lines and brick/window patterns, or crops of real photos; bilinear sampling."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np


def _noise(rng, h, w, channels=3, octaves=(2, 4, 8, 16, 32, 64, 128), decay=0.75):
    """Multi-scale value noise (pink-ish), float32 in roughly [-1, 1]."""
    out = np.zeros((h, w, channels), np.float32)
    total = 0.0
    for i, cells in enumerate(octaves):
        gh = max(2, int(round(cells * h / max(h, w))))
        gw = max(2, int(round(cells * w / max(h, w))))
        grid = rng.uniform(-1, 1, (gh, gw, channels)).astype(np.float32)
        up = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        if up.ndim == 2:
            up = up[:, :, None]
        amp = decay ** i
        out += amp * up
        total += amp
    return out / total


def make_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A photo-like procedural texture: (height, width, 3) uint8 RGB."""
    h, w = int(height), int(width)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # colour gradient between two random colours along a random direction
    c0, c1 = rng.uniform(40, 215, 3), rng.uniform(40, 215, 3)
    ang = rng.uniform(0, 2 * np.pi)
    s = (np.cos(ang) * xx / w + np.sin(ang) * yy / h)
    s = (s - s.min()) / max(1e-6, s.max() - s.min())
    tex = (c0[None, None] * (1 - s[..., None]) + c1[None, None] * s[..., None]).astype(np.float32)
    # multi-scale coloured + luminance noise
    tex += 45 * _noise(rng, h, w, 3)
    tex += 35 * _noise(rng, h, w, 1, octaves=(16, 48, 128, 256), decay=0.9)
    # optional structured layer: bricks / windows / stripes
    kind = rng.integers(0, 3)
    if kind == 0:  # bricks with mortar joints
        bh = int(rng.integers(12, 28))
        bw = int(bh * rng.uniform(1.8, 3.0))
        mask = np.zeros((h, w), np.uint8)
        for r in range(0, h, bh):
            off = (r // bh) % 2 * bw // 2
            cv2.line(mask, (0, r), (w - 1, r), 255, 2)
            for cx in range(-off, w, bw):
                cv2.line(mask, (cx, r), (cx, min(h - 1, r + bh)), 255, 2)
        tex[mask > 0] = rng.uniform(120, 220) + 10 * rng.standard_normal((int((mask > 0).sum()), 1))
    elif kind == 1:  # windows / panels
        for _ in range(int(rng.integers(4, 12))):
            x0, y0 = int(rng.integers(0, w - 20)), int(rng.integers(0, h - 20))
            x1 = min(w - 1, x0 + int(rng.integers(15, max(16, w // 4))))
            y1 = min(h - 1, y0 + int(rng.integers(15, max(16, h // 4))))
            col = tuple(float(v) for v in rng.uniform(0, 255, 3))
            cv2.rectangle(tex, (x0, y0), (x1, y1), col, -1)
            cv2.rectangle(tex, (x0, y0), (x1, y1), (20.0, 20.0, 20.0), int(rng.integers(1, 4)))
    # blobs
    for _ in range(int(rng.integers(15, 40))):
        center = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, max(4, w // 10))), int(rng.integers(3, max(4, h // 10))))
        col = tuple(float(v) for v in rng.uniform(0, 255, 3))
        cv2.ellipse(tex, center, axes, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
    # lines and strokes
    for _ in range(int(rng.integers(10, 30))):
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(p0[0] + rng.normal(0, w / 4)), int(p0[1] + rng.normal(0, h / 4)))
        col = tuple(float(v) for v in rng.uniform(0, 255, 3))
        cv2.line(tex, p0, p1, col, int(rng.integers(1, 4)), cv2.LINE_AA)
    # fine grain so that every texel region has some gradient
    tex += 12 * rng.standard_normal((h, w, 1)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.7)
    return np.clip(tex, 0, 255).astype(np.uint8)


def sample_texture(tex: np.ndarray, x: np.ndarray, y: np.ndarray, cols: int = 1024) -> np.ndarray:
    """Bilinear samples (N,3) float32 of ``tex`` at texel coordinates (centres at integers);
    the maps are laid out as (ceil(N/cols), cols) because cv2.remap caps map sizes."""
    n = len(x)
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1, 3)[:n].astype(np.float32)



def photo_texture(rng: np.random.Generator, photos: Sequence[np.ndarray], width: int, height: int) -> np.ndarray:
    """A (height, width, 3) uint8 texture cut from a random photo: a random crop of the texture's
    aspect ratio (at least a quarter of the photo's short side), area-resized, random flip."""
    photo = photos[int(rng.integers(len(photos)))]
    if photo.ndim == 2:
        photo = np.repeat(photo[:, :, None], 3, axis=2)
    ph, pw = photo.shape[:2]
    aspect = width / height
    ch = rng.uniform(0.25, 1.0) * min(ph, pw / aspect)
    cw = ch * aspect
    x0, y0 = rng.uniform(0, pw - cw), rng.uniform(0, ph - ch)
    crop = photo[int(y0): int(y0 + ch), int(x0): int(x0 + cw)]
    interp = cv2.INTER_AREA if crop.shape[1] > width else cv2.INTER_LINEAR
    tex = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=interp)
    if rng.random() < 0.5:
        tex = tex[:, ::-1]
    return np.ascontiguousarray(tex.astype(np.uint8))
