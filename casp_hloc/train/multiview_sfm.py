"""A multi-view training set from a folder of overlapping photos: a COLMAP SIFT model whose tracks
are the sparse ground truth of :class:`casp_hloc.train.multiview.TrackPairs`.

    python -m casp_hloc.train.multiview_sfm --image_dir PHOTOS --outputs SETS/street

writes ``OUTPUTS/pairs.txt`` (exhaustive), ``feats-sift.h5`` / ``matches-sift.h5``
(:mod:`casp_hloc.match_sift`) and ``OUTPUTS/sfm`` (:mod:`casp_hloc.reconstruction`, the largest
model), then prints the ``multiview.sets`` entry to give the trainer. A set whose model is already
there is reused (``--overwrite`` rebuilds it). Keep evaluation scenes (the protocol's Strecha,
sacre_coeur, homography and ScanNet data) out: their images would leak into training.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from .. import match_sift, pairs_from_exhaustive, reconstruction
from ..datasets.common import missing_model_files
from ..utils.cli import add_image_dir, parse_args, run as run_cli_main
from ..utils.image import list_images

logger = logging.getLogger("casp_hloc")

confs = {
    # match_sift: overrides of casp_hloc.match_sift's preset; the mapper is reconstruct's preset
    "sift": {"match_sift": {}, "min_images": 2, "max_images": 200},
}


def set_entry(outputs: Path, image_dir: Path) -> list[str]:
    """The ``[model_dir, image_dir]`` pair that ``multiview.sets`` takes."""
    return [str(Path(outputs).resolve() / "sfm"), str(Path(image_dir).resolve())]


def main(image_dir: Path, outputs: Path, conf: dict | None = None, overwrite: bool = False) -> Path:
    """Build (or reuse) the SIFT model of ``image_dir`` under ``outputs``; returns the model
    directory ``outputs/sfm``. Raises ``ValueError`` for a folder with too few or too many images
    and ``RuntimeError`` when no model registers two images."""
    from ..conf import merge

    conf = merge(confs["sift"], conf or {})
    image_dir, outputs = Path(image_dir), Path(outputs)
    sfm = outputs / "sfm"
    if not overwrite and not missing_model_files(sfm):
        logger.info("Multi-view set %s: reusing the model in %s (--overwrite rebuilds it)", image_dir, sfm)
        return sfm
    if not image_dir.is_dir():
        raise ValueError(f"{image_dir}: not a folder of images")
    names = list_images(image_dir)
    if not conf["min_images"] <= len(names) <= conf["max_images"]:
        raise ValueError(f"{image_dir}: {len(names)} images; a multi-view set needs "
                         f"{conf['min_images']}-{conf['max_images']} (pairs are exhaustive)")
    outputs.mkdir(parents=True, exist_ok=True)
    pairs = pairs_from_exhaustive.main(outputs / "pairs.txt", image_list=names)
    features, matches = outputs / "feats-sift.h5", outputs / "matches-sift.h5"
    match_sift.main(image_dir, features, matches, pairs=pairs, conf=conf["match_sift"],
                    overwrite=overwrite)
    model = reconstruction.main(sfm, image_dir, pairs, features, matches, overwrite=True)
    if model.num_reg_images() < 2:
        raise RuntimeError(f"{image_dir}: SIFT registered {model.num_reg_images()} image(s); "
                           f"no training pairs can come from it")
    logger.info("Multi-view set %s: %d / %d images registered, %d points", image_dir,
                model.num_reg_images(), len(names), model.num_points3D())
    return sfm


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.train.multiview_sfm",
                                     description=__doc__.split("\n")[0])
    add_image_dir(parser, "the photos of one scene")
    parser.add_argument("--outputs", type=Path, required=True,
                        help="folder of the set (pairs.txt, SIFT h5 files, sfm/)")
    parser.add_argument("--overwrite", action="store_true", help="rebuild an existing set")
    return parser


def cli(argv=None) -> Path:
    args = vars(parse_args(build_parser(), argv))
    out = main(**args)
    print("multiview.sets entry: " + json.dumps(set_entry(args["outputs"], args["image_dir"])))
    return out


if __name__ == "__main__":
    run_cli_main(cli)
