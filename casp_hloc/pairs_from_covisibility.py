"""Pairs of covisible images from a COLMAP model (top-k by number of shared 3D points).

    python -m casp_hloc.pairs_from_covisibility --model sfm_sift --output pairs-db-covis20.txt \\
        --num_matched 20

For every image with 3D points, the ``num_matched`` images sharing the most 3D points with
it (ties broken by name) are written as ``image other`` lines; both orientations of a pair
may appear (consumers deduplicate). Images without covisible images are skipped (counted).
``exclude`` (names) leaves images out as if they were removed from the model, their
observations with them (hloc's 7-Scenes reference: the full model without its test images).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Iterable

from tqdm import tqdm

from . import colmap
from .utils.cli import print_main, run as run_cli_main
from .utils.parsers import write_pairs

logger = logging.getLogger("casp_hloc")


def main(model: Path, output: Path, num_matched: int, exclude: Iterable[str] | None = None
         ) -> Path:
    """Write the top-``num_matched`` covisible images of every image of ``model`` (but those
    named in ``exclude``, which are never paired either)."""
    if num_matched < 1:
        raise ValueError(f"num_matched must be >= 1, got {num_matched}")
    logger.info("Reading the COLMAP model %s...", model)
    rec = colmap.read_model(model)
    excluded = set(exclude or ())
    kept = [i for i in rec.images if rec.images[i].name not in excluded]
    if excluded:
        logger.info("Covisibility of %d of the %d images (%d excluded).", len(kept),
                    len(rec.images), len(rec.images) - len(kept))
    covis = colmap.covisibility(rec, kept)
    pairs, lonely = [], 0
    for iid in tqdm(sorted(kept, key=lambda i: rec.images[i].name), desc="Covisibility",
                    unit="image"):
        counts = {j: n for j, n in covis.get(iid, {}).items()
                  if rec.images[j].name not in excluded}
        if not counts:
            lonely += 1
            continue
        ranked = sorted(counts.items(), key=lambda kv: (-kv[1], rec.images[kv[0]].name))
        name = rec.images[iid].name
        pairs += [(name, rec.images[j].name) for j, _ in ranked[:num_matched]]
    if lonely:
        logger.warning("%d image(s) share no 3D point with any other image", lonely)
    logger.info("Found %d pairs.", len(pairs))
    return write_pairs(output, pairs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.pairs_from_covisibility",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model directory")
    parser.add_argument("--output", type=Path, required=True, help="pairs file to write")
    parser.add_argument("--num_matched", type=int, required=True, help="pairs per image")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
