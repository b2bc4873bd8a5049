"""Pairs of database images from their poses alone (for reference models without 3D points).

    python -m casp_hloc.pairs_from_poses --model ref_model --output pairs-db-poses20.txt \\
        --num_matched 20 [--max_angle 45]

For a reference model that has camera poses but no 3D points (from a rig, a GNSS/INS log or
another tool), covisibility cannot be counted. Instead, for every registered image, the other
images whose viewing direction (optical axis) differs by at most ``max_angle`` degrees are
ranked by the distance between the camera centres, and the ``num_matched`` nearest are
written as ``image other`` lines (ties broken by name). Images with fewer such neighbours are
completed with the nearest of the remaining images when ``fill`` is on (the pairs then still
connect the model). Both orientations of a pair may appear (consumers deduplicate).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from . import colmap
from .utils.cli import print_main, run as run_cli_main
from .utils.parsers import write_pairs

logger = logging.getLogger("casp_hloc")


def pairs_from_poses(names: list[str], centers: np.ndarray, directions: np.ndarray,
                     num_matched: int, max_angle: float = 45.0, fill: bool = True
                     ) -> tuple[list[tuple[str, str]], dict]:
    """The pairs (see the module docstring) of images ``names`` with camera centres (N,3) and
    unit viewing directions (N,3) in one world frame; returns ``(pairs, counts)``."""
    if num_matched < 1:
        raise ValueError(f"num_matched must be >= 1, got {num_matched}")
    n = len(names)
    c = np.asarray(centers, np.float64).reshape(n, 3)
    d = np.asarray(directions, np.float64).reshape(n, 3)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    ok_angle = cos >= np.cos(np.deg2rad(max_angle))
    order_names = np.argsort(np.array(names, dtype=object))
    rank_name = np.empty(n, np.int64)
    rank_name[order_names] = np.arange(n)
    pairs, filled, short = [], 0, 0
    for i in order_names:
        others = np.array([j for j in range(n) if j != i], np.int64)
        if not len(others):
            continue
        key = np.lexsort((rank_name[others], dist[i, others]))
        ranked = others[key]
        good = [j for j in ranked if ok_angle[i, j]][:num_matched]
        if len(good) < num_matched:
            short += 1
            if fill:
                extra = [j for j in ranked if not ok_angle[i, j]][:num_matched - len(good)]
                filled += len(extra)
                good += extra
        pairs += [(names[i], names[j]) for j in good]
    counts = {"images": n, "pairs": len(pairs), "images_with_few_neighbours": short,
              "pairs_beyond_max_angle": filled}
    return pairs, counts


def main(model: Path, output: Path, num_matched: int, max_angle: float = 45.0,
         fill: bool = True, rotation_threshold: float | None = None) -> Path:
    """Write the pose-based pairs of the registered images of ``model`` into ``output``.

    ``rotation_threshold`` (hloc's name) sets ``max_angle``; note that the angle compared here
    is that between the viewing directions, hloc's is the full relative rotation (the same for
    cameras that differ by yaw and pitch only, smaller here when they also roll)."""
    if rotation_threshold is not None:
        max_angle = float(rotation_threshold)
    logger.info("Reading the COLMAP model %s...", model)
    rec = colmap.read_model(model, with_points2D=False)
    ims = sorted((im for im in rec.images.values() if im.registered), key=lambda im: im.name)
    if len(ims) < 2:
        raise ValueError(f"Model {model} has {len(ims)} registered image(s): pairs need at "
                         "least 2")
    pairs, counts = pairs_from_poses([im.name for im in ims],
                                     np.array([im.center for im in ims]),
                                     np.array([im.R[2] for im in ims]), num_matched,
                                     max_angle, fill)
    logger.info("Found %d pairs from the poses of %d images (the %d nearest cameras with a "
                "viewing direction within %g deg; %d image(s) had fewer such neighbours%s).",
                counts["pairs"], counts["images"], num_matched, max_angle,
                counts["images_with_few_neighbours"],
                f", completed with {counts['pairs_beyond_max_angle']} nearer pairs beyond the "
                "angle" if counts["pairs_beyond_max_angle"] else "")
    return write_pairs(output, pairs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.pairs_from_poses",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model directory")
    parser.add_argument("--output", type=Path, required=True, help="pairs file to write")
    parser.add_argument("--num_matched", type=int, required=True, help="pairs per image")
    parser.add_argument("--max_angle", "--rotation_threshold", type=float, default=45.0,
                        dest="max_angle",
                        help="largest viewing-direction difference in degrees, default "
                             "%(default)s (--rotation_threshold: hloc's name)")
    parser.add_argument("--no_fill", dest="fill", action="store_false",
                        help="do not complete images with too few neighbours within the angle")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
