"""Merge per-pair semi-dense matches into per-image keypoint sets (pure numpy, no h5, no torch).

All coordinates are in original-image pixels, hloc convention (pixel centres at integers); cells are
laid out in the network-input (resized) pixels of each image, converted with
``casp_hloc.utils.pixels`` (``x_orig = (x_net + 0.5) * scale - 0.5``).

How it works
------------
CasP refines only the points of its *second* input image. The points of the *first* input lie on the
1-px lattice of that image's network input (``8k + bias``, the same lattice in every pair the image
takes part in), so they are exactly repeatable across pairs, while second-image points are
continuous sub-pixel positions. The merge exploits this:

* Cells are aligned with each image's own network lattice (the lattice phase is read off the
  first-image observations): a cell spans ``cell_size`` lattice nodes per axis, never cutting a node,
  so identical lattice observations from different pairs always fall into the same cell.
* The keypoint of a cell is the **score-weighted mean** of all observations in it (the least-squares
  position for the matches that use it), not the centre of a 2-px bin; a cell reached by lattice
  observations only keeps the exact lattice position.
* Per pair the assignment is one-to-one: greedy by score, implemented as iterated mutual-best
  selection (vectorised; converges to the greedy matching).
* ``max_kps`` keeps the best-supported cells (accumulated score, i.e. track support) and re-assigns the
  observations of dropped cells to the nearest kept keypoint within ``max_error``.
* Reference mode: images with fixed keypoints (``features_ref``) snap their observations to the
  nearest fixed keypoint within ``max_error`` (the fixed arrays are written back untouched); query
  images keep every raw observation as its own keypoint (only bit-identical duplicates merge).
  ``match_pairs`` feeds the fixed image as CasP's first (lattice) input, so database observations sit
  on the database lattice, where the mapping keypoints were merged, and the query side gets the
  refined sub-pixel points. With ``queries_raw=False`` (adding pairs to existing outputs, whose
  images are fixed) the images without fixed keypoints are made as in mapping mode instead.
* Extending existing outputs (``extend``): an image that already has keypoints keeps them as they
  are (positions, order, indices); its new observations snap to them within ``max_error`` and the
  rest become new keypoints, made as above, appended after the existing ones. Matches that index
  the existing keypoints therefore stay valid.
* ``raw_refined``: an image that is only ever CasP's second (refined) input keeps each raw
  observation as its own keypoint, no cell averaging across pairs (InLoc's cutouts: no tracks are
  built, so nothing is gained by merging and up to half a cell of precision would be lost).

Streaming: :func:`merge` processes one image at a time (its observations from all its pairs),
writes that image's keypoints, and spills the per-observation keypoint ids to an on-disk
:class:`IdsStore`; a second pass builds each pair's ``matches0``. Memory is bounded by the largest
image's observations plus O(#pairs) integers of bookkeeping, independent of the number of matches.
"""
from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from .utils.pixels import original_to_resized

logger = logging.getLogger("casp_hloc")

default_conf = {
    "cell_size": 1,      # cell side in network-input lattice nodes (1 = one keypoint per node)
    "max_error": 1.0,    # snapping / re-assignment radius, network-input pixels of that image
    "min_score": 1e-6,   # weights are clipped to this so zero-confidence matches still count
    "raw_refined": False,  # an image seen only as the refined (second) side keeps every raw point
}

_EMPTY_IDS = np.zeros(0, np.int32)


# ----------------------------------------------------------------------------- building blocks
def lattice_phase(xy_net: np.ndarray, default: float = 0.5, bins: int = 8) -> np.ndarray:
    """(2,) phase of a 1-px lattice (most frequent fractional part, on a 1/``bins`` grid)."""
    if len(xy_net) == 0:
        return np.full(2, default)
    frac = np.round((xy_net - np.floor(xy_net)) * bins).astype(np.int64) % bins
    return np.array([np.bincount(frac[:, i], minlength=bins).argmax() / bins for i in range(2)])


def cell_ids(xy: np.ndarray, scale: np.ndarray, phase: np.ndarray, cell_size: int) -> np.ndarray:
    """(N,) int64 cell key of original-pixel points ``xy`` on an image lattice of ``phase``."""
    net = original_to_resized(np.asarray(xy, np.float64), np.asarray(scale, np.float64))
    cells = np.floor((net - phase + 0.5) / cell_size).astype(np.int64)
    cells += 1 << 20  # non-negative for points slightly outside the image
    return (cells[:, 1] << 32) | cells[:, 0]


