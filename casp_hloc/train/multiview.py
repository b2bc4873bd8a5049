"""Real multi-view training pairs with sparse ground truth: the tracks of a COLMAP model.

A SIFT reconstruction of a photo set gives, for every two images that share 3D points, point
correspondences (the two observations of each shared point)::

    python -m casp_hloc.train.multiview_sfm --image_dir IMAGES --outputs SET
    # exhaustive pairs, casp_hloc.match_sift, casp_hloc.reconstruction -> SET/sfm;
    # it prints the [SET/sfm, IMAGES] entry of multiview.sets

:class:`TrackPairs` turns them into training pairs of the trainer's size: each image resized by
its own random scale (a long side drawn from ``long_side``), a crop around a random
correspondence in each, and the correspondences that fall inside both crops, in network-input
pixels (pixel centres at integers). Such a sample has ``kind`` ``"sparse"`` (``pts0``, ``pts1``
(N, 2)); :mod:`casp_hloc.train.supervision` supervises the 1/8 tokens that hold a
correspondence, their 1/16 parents, and the fine grid position nearest each point.
Sampling is a pure function of ``(seed, index)``.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from .. import colmap
from ..utils.image import read_image, to_gray_float
from .data import PairDataset, _check_size, photometric

logger = logging.getLogger("casp_hloc")

multiview_defaults = {
    "sets": [],  # [[model_dir, image_dir], ...]: COLMAP models with points and their images
    "long_side": (384, 1024),  # each image is resized to a long side drawn in this range
    "max_error": 2.0,  # px: 3D points of the model with a larger reprojection error are left out
    "min_shared": 50,  # image pairs sharing fewer 3D points are left out
    "min_in_crop": 16,  # a sample needs this many correspondences inside both crops
    "photometric": True,
    "seed": 0,
}


def pair_correspondences(model_dir: Path, max_error: float = 2.0, min_shared: int = 50
                         ) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(name0, name1, xy0 (N, 2), xy1 (N, 2))`` (hloc-convention pixels of the original
    images) for every image pair of the model sharing at least ``min_shared`` 3D points whose
    reprojection error is at most ``max_error`` px."""
    model = colmap.read_model(model_dir, with_xys=True)
    good = set(model.point3D_ids[model.errors <= max_error].tolist())
    obs: dict[int, dict[int, np.ndarray]] = {}
    for iid, im in model.images.items():
        ids = im.point3D_ids
        keep = [k for k in np.flatnonzero(ids >= 0) if int(ids[k]) in good]
        obs[iid] = {int(ids[k]): im.xys[k] for k in keep}
    out = []
    ids = sorted(model.images, key=lambda i: model.images[i].name)
    for a_pos, a in enumerate(ids):
        for b in ids[a_pos + 1:]:
            shared = sorted(set(obs[a]) & set(obs[b]))
            if len(shared) >= min_shared:
                out.append((model.images[a].name, model.images[b].name,
                            np.array([obs[a][p] for p in shared], np.float64),
                            np.array([obs[b][p] for p in shared], np.float64)))
    return out


def _resized(img: np.ndarray, pts: np.ndarray, long_side: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image with its long side ``long_side``, the points moved with it (pixel-centre
    correct: ``x' = (x + 0.5) s - 0.5``) and the scale ``(sx, sy)``."""
    h, w = img.shape
    s = long_side / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    scale = np.array([nw / w, nh / h])
    return out, (pts + 0.5) * scale - 0.5, scale


def _crop(img: np.ndarray, centre: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A ``size`` crop around ``centre`` moved to lie inside the image where it fits (zero
    padded where the image is smaller), and its top-left corner."""
    W, H = size
    h, w = img.shape
    x0 = int(np.clip(round(centre[0] - W / 2), 0, max(0, w - W)))
    y0 = int(np.clip(round(centre[1] - H / 2), 0, max(0, h - H)))
    out = np.zeros((H, W), np.float32)
    part = img[y0:y0 + H, x0:x0 + W]
    out[:part.shape[0], :part.shape[1]] = part
    return out, np.array([x0, y0], np.float64)


class TrackPairs(PairDataset):
    """Training pairs from the tracks of COLMAP models (see the module docstring)."""

    def __init__(self, conf: dict, size: Sequence[int] = (256, 256), length: int | None = None,
                 repeats: int = 1):
        """``length`` items (default: ``repeats`` per image pair), each a fresh crop pair."""
        from ..conf import merge

        self.conf = merge(multiview_defaults, conf or {})
        self.size = _check_size(size)
        self.pairs: list[tuple[Path, Path, np.ndarray, np.ndarray]] = []
        for model_dir, image_dir in self.conf["sets"]:
            found = pair_correspondences(Path(model_dir), self.conf["max_error"], self.conf["min_shared"])
            self.pairs += [(Path(image_dir) / a, Path(image_dir) / b, xa, xb) for a, b, xa, xb in found]
            logger.info("Multi-view set %s: %d image pairs, %d correspondences", model_dir,
                        len(found), sum(len(f[2]) for f in found))
        if not self.pairs:
            raise ValueError(f"No image pair shares {self.conf['min_shared']} 3D points in the "
                             f"multi-view sets {self.conf['sets']}")
        self.length = int(length) if length is not None else len(self.pairs) * int(repeats)
        self._cache: dict[Path, np.ndarray] = {}

    def __len__(self) -> int:
        return self.length

    def _image(self, path: Path) -> np.ndarray:
        if path not in self._cache:
            self._cache[path] = to_gray_float(read_image(path, grayscale=True))
        return self._cache[path]

    def __getitem__(self, index: int) -> dict:
        c = self.conf
        rng = np.random.default_rng([int(c["seed"]), int(index), 7])
        p0, p1, x0, x1 = self.pairs[int(index) % len(self.pairs)]
        if rng.random() < 0.5:
            p0, p1, x0, x1 = p1, p0, x1, x0
        img0, q0, s0 = _resized(self._image(p0), x0, rng.uniform(*c["long_side"]))
        img1, q1, s1 = _resized(self._image(p1), x1, rng.uniform(*c["long_side"]))
        W, H = self.size
        for _ in range(8):  # a crop pair holding enough correspondences
            k = rng.integers(len(q0))
            jitter = rng.uniform(-0.25, 0.25, 2) * np.array([W, H])
            crop0, o0 = _crop(img0, q0[k] + jitter, self.size)
            crop1, o1 = _crop(img1, q1[k] - jitter, self.size)
            a, b = q0 - o0, q1 - o1
            inside = ((a > -0.5) & (a < np.array([W, H]) - 0.5)).all(1) & \
                     ((b > -0.5) & (b < np.array([W, H]) - 0.5)).all(1)
            if inside.sum() >= c["min_in_crop"]:
                break
        if c["photometric"]:
            crop0, crop1 = photometric(crop0, rng, 0.0), photometric(crop1, rng, 0.0)
        return {
            "image0": torch.from_numpy(np.ascontiguousarray(crop0))[None].float(),
            "image1": torch.from_numpy(np.ascontiguousarray(crop1))[None].float(),
            "kind": "sparse",
            "pts0": torch.from_numpy(a[inside]), "pts1": torch.from_numpy(b[inside]),
            # network pixel = (original + 0.5) * scale - 0.5 - origin, per image: (sx, sy, ox, oy)
            "crop0": np.concatenate([s0, o0]), "crop1": np.concatenate([s1, o1]),
            "name": f"{p0.name}-{p1.name}#{index}", "names": (str(p0), str(p1)),
        }
