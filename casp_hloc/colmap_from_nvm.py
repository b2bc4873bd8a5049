"""A VisualSfM NVM model -> a COLMAP model (cameras, poses, 3D points and their observations).

    python -m casp_hloc.colmap_from_nvm --nvm 3D-models/aachen_cvpr2018_db.nvm \\
        --intrinsics 3D-models/database_intrinsics.txt --output outputs/aachen_v1.0/sfm_sift

hloc's ``colmap_from_nvm.main(nvm, intrinsics, database, output, skip_points)`` with the same
keywords, plus:

* ``intrinsics`` is optional: without it every camera is SIMPLE_RADIAL with the NVM's focal
  length, the principal point at the image centre and ``k`` fitted to the NVM's distortion
  (RADIAL ``k1, k2`` for strong distortion: :func:`casp_hloc.datasets.nvm.colmap_camera`); the
  image sizes are then read from ``image_dir``;
* ``database`` is optional: with it the image and camera ids are the database's (hloc needs
  ``aachen.db`` for that), without it images are numbered in NVM order from 1, one camera each;
* the 2D points are the NVM's measurements moved from centred coordinates to pixels (hloc
  keeps them centred, which only covisibility tolerates), so the model reprojects: the
  conversion measures the reprojection error of every observation and refuses to write a
  model whose median exceeds ``max_median_error`` px (a sign of a convention mismatch, e.g.
  intrinsics of other image sizes); the figures go to the log and ``nvm_conversion.json`` in
  the model folder.

The model is written to a temporary folder and renamed onto ``output`` when complete.
"""
from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

import numpy as np

from . import colmap
from .datasets import nvm as nvm_io
from .utils import io
from .utils.cli import print_main, run as run_cli_main
from .utils.image import read_size
from .utils.parsers import parse_image_list
from .utils.pixels import colmap_to_hloc

logger = logging.getLogger("casp_hloc")

CONVERSION_RECORD = "nvm_conversion.json"


def _cameras(model: nvm_io.NVMModel, intrinsics: Path | None, image_dir: Path | None,
             nvm: Path) -> tuple[list[dict], float]:
    """One camera dict per NVM camera, and the largest pixel error of the distortion fits."""
    if intrinsics is not None:
        listed = dict(parse_image_list(intrinsics))
        missing = [c.name for c in model.cameras if c.name not in listed]
        if missing:
            raise ValueError(f"{intrinsics}: no intrinsics for {len(missing)} of the "
                             f"{len(model.cameras)} images of {nvm}, e.g. "
                             + ", ".join(missing[:3]))
        return [listed[c.name] for c in model.cameras], 0.0
    if image_dir is None:
        raise ValueError(f"{nvm}: without an intrinsics file the image sizes are read from the "
                         "images: pass image_dir (--image_dir)")
    cams, worst = [], 0.0
    from tqdm import tqdm
    for c in tqdm(model.cameras, desc="image sizes", unit="images", mininterval=2.0):
        path = Path(image_dir) / c.name
        if not path.is_file():
            raise FileNotFoundError(f"{nvm}: image {c.name} is missing in {image_dir} (its size "
                                    "sets the principal point)")
        w, h = read_size(path)
        cam, err = nvm_io.colmap_camera(c.focal, c.radial, w, h)
        worst = max(worst, err)
        cams.append(cam)
    return cams, worst


def _ids(model: nvm_io.NVMModel, database: Path | None) -> list[tuple[int, int]]:
    """(image_id, camera_id) of each NVM camera: the database's, or 1.. in NVM order."""
    if database is None:
        return [(i + 1, i + 1) for i in range(len(model.cameras))]
    ids = colmap.image_and_camera_ids(database)
    missing = [c.name for c in model.cameras if c.name not in ids]
    if missing:
        raise ValueError(f"{database}: {len(missing)} images of the NVM model are not in the "
                         "database, e.g. " + ", ".join(missing[:3]))
    return [ids[c.name] for c in model.cameras]


def _images(model: nvm_io.NVMModel, cams: list[dict], ids: list[tuple[int, int]]
            ) -> tuple[list[colmap.ImageData], int]:
    """The images with their observed keypoints (hloc convention) and point indices; a
    feature that two points claim keeps the first (the count of dropped ones is returned)."""
    order = np.lexsort((model.obs_point, model.obs_feature, model.obs_image))
    img, feat = model.obs_image[order], model.obs_feature[order]
    first = np.ones(len(order), bool)
    first[1:] = (img[1:] != img[:-1]) | (feat[1:] != feat[:-1])
    kept = order[first]
    dropped = int(len(order) - len(kept))
    starts = np.searchsorted(model.obs_image[kept], np.arange(len(model.cameras) + 1))
    images = []
    for i, (c, cam) in enumerate(zip(model.cameras, cams)):
        sel = kept[starts[i]:starts[i + 1]]  # empty with skip_points (no observations read)
        centre = np.array([cam["width"], cam["height"]], np.float64) / 2.0  # COLMAP convention
        xys = colmap_to_hloc(model.obs_xy[sel] + centre)
        images.append(colmap.ImageData(ids[i][0], c.name, ids[i][1], c.R, c.t, xys,
                                       model.obs_point[sel].astype(np.int64)))
    return images, dropped


