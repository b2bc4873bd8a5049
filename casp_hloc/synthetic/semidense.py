"""Synthetic semi-dense matches with exact ground truth, shaped like CasP's output.

Images are affine views of one plane; image i -> j is the exact map ``A_j A_i^-1``. For a pair the
first (lattice) image gets at most one point per 8x8 block of its network input, on the 1-px lattice
(``8k + b - 3.5``, as CasP's pixel-level stage), with a repeatable per-image choice of ``b`` most of
the time; the second image gets the exact transfer plus Gaussian noise (CasP's sub-pixel refinement).
Coordinates: original pixels, pixel centres at integers.
"""
from __future__ import annotations

import numpy as np

from casp_hloc.utils.image import network_size
from casp_hloc.utils.pixels import resized_to_original


def make_scene(num_images=6, size=(640, 480), resize_max=512, seed=0):
    rng = np.random.default_rng(seed)
    maps, scales = [], []
    for _ in range(num_images):
        angle = rng.uniform(-0.15, 0.15)
        zoom = rng.uniform(0.85, 1.15)
        c, s = np.cos(angle) * zoom, np.sin(angle) * zoom
        t = np.array(size) / 2 + rng.uniform(-40, 40, 2)
        maps.append(np.array([[c, -s, t[0]], [s, c, t[1]], [0, 0, 1.0]]))
        w, h = network_size(*size, resize_max, 32)
        scales.append(np.array([size[0] / w, size[1] / h]))
    return {"maps": maps, "scales": scales, "size": size, "seed": seed}


def transfer(scene, i, j, xy):
    """Exact map of original-pixel points of image i into image j."""
    m = scene["maps"][j] @ np.linalg.inv(scene["maps"][i])
    return xy @ m[:2, :2].T + m[:2, 2]


def pair_matches(scene, i, j, noise=0.1, keep=0.7, repeat=0.7):
    rng = np.random.default_rng([scene["seed"], i, j])
    s = scene["scales"][i]
    w, h = (np.array(scene["size"]) / s).round().astype(int)
    bx, by = np.meshgrid(np.arange(w // 8), np.arange(h // 8))
    blocks = np.stack([bx.ravel(), by.ravel()], -1)
    salient = np.random.default_rng([scene["seed"], i, 99]).integers(0, 8, blocks.shape)
    bias = np.where(rng.random((len(blocks), 1)) < repeat, salient,
                    rng.integers(0, 8, blocks.shape))
    net = 8 * blocks + bias - 3.5 + 4  # lattice points x.5 in the network image
    xy0 = resized_to_original(net, s)
    sel = rng.random(len(xy0)) < keep
    xy0 = xy0[sel]
    xy1 = transfer(scene, i, j, xy0) + rng.normal(0, noise, xy0.shape)
    inside = np.all((xy1 > -0.5) & (xy1 < np.array(scene["size"]) - 0.5), 1)
    scores = rng.uniform(0.1, 1.0, len(xy0))
    return (xy0[inside].astype(np.float32), xy1[inside].astype(np.float32),
            scores[inside].astype(np.float32))
