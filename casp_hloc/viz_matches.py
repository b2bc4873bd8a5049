"""Draw the matches of image pairs straight from hloc features + matches files.

    python -m casp_hloc.viz_matches --image_dir IMAGES --features feats.h5 --matches matches.h5 \\
        --pairs pairs.txt --output_dir outputs/matches_png [--max_lines 400]

One side-by-side picture per pair (``<name0>__<name1>.png``, ``/`` flattened), lines coloured by
the matching score; any hloc-format files (ours, hloc's), nothing recomputed.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from tqdm import tqdm

from .utils import h5
from .utils.cli import print_main, run as run_cli_main
from .utils.image import read_image
from .utils.parsers import parse_pairs
from .utils.viz import draw_matches, save_image

logger = logging.getLogger("casp_hloc")


def draw_pair(image_dir: Path, features: Path, matches: Path, name0: str, name1: str,
              output: Path, max_lines: int = 400) -> Path:
    """The picture of one pair's stored matches, written to ``output``."""
    m, scores = h5.get_matches(matches, name0, name1)
    k0, k1 = h5.read_keypoints(features, name0), h5.read_keypoints(features, name1)
    if len(m) and (m[:, 0].max() >= len(k0) or m[:, 1].max() >= len(k1)):
        raise ValueError(f"Pair ({name0}, {name1}) in {matches} indexes keypoints beyond those of "
                         f"{features} ({len(k0)}, {len(k1)}): not the features file it was made "
                         "with")
    canvas = draw_matches(read_image(Path(image_dir) / name0), read_image(Path(image_dir) / name1),
                          k0[m[:, 0]], k1[m[:, 1]], scores, max_lines=max_lines,
                          title=f"{name0} - {name1}: {len(m)} matches")
    return save_image(output, canvas)


def main(image_dir: Path, features: Path, matches: Path, pairs: Path, output_dir: Path,
         max_lines: int = 400) -> Path:
    """Draw every pair of ``pairs`` into ``output_dir``; returns ``output_dir``."""
    if max_lines < 1:
        raise ValueError(f"max_lines must be >= 1, got {max_lines}")
    output_dir = Path(output_dir)
    pair_list = parse_pairs(pairs)
    for a, b in tqdm(pair_list, desc="draw matches", unit="pair"):
        draw_pair(image_dir, features, matches, a, b,
                  output_dir / f"{h5.flat_name(a)}__{h5.flat_name(b)}.png", max_lines)
    logger.info("Drew %d pairs into %s", len(pair_list), output_dir)
    return output_dir


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.viz_matches",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--image_dir", type=Path, required=True, help="image root")
    parser.add_argument("--features", type=Path, required=True, help="features h5")
    parser.add_argument("--matches", type=Path, required=True, help="matches h5")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs to draw")
    parser.add_argument("--output_dir", type=Path, required=True, help="where the pictures go")
    parser.add_argument("--max_lines", type=int, default=400,
                        help="most confident matches drawn per pair, default %(default)s")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
