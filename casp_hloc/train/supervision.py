"""Ground truth for CasP training from a sample's warp (homography or depth), or from its sparse
correspondences (``kind`` ``"sparse"``: real multi-view pairs, :mod:`casp_hloc.train.multiview`).

Grid conventions (network-input pixels, pixel centres at integers, as in the model): 1/8 token
``i = r * w8 + c`` is centred on pixel ``(8c, 8r)``; 1/16 token ``k = R * w16 + C`` contains the 1/8
tokens ``(2R + dy, 2C + dx)``; the fine 8x8 grid of a coarse point ``p`` is ``p + g`` with
``g = (a % 8 - 3.5, a // 8 - 3.5)`` for row-major index ``a``.
"""
from __future__ import annotations

import numpy as np
import torch

from .data import warp_points

FINE_GRID = np.stack(np.meshgrid(np.arange(8) - 3.5, np.arange(8) - 3.5, indexing="xy"), -1).reshape(64, 2)


def token_centres(h8: int, w8: int) -> np.ndarray:
    """(h8*w8, 2) pixel centres (x, y) of the 1/8 tokens in row-major order."""
    ys, xs = np.mgrid[0:h8, 0:w8]
    return np.stack([xs.ravel() * 8.0, ys.ravel() * 8.0], 1)


def coarse_matches(sample: dict, h8: int, w8: int) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one 1/8 ground truth: token i of image 0 -> token j of image 1 that contains the
    warped centre of i, kept only if the centre of j warps back into token i (mutual check, which
    also makes the matches one-to-one). Returns ``(i, j)`` int64 arrays."""
    c = token_centres(h8, w8)
    q, ok = warp_points(sample, c)
    jx, jy = np.round(q[:, 0] / 8).astype(np.int64), np.round(q[:, 1] / 8).astype(np.int64)
    ok &= (jx >= 0) & (jx < w8) & (jy >= 0) & (jy < h8)
    i = np.nonzero(ok)[0]
    j = jy[ok] * w8 + jx[ok]
    if len(i):
        back, ok_b = warp_points(sample, c[j], inverse=True)
        bx, by = np.round(back[:, 0] / 8).astype(np.int64), np.round(back[:, 1] / 8).astype(np.int64)
        keep = ok_b & (bx == i % w8) & (by == i // w8)
        i, j = i[keep], j[keep]
    return i.astype(np.int64), j.astype(np.int64)


def to_16(idx: np.ndarray, w8: int) -> np.ndarray:
    """1/8 token index -> index of the 1/16 token containing it (max-pooling of the 1/8 GT)."""
    return (idx // w8 // 2) * (w8 // 2) + (idx % w8) // 2


def _prior(src16: np.ndarray, dst16: np.ndarray, n16: int, k: int = 4) -> np.ndarray:
    """(n16, k) destination 1/16 tokens of each 1/16 source token, most 1/8 matches first, -1
    padded: the one-to-many ground truth injected into the top-k priors (a 1/16 token holds 4
    1/8 tokens, so it has at most 4 destinations)."""
    out = np.full((n16, k), -1, np.int64)
    if len(src16) == 0:
        return out
    pairs, counts = np.unique(np.stack([src16, dst16], 1), axis=0, return_counts=True)
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))  # by source, most matches first
    pairs = pairs[order]
    start = np.r_[0, np.flatnonzero(pairs[1:, 0] != pairs[:-1, 0]) + 1]
    rank = np.arange(len(pairs)) - np.repeat(start, np.diff(np.r_[start, len(pairs)]))
    keep = rank < k
    out[pairs[keep, 0], rank[keep]] = pairs[keep, 1]
    return out


def fine_targets(sample: dict, i: np.ndarray, j: np.ndarray, w8: int) -> tuple[np.ndarray, np.ndarray]:
    """For each coarse match and each of the 64 image-0 fine grid positions: the ground-truth
    image-1 pixel (warp, (M, 64, 2)) and the image-1 grid index containing it ((M, 64), -1 when
    the warp is invalid or falls outside the 8x8 window)."""
    m = len(i)
    if m == 0:
        return np.zeros((0, 64, 2), np.float32), np.zeros((0, 64), np.int64)
    c0 = np.stack([(i % w8) * 8.0, (i // w8) * 8.0], 1)
    c1 = np.stack([(j % w8) * 8.0, (j // w8) * 8.0], 1)
    p0 = (c0[:, None] + FINE_GRID[None]).reshape(-1, 2)
    q, ok = warp_points(sample, p0)
    q, ok = q.reshape(m, 64, 2), ok.reshape(m, 64)
    d = q - c1[:, None]
    g = np.floor(d + 4.0).astype(np.int64)  # cell of grid offset g-3.5 covers [g-4, g-3)
    ok &= (g >= 0).all(-1) & (g < 8).all(-1)
    target = np.where(ok, g[..., 1] * 8 + g[..., 0], -1)
    return q.astype(np.float32), target.astype(np.int64)


def _nearest_per_token(tokens: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Positions (sorted) of the entry with the smallest ``dist`` of each distinct token."""
    order = np.lexsort((dist, tokens))
    first = np.ones(len(order), bool)
    first[1:] = tokens[order][1:] != tokens[order][:-1]
    return np.sort(order[first])