def main(nvm: Path, intrinsics: Path | None = None, database: Path | None = None,
         output: Path | None = None, skip_points: bool = False, image_dir: Path | None = None,
         max_median_error: float = 1.0) -> Path:
    """Convert ``nvm`` into a COLMAP model at ``output`` (see the module docstring); returns
    ``output``. Raises naming the file on malformed input or a model that does not reproject."""
    if output is None:
        raise ValueError("output (--output) is required: the folder of the COLMAP model to write")
    nvm, output = Path(nvm), Path(output)
    intrinsics = None if intrinsics is None else Path(intrinsics)
    logger.info("Reading the NVM model %s...", nvm)
    model = nvm_io.read_nvm(nvm, skip_points=skip_points)
    cams, fit_error = _cameras(model, intrinsics, image_dir, nvm)
    ids = _ids(model, None if database is None else Path(database))
    images, dropped = _images(model, cams, ids)
    cameras = {cid: cam for (_, cid), cam in zip(ids, cams)}
    if len(cameras) < len(cams):  # shared camera ids (a database): one size per id
        for (_, cid), cam in zip(ids, cams):
            if (cam["width"], cam["height"]) != (cameras[cid]["width"], cameras[cid]["height"]):
                raise ValueError(f"{database}: camera {cid} is shared by images of different sizes")
    tmp = output.with_name(f"{output.name}.tmp-nvm")
    shutil.rmtree(tmp, ignore_errors=True)
    _, errors = colmap.write_model_with_points(tmp, cameras, images, model.xyz, model.rgb)
    stats = {"nvm": str(nvm), "intrinsics": None if intrinsics is None else str(intrinsics),
             "num_images": len(images), "num_points3D": 0 if skip_points else model.num_points,
             "num_observations": int(len(errors)), "dropped_observations": dropped,
             "distortion_fit_max_error_px": round(fit_error, 6)}
    if len(errors):
        stats.update({f"reprojection_{k}_px": round(float(v), 6) for k, v in
                      (("median", np.median(errors)), ("p90", np.percentile(errors, 90)),
                       ("max", errors.max()))})
    logger.info("NVM -> COLMAP: %d images, %d points, %d observations; reprojection error "
                "median %.3f px, 90%% %.3f px%s", stats["num_images"], stats["num_points3D"],
                stats["num_observations"], stats.get("reprojection_median_px", 0.0),
                stats.get("reprojection_p90_px", 0.0),
                f"; {dropped} observations of a feature claimed twice dropped" if dropped else "")
    if len(errors) and stats["reprojection_median_px"] > max_median_error:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ValueError(
            f"{nvm}: the converted model does not reproject its own observations (median "
            f"{stats['reprojection_median_px']:.2f} px > {max_median_error:g} px): the intrinsics "
            f"{'of ' + str(intrinsics) if intrinsics else 'from the images'} do not fit the NVM "
            "measurements (other image sizes or another camera model?)")
    io.write_json(tmp / CONVERSION_RECORD, stats, end="\n", indent=2)
    for f in tmp.iterdir():  # pycolmap's files, durable before the rename
        io.fsync_file(f)
    if output.exists():
        shutil.rmtree(output)
    io.replace(tmp, output)
    logger.info("Wrote the COLMAP model %s", output)
    return output


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.colmap_from_nvm",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--nvm", type=Path, required=True, help="the NVM_V3 file")
    parser.add_argument("--intrinsics", type=Path, default=None,
                        help="'name MODEL W H params' per image (Aachen's database_intrinsics.txt); "
                             "default: the NVM's focal length and distortion, sizes from --image_dir")
    parser.add_argument("--database", type=Path, default=None,
                        help="COLMAP database whose image/camera ids to keep (optional)")
    parser.add_argument("--output", type=Path, required=True, help="COLMAP model folder to write")
    parser.add_argument("--skip_points", action="store_true", help="poses only (no 3D points)")
    parser.add_argument("--image_dir", type=Path, default=None,
                        help="the images (for their sizes when there is no intrinsics file)")
    parser.add_argument("--max_median_error", type=float, default=1.0,
                        help="refuse a model whose median reprojection error exceeds this (px), "
                             "default: %(default)s")
    return parser


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