def merge_image(xy: np.ndarray, weights: np.ndarray, lattice: np.ndarray, scale, conf: Mapping,
                max_kps: int | None = None):
    """Merge the observations of one image into keypoints.

    Args:
        xy: (N, 2) observations, original pixels (pixel centres at integers).
        weights: (N,) match scores.
        lattice: (N,) bool, True for observations from CasP's first (lattice) input.
        scale: (2,) original size / network size of this image.
    Returns:
        keypoints (K, 2) float32, scores (K,) float32 (accumulated weight, descending),
        ids (N,) int32 keypoint index of each observation (-1 = dropped).
    """
    xy = np.asarray(xy, np.float64)
    n = len(xy)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), _EMPTY_IDS
    scale = np.asarray(scale, np.float64)
    w = np.maximum(np.asarray(weights, np.float64), conf["min_score"])
    lattice = np.asarray(lattice, bool)
    phase = lattice_phase(original_to_resized(xy[lattice], scale))
    keys = cell_ids(xy, scale, phase, int(conf["cell_size"]))
    uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    wsum = np.bincount(inv, w, minlength=len(uniq))
    pos = np.stack([np.bincount(inv, w * xy[:, i], minlength=len(uniq)) for i in (0, 1)], -1)
    pos /= wsum[:, None]
    # Exactness: a cell whose observations all share one position keeps it bit-exactly.
    same = np.ones(len(uniq), bool)
    for i in (0, 1):
        np.logical_and(same, np.bincount(inv, (xy[:, i] != xy[first[inv], i]), len(uniq)) == 0,
                       out=same)
    pos[same] = xy[first[same]]
    order = np.argsort(-wsum, kind="stable")  # cells are key-sorted, so ties break by position
    if max_kps is not None and len(order) > max_kps:
        order = order[:max_kps]
    rank = np.full(len(uniq), -1, np.int64)
    rank[order] = np.arange(len(order))
    ids = rank[inv]
    keypoints = pos[order].astype(np.float32)
    if len(order) < len(uniq) and len(order):
        dropped = np.flatnonzero(ids < 0)
        radius = float(conf["max_error"]) * float(scale.mean())
        dist, nn = cKDTree(keypoints).query(xy[dropped], k=1, distance_upper_bound=radius)
        ok = np.isfinite(dist)
        ids[dropped[ok]] = nn[ok]
    return keypoints, wsum[order].astype(np.float32), ids.astype(np.int32)