def sparse_coarse_matches(sample: dict, h8: int, w8: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1/8 ground truth of a sparse sample: token i holding a correspondence's image-0 point ->
    token j holding its image-1 point, one-to-one (where several points share a token, the one
    nearest the token centre in image 0, then in image 1, is kept). Returns ``(i, j, k)``: the
    tokens and the correspondence each match was taken from."""
    p0, p1 = np.asarray(sample["pts0"], np.float64), np.asarray(sample["pts1"], np.float64)
    t0, t1 = np.round(p0 / 8).astype(np.int64), np.round(p1 / 8).astype(np.int64)
    ok = ((t0 >= 0) & (t0 < [w8, h8])).all(1) & ((t1 >= 0) & (t1 < [w8, h8])).all(1)
    k = np.flatnonzero(ok)
    i, j = t0[k, 1] * w8 + t0[k, 0], t1[k, 1] * w8 + t1[k, 0]
    keep = _nearest_per_token(i, np.linalg.norm(p0[k] - 8.0 * t0[k], axis=1))
    k, i, j = k[keep], i[keep], j[keep]
    keep = _nearest_per_token(j, np.linalg.norm(p1[k] - 8.0 * t1[k], axis=1))
    return i[keep].astype(np.int64), j[keep].astype(np.int64), k[keep].astype(np.int64)


def sparse_fine_targets(sample: dict, i: np.ndarray, j: np.ndarray, k: np.ndarray, w8: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Fine ground truth of sparse matches: only the image-0 grid position nearest the
    correspondence's point gets a target, its image-1 point moved by the same sub-pixel offset
    (a local translation over at most half a pixel); the other 63 positions are -1."""
    m = len(i)
    q = np.zeros((m, 64, 2), np.float32)
    target = np.full((m, 64), -1, np.int64)
    if m == 0:
        return q, target
    p0 = np.asarray(sample["pts0"], np.float64)[k]
    p1 = np.asarray(sample["pts1"], np.float64)[k]
    c0 = np.stack([(i % w8) * 8.0, (i // w8) * 8.0], 1)
    c1 = np.stack([(j % w8) * 8.0, (j // w8) * 8.0], 1)
    a = np.argmin(np.linalg.norm(c0[:, None] + FINE_GRID[None] - p0[:, None], axis=2), axis=1)
    warp = p1 + (c0 + FINE_GRID[a] - p0)
    g = np.floor(warp - c1 + 4.0).astype(np.int64)
    ok = (g >= 0).all(1) & (g < 8).all(1)
    rows = np.arange(m)
    q[rows, a] = warp
    target[rows[ok], a[ok]] = g[ok, 1] * 8 + g[ok, 0]
    return q, target


def build(samples: list[dict], size: tuple[int, int], max_fine: int | None = 256,
          rng: np.random.Generator | None = None) -> dict:
    """Batch supervision for ``samples`` of network size ``size = (W, H)``.

    Returns tensors: ``spv_prior0to1/1to0`` (N, L16, 4) int64 (-1 padded), ``spv_coarse_indices`` (3, M) int64
    (at most ``max_fine`` GT matches per pair, random subset, sorted by (b, i)), ``gt8`` / ``gt16``
    (3, K) int64 (b, i, j) of all GT matches at 1/8 and the one-to-many pairs at 1/16,
    ``fine_warp`` (M, 64, 2) float32 and ``fine_target`` (M, 64) int64 for the fine stage.
    """
    W, H = size
    h8, w8 = H // 8, W // 8
    n16 = (h8 // 2) * (w8 // 2)
    rng = rng or np.random.default_rng(0)
    pri01, pri10, g8, g16, sel, warps, targets = [], [], [], [], [], [], []
    for b, s in enumerate(samples):
        sparse = s["kind"] == "sparse"
        if sparse:
            i, j, k = sparse_coarse_matches(s, h8, w8)
        else:
            i, j = coarse_matches(s, h8, w8)
        i16, j16 = to_16(i, w8), to_16(j, w8)
        pri01.append(_prior(i16, j16, n16))
        pri10.append(_prior(j16, i16, n16))
        bb = np.full(len(i), b, np.int64)
        g8.append(np.stack([bb, i, j]))
        u = np.unique(np.stack([i16, j16], 1), axis=0).reshape(-1, 2)
        g16.append(np.stack([np.full(len(u), b, np.int64), u[:, 0], u[:, 1]]))
        pick = np.arange(len(i))
        if max_fine is not None and len(i) > max_fine:
            pick = np.sort(rng.choice(len(i), max_fine, replace=False))
        sel.append(np.stack([bb[pick], i[pick], j[pick]]))
        if sparse:
            q, t = sparse_fine_targets(s, i[pick], j[pick], k[pick], w8)
        else:
            q, t = fine_targets(s, i[pick], j[pick], w8)
        warps.append(q)
        targets.append(t)
    return {
        "spv_prior0to1": torch.from_numpy(np.stack(pri01)),
        "spv_prior1to0": torch.from_numpy(np.stack(pri10)),
        "spv_coarse_indices": torch.from_numpy(np.concatenate(sel, 1)),
        "gt8": torch.from_numpy(np.concatenate(g8, 1)),
        "gt16": torch.from_numpy(np.concatenate(g16, 1)),
        "fine_warp": torch.from_numpy(np.concatenate(warps, 0)),
        "fine_target": torch.from_numpy(np.concatenate(targets, 0)),
    }
