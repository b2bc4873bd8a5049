"""All pairs of a set of images (or every query x every reference) -> an hloc pairs file.

    python -m casp_hloc.pairs_from_exhaustive --image_dir images/ --output pairs.txt
    python -m casp_hloc.pairs_from_exhaustive --image_list q.txt --ref_dir db/ --output p.txt

Image names are POSIX paths relative to the image root (the root itself is not written).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from .utils import h5
from .utils.image import list_images
from .utils.parsers import parse_image_list, write_pairs
from .utils.cli import print_main, run as run_cli_main

logger = logging.getLogger("casp_hloc")


def _collect(image_list, image_dir, features, what: str) -> list[str] | None:
    given = [x is not None for x in (image_list, image_dir, features)]
    if sum(given) > 1:
        flags = ("image_list", "image_dir", "features") if what == "image" else (
            "ref_list", "ref_dir", "ref_features")
        raise ValueError("Give at most one of " + ", ".join("--" + f for f in flags))
    if image_list is not None:
        if isinstance(image_list, (str, Path)):
            return parse_image_list(image_list, with_intrinsics=False)
        names = [str(n) for n in image_list]
        if not names:
            raise ValueError(f"The {what} image list is empty")
        return names
    if image_dir is not None:
        return list_images(image_dir)
    if features is not None:
        names = h5.list_h5_names(features)
        if not names:
            raise ValueError(f"No images in features file {features}")
        return names
    return None


def main(output: Path, image_list: Path | list[str] | None = None, image_dir: Path | None = None,
         features: Path | None = None, ref_list: Path | list[str] | None = None,
         ref_dir: Path | None = None, ref_features: Path | None = None) -> Path:
    """Write every unordered pair of the images (``i < j`` in list order), or, when references
    are given, every (query, reference) pair with the query first. Returns ``output``."""
    output = Path(output)
    names_q = _collect(image_list, image_dir, features, "image")
    if names_q is None:
        raise ValueError("Provide the images: --image_list, --image_dir or --features")
    names_ref = _collect(ref_list, ref_dir, ref_features, "ref")
    if len(set(names_q)) != len(names_q):
        raise ValueError("The image list contains duplicate names")
    if names_ref is None:
        pairs = [(names_q[i], names_q[j]) for i in range(len(names_q))
                 for j in range(i + 1, len(names_q))]
    else:
        pairs = [(q, r) for q in names_q for r in names_ref if q != r]
    logger.info("Found %d pairs.", len(pairs))
    return write_pairs(output, pairs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.pairs_from_exhaustive",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--output", type=Path, required=True, help="pairs file to write")
    parser.add_argument("--image_list", type=Path, help="text file, one image name per line")
    parser.add_argument("--image_dir", type=Path, help="take all images below this directory")
    parser.add_argument("--features", type=Path, help="take the images of this features h5")
    parser.add_argument("--ref_list", type=Path, help="reference images (query x reference mode)")
    parser.add_argument("--ref_dir", type=Path, help="reference images below this directory")
    parser.add_argument("--ref_features", type=Path, help="reference images of this features h5")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
