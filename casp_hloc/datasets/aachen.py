"""Aachen Day-Night v1.1 and v1.0: the expected layouts and their checker.

The embedded mini datasets that write these layouts are :mod:`casp_hloc.datasets.mini_aachen`.

Layout of v1.1 (hloc's ``datasets/aachen_v1.1``)::

    <dataset>/
      images_upright/db/*.jpg                              database images
      images_upright/sequences/nexus4_sequences/...png     extra v1.1 database frames
      images_upright/query/day/<camera>/*.jpg              day queries
      images_upright/query/night/<camera>/*.jpg            night queries
      3D-models/aachen_v_1_1/{cameras,images,points3D}.bin reference COLMAP model (poses + points)
      queries/day_time_queries_with_intrinsics.txt         name SIMPLE_RADIAL W H f cx cy k
      queries/night_time_queries_with_intrinsics.txt

(``images/images_upright/`` is accepted too.)

Layout of v1.0, the original Aachen Day-Night (hloc's ``datasets/aachen``)::

    <dataset>/
      images/images_upright/db/*.jpg                       database images (4,328)
      images/images_upright/query/{day,night}/...          queries (``images_upright/`` accepted)
      3D-models/aachen_cvpr2018_db.nvm                     reference model, VisualSfM NVM
                                                           (:mod:`casp_hloc.datasets.nvm`)
      3D-models/database_intrinsics.txt                    name SIMPLE_RADIAL W H f cx cy k
                                                           (optional: otherwise the NVM's focal
                                                           length and distortion, principal
                                                           point at the image centre)
      3D-models/aachen_cvpr2018_db.out, .list.txt          Bundler copy of the model (not read)
      queries/day_time_queries_with_intrinsics.txt         as in v1.1
      queries/night_time_queries_with_intrinsics.txt

Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's (principal point (W/2, H/2) for a centred camera).
"""
from __future__ import annotations

import logging
from pathlib import Path

from .common import MODEL_FILES, colmap_binary_counts, missing_model_files
from .nvm import read_counts

logger = logging.getLogger("casp_hloc")

MODEL_DIR = "3D-models/aachen_v_1_1"
NVM_MODEL = "3D-models/aachen_cvpr2018_db.nvm"  # v1.0
NVM_INTRINSICS = "3D-models/database_intrinsics.txt"  # v1.0, optional
VERSIONS = ("1.1", "1.0")
QUERY_LISTS = {"day": "queries/day_time_queries_with_intrinsics.txt",
               "night": "queries/night_time_queries_with_intrinsics.txt"}
IMAGE_DIRS = ("images_upright", "images/images_upright")


def image_root(dataset: Path) -> Path:
    """``images_upright/`` of the dataset (or ``images/images_upright/``)."""
    for rel in IMAGE_DIRS:
        if (Path(dataset) / rel).is_dir():
            return Path(dataset) / rel
    raise FileNotFoundError(
        f"Aachen dataset {dataset}: missing image folder {Path(dataset) / IMAGE_DIRS[0]} "
        f"(or {Path(dataset) / IMAGE_DIRS[1]}); unzip database_and_query_images.zip there")


def _num_points3D(model: Path) -> int:
    """Number of 3D points of a reference model, from the binary header or by counting the
    lines of ``points3D.txt`` (no model loading)."""
    if (model / "points3D.bin").is_file():
        return colmap_binary_counts(model)["points3D"]
    with open(model / "points3D.txt") as fh:
        return sum(1 for line in fh if line.strip() and not line.startswith("#"))


def check_layout(dataset: Path, version: str = "1.1") -> dict:
    """Check an Aachen v1.1 (or ``version="1.0"``) folder before any work; return its paths and
    counts ``{"images", "model", "queries": {"day", "night"}, "num_queries": {"day", "night"},
    "num_points3D"}`` (v1.0: ``"model"`` is None, ``"nvm"`` and ``"intrinsics"`` (None when
    absent) name the reference files). Raises FileNotFoundError / ValueError naming every missing or
    malformed file or folder. An empty query list (e.g. a custom dataset without night
    queries) is allowed (its count is 0); both empty is an error. A reference model without
    3D points is allowed: the pipeline then pairs the database images from their poses."""
    from ..utils.parsers import parse_image_list, shown

    if version not in VERSIONS:
        raise ValueError(f"Unknown Aachen version {version!r}; choose from {VERSIONS}")
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise FileNotFoundError(f"Aachen dataset folder does not exist: {dataset}")
    problems = []
    images = None
    try:
        images = image_root(dataset)
    except FileNotFoundError as err:
        problems.append(str(err).split(": ", 1)[1])
    if images is not None:
        for sub in ("db", "query"):
            if not (images / sub).is_dir():
                other = [str(dataset / rel / sub) for rel in IMAGE_DIRS
                         if dataset / rel != images and (dataset / rel / sub).is_dir()]
                hint = (f" (it is in {other[0]}: all images, sequences/ included, must be under one "
                        f"images_upright/ root)") if other else ""
                problems.append(f"missing folder {images / sub}{hint}")
    model = dataset / MODEL_DIR
    nvm_path = dataset / NVM_MODEL
    if version == "1.0":
        if not nvm_path.is_file():
            problems.append(f"missing reference model {nvm_path} (from aachen_v1.0's 3D-models "
                            "archive)")
    elif not model.is_dir():
        problems.append(f"missing reference model folder {model} (unzip aachen_v1_1.zip there)")
    else:
        problems += missing_model_files(model)
    queries = {k: dataset / v for k, v in QUERY_LISTS.items()}
    for q in queries.values():
        if not q.is_file():
            problems.append(f"missing query list {q}")
    if problems:
        raise FileNotFoundError(f"Aachen dataset {dataset} is incomplete:\n  "
                                + "\n  ".join(problems))
    if version == "1.1" and all((model / f"{f}.bin").is_file() for f in MODEL_FILES):
        counts = colmap_binary_counts(model)
        for f in ("cameras", "images"):
            if counts[f] == 0:
                raise ValueError(f"Reference model file {model / (f + '.bin')} holds no {f}")
    # errors name file and line
    lists = {k: parse_image_list(p, allow_empty=True) for k, p in queries.items()}
    if not any(lists.values()):
        raise ValueError(f"Aachen dataset {dataset}: every query list is empty ("
                         + ", ".join(str(p) for p in queries.values()) + ")")
    missing = [n for lst in lists.values() for n, _ in lst if not (images / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} query image(s) of the query lists are missing in "
                                f"{images}, e.g. " + ", ".join(shown(n) for n in missing[:5]))
    counts = {k: len(v) for k, v in lists.items()}
    if version == "1.0":
        n_cam, n_pts = read_counts(nvm_path)
        if n_cam == 0:
            raise ValueError(f"Reference model {nvm_path} holds no cameras")
        intrinsics = dataset / NVM_INTRINSICS
        return {"images": images, "model": None, "nvm": nvm_path,
                "intrinsics": intrinsics if intrinsics.is_file() else None, "queries": queries,
                "num_queries": counts, "num_points3D": n_pts}
    return {"images": images, "model": model, "queries": queries, "num_queries": counts,
            "num_points3D": _num_points3D(model)}


if __name__ == "__main__":  # the generator's former command, its module found by name (a
    import importlib          # reader never imports a generator: no import circle)

    from ..utils.cli import run as run_cli_main

    logger.warning("python -m casp_hloc.datasets.aachen is deprecated; use "
                   "python -m casp_hloc.datasets.mini_aachen")
    run_cli_main(importlib.import_module("casp_hloc.datasets.mini_aachen").cli)
