"""COLMAP SIFT features + mutual nearest-neighbour matches, written as hloc files.

    python -m casp_hloc.match_sift --image_dir DIR --features feats-sift.h5 --matches matches-sift.h5 \\
        [--pairs pairs.txt] [--image_list list.txt]

A baseline that needs no CasP weights: the files have the layout of :mod:`casp_hloc.match_pairs`
(and hloc's), so ``reconstruct --features --matches``, ``triangulation`` and ``localize_sfm`` take
them as they are.

* Features: COLMAP's CPU SIFT (:func:`casp_hloc.colmap.sift_extractor`) on the grey image at full
  resolution, at most ``max_num_features`` keypoints (one orientation each), stored with
  ``scores`` = the keypoint scale and ``image_size``; keypoints in the hloc convention (pixel
  centres at integers).
* Matches: RootSIFT descriptors (COLMAP's L1-root normalisation, L2-normalised here), nearest
  neighbours both ways; a match is kept if it is mutual and passes Lowe's ratio test
  (``ratio``: best / second-best descriptor distance). ``matching_scores0`` = cosine similarity.
  Deterministic (no randomness).
* Pairs: the ``--pairs`` file, or all pairs of the images (exhaustive) when omitted.

Each image and pair already in the output files is skipped (resumable); the files' provenance
records the conf, and another conf refuses unless ``overwrite``.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import colmap
from .conf import merge, parse_overrides
from .utils import h5, records
from .utils.cli import add_image_dir, parse_args, run as run_cli_main
from .utils.image import list_images, read_image
from .utils.parsers import parse_image_list, parse_pairs, shown

logger = logging.getLogger("casp_hloc")

confs = {
    "sift": {
        "max_num_features": 4096,
        "peak_threshold": None,   # None: COLMAP's default (0.0067)
        "ratio": 0.8,             # Lowe's ratio test on descriptor distances (1.0 = off)
        "num_threads": 1,
    },
}


def mutual_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8
              ) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of two descriptor sets (K0,D), (K1,D) (L2-normalised here)
    with a ratio test; returns ``matches0`` (K0,) int32 (-1 = unmatched) and the cosine
    similarity of each match (K0,) float32 (0 where unmatched)."""
    m0 = np.full(len(desc0), -1, np.int32)
    s0 = np.zeros(len(desc0), np.float32)
    if len(desc0) < 2 or len(desc1) < 2:
        return m0, s0
    a = desc0.astype(np.float32)
    b = desc1.astype(np.float32)
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    sim = a @ b.T
    rows = np.arange(len(a))
    best = np.argmax(sim, axis=1)
    s_best = sim[rows, best]
    back = np.argmax(sim, axis=0)
    sim[rows, best] = -np.inf
    s_second = sim.max(axis=1)
    # unit vectors: distance^2 = 2 - 2 * cosine
    d_best = np.sqrt(np.maximum(2 - 2 * s_best, 0))
    d_second = np.sqrt(np.maximum(2 - 2 * s_second, 0))
    keep = (back[best] == rows) & (d_best <= ratio * d_second)
    m0[keep] = best[keep]
    s0[keep] = s_best[keep]
    return m0, s0


def main(image_dir: Path, features: Path, matches: Path, pairs: Path | None = None,
         image_list: Path | None = None, conf: dict | None = None,
         overwrite: bool = False) -> Path:
    """Extract SIFT for every image of the pairs (or of ``image_dir``/``image_list``) into
    ``features`` and match every pair into ``matches``; returns ``matches``."""
    conf = merge(confs["sift"], conf or {})
    images, features, matches = Path(image_dir), Path(features), Path(matches)
    if features.absolute() == matches.absolute():
        raise ValueError(f"The features and matches outputs must be different files: {features}")
    if pairs is not None:
        pair_list = parse_pairs(pairs)
    else:
        names = (parse_image_list(image_list, with_intrinsics=False) if image_list is not None
                 else list_images(images))
        pair_list = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        if not pair_list:
            raise ValueError(f"SIFT matching needs at least 2 images, found {len(names)} in "
                             f"{images}")
    names = sorted({n for p in pair_list for n in p})
    for n in names:
        if not (images / n).is_file():
            raise FileNotFoundError(f"Image {shown(n)} does not exist in {images}")
    record = {"step": "casp_hloc.match_sift", "conf": conf}
    for path in (features, matches):
        if path.exists():
            old = h5.read_provenance(path)
            if overwrite:
                path.unlink()
            elif old is not None:
                records.refuse_changed(old, record, path, keys=("conf",))
    features.parent.mkdir(parents=True, exist_ok=True)
    matches.parent.mkdir(parents=True, exist_ok=True)
    extract = None
    descriptors: dict[str, np.ndarray] = {}
    num_kps = []
    with h5.open_h5(features, "a") as ff:
        for n in tqdm(names, desc="SIFT", unit="image"):
            if h5.has_keypoints(ff, n) and "descriptors" in ff[n] and not overwrite:
                descriptors[n] = ff[n]["descriptors"][()].T
                continue
            if extract is None:
                extract = colmap.sift_extractor(conf["max_num_features"],
                                                peak_threshold=conf["peak_threshold"],
                                                num_threads=conf["num_threads"])
            img = read_image(images / n, grayscale=True)
            kp, scales, desc = extract(img)
            h5.write_features(ff, n, kp, scales, (img.shape[1], img.shape[0]))
            ff[n].create_dataset("descriptors", data=desc.T)  # (D, K) as hloc stores them
            descriptors[n] = desc
            num_kps.append(len(kp))
        h5.write_provenance(ff, record)
    if num_kps:
        logger.info("SIFT: %d images, %.0f keypoints per image (min %d, max %d).", len(num_kps),
                    np.mean(num_kps), min(num_kps), max(num_kps))
    counts = []
    with h5.open_h5(matches, "a") as fm:
        for a, b in tqdm(pair_list, desc="SIFT matching", unit="pair"):
            if h5.has_pair(fm, a, b) and not overwrite:
                continue
            m0, s0 = mutual_nn(descriptors[a], descriptors[b], conf["ratio"])
            h5.write_matches(fm, a, b, m0, s0, num_keypoints1=len(descriptors[b]))
            counts.append(int((m0 >= 0).sum()))
        h5.write_provenance(fm, record)
    if counts:
        logger.info("SIFT matching: %d pairs, %.0f mutual matches per pair (min %d, max %d; "
                    "ratio test %.2f).", len(counts), np.mean(counts), min(counts), max(counts),
                    conf["ratio"])
    return matches


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.match_sift",
                                     description=__doc__.split("\n")[0])
    add_image_dir(parser, "image directory")
    parser.add_argument("--features", type=Path, required=True, help="features h5 to write")
    parser.add_argument("--matches", type=Path, required=True, help="matches h5 to write")
    parser.add_argument("--pairs", type=Path, default=None,
                        help="pairs file, default: all pairs of the images")
    parser.add_argument("--image_list", type=Path, default=None,
                        help="without --pairs: only these images (one name per line)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("overrides", nargs="*", default=[],
                        help="conf overrides key=value, e.g. max_num_features=8192")
    return parser


def cli(argv=None) -> Path:
    args = vars(parse_args(build_parser(), argv))
    conf = merge(confs["sift"], parse_overrides(args.pop("overrides")))
    out = main(conf=conf, **args)
    print(f"SIFT features -> {args['features']}, matches -> {out}")
    return out


if __name__ == "__main__":
    run_cli_main(cli)