def raw_keypoints(xy: np.ndarray, weights: np.ndarray, max_kps: int | None = None):
    """Keep every observation as a keypoint (bit-identical duplicates merge); same outputs as
    :func:`merge_image`. Used for query images in reference mode."""
    xy = np.asarray(xy, np.float32)
    if len(xy) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), _EMPTY_IDS
    uniq, inv = np.unique(xy, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    wsum = np.bincount(inv, np.asarray(weights, np.float64), minlength=len(uniq))
    order = np.argsort(-wsum, kind="stable")
    if max_kps is not None:
        order = order[:max_kps]
    rank = np.full(len(uniq), -1, np.int64)
    rank[order] = np.arange(len(order))
    return uniq[order], wsum[order].astype(np.float32), rank[inv].astype(np.int32)


def snap_to_fixed(xy: np.ndarray, fixed: np.ndarray, radius: float) -> np.ndarray:
    """(N,) int32 index of the nearest fixed keypoint within ``radius`` px (else -1)."""
    if len(xy) == 0 or len(fixed) == 0:
        return np.full(len(xy), -1, np.int32)
    dist, nn = cKDTree(np.asarray(fixed, np.float64)).query(
        np.asarray(xy, np.float64), k=1, distance_upper_bound=radius)
    return np.where(np.isfinite(dist), nn, -1).astype(np.int32)


def one_to_one(ids0: np.ndarray, ids1: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices of the raw matches kept by a greedy (by descending score) one-to-one assignment.

    Matches with an id of -1 on either side are dropped. Implemented as iterated mutual-best
    selection, which yields exactly the greedy matching; ties break by raw index.
    """
    cand = np.flatnonzero((ids0 >= 0) & (ids1 >= 0))
    order = cand[np.lexsort((cand, -np.asarray(scores, np.float64)[cand]))]  # best first
    keep = []
    while len(order):
        a, b = ids0[order], ids1[order]
        # first occurrence in best-first order = best remaining match of that keypoint
        _, first_a = np.unique(a, return_index=True)
        _, first_b = np.unique(b, return_index=True)
        best = np.zeros(len(order), bool)
        best[np.intersect1d(first_a, first_b)] = True
        chosen = order[best]
        keep.append(chosen)
        used_a = np.isin(a, ids0[chosen])
        used_b = np.isin(b, ids1[chosen])
        order = order[~(used_a | used_b)]
    return np.sort(np.concatenate(keep)) if keep else np.zeros(0, np.int64)


def build_matches0(ids0: np.ndarray, ids1: np.ndarray, scores: np.ndarray, num_keypoints0: int):
    """hloc ``matches0`` (K0,) int32 padded with -1 and ``matching_scores0`` (K0,) float32."""
    keep = one_to_one(ids0, ids1, scores)
    matches0 = np.full(num_keypoints0, -1, np.int32)
    scores0 = np.zeros(num_keypoints0, np.float32)
    matches0[ids0[keep]] = ids1[keep]
    scores0[ids0[keep]] = np.asarray(scores, np.float32)[keep]
    return matches0, scores0


# ----------------------------------------------------------------------------- streaming driver
class IdsStore:
    """Flat on-disk int32 array holding, per pair and side, the keypoint id of each raw match."""

    def __init__(self, counts: Sequence[int], directory: Path | None = None):
        counts = np.asarray(counts, np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(2 * counts)]) * 4
        self.counts = counts
        fd, name = tempfile.mkstemp(prefix="casp_ids_", suffix=".bin",
                                    dir=None if directory is None else str(directory))
        self.fd, self.path = fd, Path(name)
        os.ftruncate(fd, int(self.offsets[-1]))

    def put(self, pair: int, side: int, ids: np.ndarray) -> None:
        ids = np.ascontiguousarray(ids, np.int32)
        assert len(ids) == self.counts[pair]
        os.pwrite(self.fd, ids.tobytes(), int(self.offsets[pair] + side * 4 * self.counts[pair]))

    def get(self, pair: int, side: int) -> np.ndarray:
        n = int(self.counts[pair])
        buf = os.pread(self.fd, 4 * n, int(self.offsets[pair] + side * 4 * n))
        return np.frombuffer(buf, np.int32).copy()

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
            self.path.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _new_keypoints(xy, w, lattice, scale, conf, max_kps, raw: bool, merge_image_fn):
    """Keypoints for observations that no existing keypoint takes: (K, 2), (K,), ids (N,)."""
    if raw:
        return raw_keypoints(xy, w, max_kps)
    if merge_image_fn is not None:
        kpts, ids = merge_image_fn(xy, w, max_kps)
        return kpts, np.ones(len(kpts), np.float32), ids
    return merge_image(xy, w, lattice, scale, conf, max_kps)


@dataclass
class PairRecord:
    """One matched pair as CasP saw it: ``name0`` is the lattice (first) input, ``name1`` the
    refined one; ``swapped`` says the pairs file lists them the other way round."""
    name0: str
    name1: str
    num_matches: int
    swapped: bool = False


def merge(pairs: Sequence[PairRecord],
          read_side: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
          scales: Mapping[str, np.ndarray],
          write_features: Callable[[str, np.ndarray, np.ndarray], None],
          write_matches: Callable[[str, str, np.ndarray, np.ndarray], None],
          conf: Mapping | None = None, max_kps: int | None = None,
          fixed: Mapping[str, np.ndarray] | None = None,
          extend: Mapping[str, tuple[np.ndarray, np.ndarray | None]] | None = None,
          images: Iterable[str] | None = None, tmp_dir: Path | None = None,
          progress: bool = True, queries_raw: bool = True,
          merge_image_fn: Callable[[np.ndarray, np.ndarray, int | None],
                                   tuple[np.ndarray, np.ndarray]] | None = None) -> dict:
    """Streaming merge of all pairs (see the module docstring).

    Args:
        pairs: the matched pairs in output order.
        read_side: ``(pair index, side) -> (xy (M, 2) original pixels, scores (M,))`` of the raw
            matches of that pair (side 0 = CasP's first input).
        scales: image name -> (2,) original / network size.
        write_features: called once per image, in ``images`` order, with ``(name, keypoints (K, 2)
            float32, scores (K,) float32)``; fixed images get their fixed array back unchanged.
        write_matches: called once per pair, in order, with ``(name0, name1, matches0, scores0)``
            in the pairs-file orientation.
        fixed: image name -> fixed keypoints (reference mode); other images are queries kept raw
            (``queries_raw``) or made as in mapping mode (``queries_raw=False``: new images added
            to outputs whose images stay fixed). ``None`` = mapping mode (every image merged).
        extend: image name -> (keypoints (K, 2), scores (K,) or None) of images that already have
            keypoints which may grow (extending existing outputs): observations snap to the nearest
            existing keypoint within ``max_error``; the others make new keypoints (as the image
            would get without ``extend``: merged, or raw in reference mode) appended after the K
            existing ones, which keep their positions, order and indices. With ``max_kps`` the
            total is capped (existing keypoints always stay).
        images: order in which images are processed (default: sorted names).
        merge_image_fn: ``(xy (N, 2), weights (N,), max_kps) -> (keypoints (K, 2), ids (N,))``
            used instead of :func:`merge_image` for the images that are merged (comparison
            baselines, e.g. ``benchmarks/hloc_merge.py``); ``None`` = this module's merge.
    Returns:
        statistics: number of keypoints per image and of matches.
    """
    conf = {**default_conf, **(conf or {})}
    occurrences, order = _occurrences(pairs, images)
    num_kps: dict[str, int] = {}
    stats = {"keypoints": num_kps, "matches": 0}
    with IdsStore([r.num_matches for r in pairs], tmp_dir) as store:
        for name in tqdm(order, desc="merge keypoints", unit="image", disable=not progress,
                         mininterval=2):
            occ = occurrences[name]
            chunks = [read_side(p, side) for p, side in occ]
            kpts, kp_scores, ids = _image_keypoints(name, chunks, occ, scales, conf, max_kps,
                                                    fixed, extend, merge_image_fn, queries_raw)
            write_features(name, kpts, kp_scores)
            num_kps[name] = len(kpts)
            start = 0
            for (p, side), c in zip(occ, chunks):
                store.put(p, side, ids[start:start + len(c[1])])
                start += len(c[1])
            del chunks, ids
        stats["matches"] = _write_pair_matches(pairs, store, read_side, num_kps, write_matches,
                                               progress)
    return stats


def _occurrences(pairs: Sequence[PairRecord], images: Iterable[str] | None
                 ) -> tuple[dict[str, list[tuple[int, int]]], list[str]]:
    """``({image: [(pair index, side), ...]}, processing order)``."""
    occurrences: dict[str, list[tuple[int, int]]] = {}
    for p, rec in enumerate(pairs):
        occurrences.setdefault(rec.name0, []).append((p, 0))
        occurrences.setdefault(rec.name1, []).append((p, 1))
    order = sorted(occurrences) if images is None else list(images)
    if set(order) != set(occurrences):
        raise ValueError("`images` must list exactly the images of the pairs")
    return occurrences, order


def _image_keypoints(name: str, chunks: list, occ: list[tuple[int, int]], scales: Mapping,
                     conf: Mapping, max_kps: int | None, fixed: Mapping | None,
                     extend: Mapping | None, merge_image_fn, queries_raw: bool = True):
    """``(keypoints, scores or None, ids of the observations)`` of one image from its raw
    observations ``chunks`` (one ``(xy, scores)`` per occurrence): snapped to its fixed
    keypoints, extending its existing ones, or new (merged, or raw)."""
    xy = np.concatenate([c[0] for c in chunks]).reshape(-1, 2) if chunks else np.zeros((0, 2))
    w = np.concatenate([c[1] for c in chunks]) if chunks else np.zeros(0)
    lattice = np.concatenate([np.full(len(c[1]), side == 0) for c, (_, side)
                              in zip(chunks, occ)]) if chunks else np.zeros(0, bool)
    scale = np.asarray(scales[name], np.float64)
    radius = float(conf["max_error"]) * float(scale.mean())
    # queries in reference mode, and refined-only images with raw_refined, stay raw
    raw = (fixed is not None and queries_raw) or bool(conf["raw_refined"] and not lattice.any())
    if fixed is not None and name in fixed:
        kpts = fixed[name]
        return kpts, None, snap_to_fixed(xy, kpts, radius)
    if extend is not None and name in extend:
        base, base_scores = extend[name]
        base = np.asarray(base, np.float32).reshape(-1, 2)
        ids = snap_to_fixed(xy, base, radius)
        rest = np.flatnonzero(ids < 0)
        cap = None if max_kps is None else max(0, max_kps - len(base))
        new, new_scores, new_ids = _new_keypoints(
            xy[rest], w[rest], lattice[rest], scale, conf, cap, raw, merge_image_fn)
        ids[rest] = np.where(new_ids >= 0, new_ids + len(base), -1)
        if base_scores is None:
            base_scores = np.ones(len(base), np.float32)
        kpts = np.concatenate([base, new]) if len(new) else base
        kp_scores = (np.concatenate([np.asarray(base_scores, np.float32), new_scores])
                     if len(new) else base_scores)
        return kpts, kp_scores, ids
    return _new_keypoints(xy, w, lattice, scale, conf, max_kps, raw, merge_image_fn)


def _write_pair_matches(pairs: Sequence[PairRecord], store, read_side, num_kps: Mapping[str, int],
                        write_matches, progress: bool) -> int:
    """Build and write the matches of every pair, in order, in the pairs-file orientation;
    returns the number of matches."""
    total = 0
    for p, rec in enumerate(tqdm(pairs, desc="build matches", unit="pair", disable=not progress,
                                 mininterval=2)):
        ids0, ids1 = store.get(p, 0), store.get(p, 1)
        scores = read_side(p, 0)[1] if rec.num_matches else np.zeros(0, np.float32)
        a, b = rec.name0, rec.name1
        if rec.swapped:
            ids0, ids1, a, b = ids1, ids0, b, a
        matches0, scores0 = build_matches0(ids0, ids1, scores, num_kps[a])
        total += int((matches0 >= 0).sum())
        write_matches(a, b, matches0, scores0)
    return total
