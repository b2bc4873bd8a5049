"""Match two images with CasP and write a side-by-side match picture.

    python -m casp_hloc.match_image_pair IMG0 IMG1 --out matches.png [--weights W] [--resize_max N]

With ``--demo`` instead of two images it renders a synthetic pair of its own (no data needed).
Keypoints are in original-image pixels, pixel centres at integers (hloc convention).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from .utils.image import read_image
from .utils.viz import draw_matches, save_image
from .utils.cli import parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")


def demo_pair(seed: int = 0, width: int = 640, height: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """Two rendered views of :mod:`casp_hloc.synthetic`'s textured scene (no files needed)."""
    from .synthetic import look_at, intrinsics, make_scene

    scene = make_scene(seed)
    K = intrinsics(width, height, 60.0)
    target = np.array([0.0, 0.0, 0.8])
    R0, t0 = look_at(np.array([5.5, -1.5, 1.8]), target)
    R1, t1 = look_at(np.array([5.0, 1.5, 2.0]), target)
    img0, _ = scene.render(K, width, height, R0, t0)
    img1, _ = scene.render(K, width, height, R1, t1)
    return img0, img1


def main(image0: Path | None, image1: Path | None, out: Path, weights: str | None = None,
         resize_max: int | None = 1024, threshold: float | None = None, demo: bool = False,
         device: str | None = None) -> Path:
    from .matchers import CasPMatcher

    if demo:
        img0, img1 = demo_pair()
    else:
        if image0 is None or image1 is None:
            raise ValueError("Give two images, or --demo")
        img0, img1 = read_image(image0), read_image(image1)
    matcher = CasPMatcher(weights=weights, resize_max=resize_max, device=device,
                          threshold=threshold)
    result = matcher.match(img0, img1)
    n = len(result["scores"])
    picture = draw_matches(img0, img1, result["keypoints0"], result["keypoints1"],
                           result["scores"], title=f"CasP ({matcher.model_name}): {n} matches")
    save_image(out, picture)
    logger.info("%d matches; picture written to %s", n, out)
    return Path(out)


def cli(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("image0", type=Path, nargs="?", help="first image")
    parser.add_argument("image1", type=Path, nargs="?", help="second image")
    parser.add_argument("--out", type=Path, default=Path("matches.png"),
                        help="output picture, default: %(default)s")
    parser.add_argument("--weights", default=None,
                        help="weights name or .pth path, default: the shipped casp_hloc weights")
    parser.add_argument("--resize_max", type=int, default=1024,
                        help="long side fed to the network, default: %(default)s")
    parser.add_argument("--threshold", type=float, default=None,
                        help="coarse confidence threshold, default: the weights' recommended value")
    parser.add_argument("--demo", action="store_true",
                        help="match a synthetic pair rendered by the project itself")
    parser.add_argument("--device", default=None, help="torch device, default: cuda if available")
    args = parse_args(parser, argv)
    out = main(**vars(args))
    print(f"wrote {out}")


if __name__ == "__main__":
    run_cli_main(cli)
