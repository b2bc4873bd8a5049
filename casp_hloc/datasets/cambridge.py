"""Cambridge Landmarks: the expected layout, its readers and its checker.

The embedded mini dataset that writes this layout is :mod:`casp_hloc.datasets.mini_cambridge`.

Layout (hloc's ``datasets/cambridge``: the PoseNet scenes plus hloc's reference models)::

    <dataset>/
      <Scene>/seq<N>/frame<NNNNN>.png                 video frames (1920x1080)
      <Scene>/dataset_train.txt, dataset_test.txt     PoseNet splits and poses (optional here)
      CambridgeLandmarks_Colmap_Retriangulated_1024px/<Scene>/
        empty_all/{cameras,images,points3D}.txt       every image's pose: the ground truth
        model_train/{cameras,images,points3D}.txt     training images + 3D points: the reference
        list_query.txt                                the test (query) images, one per line
        list_db.txt                                   the training images (optional here)

Scenes: KingsCollege, OldHospital, ShopFacade, StMarysChurch, GreatCourt. Image names are
relative to ``<dataset>/<Scene>`` (``seq2/frame00001.png``). The models may be binary too.

Conventions:

* PoseNet files (:func:`read_posenet_list`): three header lines ("Visual Landmark Dataset V1",
  "ImageFile, Camera Position [X Y Z W P Q R]", a blank line), then ``name X Y Z W P Q R``:
  the camera centre C in world coordinates and the quaternion (W, P, Q, R) of the
  world-to-camera rotation (VisualSfM's convention), so ``cam_from_world`` is
  ``R = R(q), t = -R C``.
* The reference models' cameras are SIMPLE_RADIAL at 1024 px on the long side; the frames are
  larger, so every camera is rescaled to its image's size before use
  (:func:`casp_hloc.datasets.common.scale_camera`: focal and principal point scale, the
  distortion does not; a non-uniform scale is refused).

Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .common import check_scenes, missing_model_files, posed_test_names, require_images

logger = logging.getLogger("casp_hloc")

SCENES = ("KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "GreatCourt")
MODELS_DIR = "CambridgeLandmarks_Colmap_Retriangulated_1024px"
GT_MODEL = "empty_all"
REFERENCE_MODEL = "model_train"
QUERY_LIST = "list_query.txt"
DB_LIST = "list_db.txt"
POSENET_LISTS = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
POSENET_HEADER = ("Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", "")


# ----------------------------------------------------------------------------- PoseNet files
def read_posenet_list(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{name: (R (3,3), t (3,))}`` (cam_from_world) of a PoseNet ``dataset_*.txt`` file (module
    docstring). A malformed file raises ValueError naming the file and the line (wrong header,
    a line without 8 fields, a non-numeric or non-finite value, a quaternion far from unit
    length, a repeated image, no pose at all)."""
    from ..utils.parsers import image_name
    from ..utils.poses import qvec_to_rotmat

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PoseNet pose file does not exist: {path}")
    lines = path.read_text(encoding="utf-8-sig").splitlines()
    if not lines or not lines[0].strip().startswith("Visual Landmark Dataset"):
        got = lines[0].strip() if lines else "an empty file"
        raise ValueError(f"{path}:1: expected the PoseNet header {POSENET_HEADER[0]!r}, got "
                         f"{got!r}")
    if len(lines) < 3 or "ImageFile" not in lines[1] or lines[2].strip():
        raise ValueError(f"{path}:2: expected the header lines {POSENET_HEADER[1]!r} and a blank "
                         "line before the poses")
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    seen: dict[str, int] = {}
    for lineno, line in enumerate(lines[3:], 4):
        text = line.strip()
        if not text:
            continue
        fields = text.split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{lineno}: expected 'name X Y Z W P Q R' (8 fields), got "
                             f"{len(fields)}: {text!r}")
        try:
            vals = np.array([float(v) for v in fields[1:]], np.float64)
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric pose value in {text!r}") from None
        if not np.isfinite(vals).all():
            raise ValueError(f"{path}:{lineno}: non-finite pose value in {text!r}")
        norm = float(np.linalg.norm(vals[3:]))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"{path}:{lineno}: the quaternion W P Q R has length {norm:.6g}, "
                             "not 1")
        name = image_name(fields[0], path, lineno)
        if name in seen:
            raise ValueError(f"{path}:{lineno}: image {name} is listed twice (also on line "
                             f"{seen[name]})")
        seen[name] = lineno
        R = qvec_to_rotmat(vals[3:])
        poses[name] = (R, -R @ vals[:3])
    if not poses:
        raise ValueError(f"PoseNet pose file {path} holds no pose")
    return poses


def posenet_lines(poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """The lines of a PoseNet file (header included) for ``{name: (R, t)}`` cam_from_world
    poses, sorted by name (the inverse of :func:`read_posenet_list`)."""
    from ..utils.poses import rotmat_to_qvec

    out = list(POSENET_HEADER)
    for name in sorted(poses):
        R, t = (np.asarray(a, np.float64) for a in poses[name])
        center = -R.T @ t.reshape(3)
        out.append(" ".join([name] + [f"{v:.10f}" for v in (*center, *rotmat_to_qvec(R))]))
    return out


# ----------------------------------------------------------------------------- layout
def scene_paths(dataset: Path, scene: str) -> dict[str, Path]:
    """Where the files of ``scene`` are (nothing is checked)."""
    dataset = Path(dataset)
    models = dataset / MODELS_DIR / scene
    return {"images": dataset / scene, "models": models, "gt_model": models / GT_MODEL,
            "reference": models / REFERENCE_MODEL, "test_list": models / QUERY_LIST,
            "db_list": models / DB_LIST,
            **{f"posenet_{k}": dataset / scene / v for k, v in POSENET_LISTS.items()}}


def available_scenes(dataset: Path) -> list[str]:
    """The scenes of :data:`SCENES` (in that order) that ``dataset`` holds (their image folder
    or their reference models exist)."""
    dataset = Path(dataset)
    return [s for s in SCENES if (dataset / s).is_dir() or (dataset / MODELS_DIR / s).is_dir()]


def _model_problems(model: Path, what: str) -> list[str]:
    if not model.is_dir():
        return [f"missing {what} model folder {model}"]
    return missing_model_files(model, first=".txt")


def check_scene(dataset: Path, scene: str) -> dict:
    """Check one scene before any work; return the paths and names the pipeline uses:
    ``{"scene", "images", "gt_model", "reference", "test_list", "test_names", "db_names",
    "num_points3D", "query_pairs" (None: Cambridge ships no retrieval pairs), "posenet":
    {split: number of poses or None}}``. The database images are
    the reference model's (the test images excluded). Raises FileNotFoundError naming every
    missing file or folder, ValueError naming a malformed file (and line): a listed test image
    without a ground-truth pose, a PoseNet file that does not parse."""
    from .. import colmap

    p = scene_paths(dataset, scene)
    problems = []
    if not p["images"].is_dir():
        problems.append(f"missing image folder {p['images']} (unzip {scene}.zip into "
                        f"{Path(dataset)})")
    if not p["models"].is_dir():
        problems.append(f"missing reference model folder {p['models']} (unzip "
                        f"{MODELS_DIR}.zip into {Path(dataset)})")
    else:
        problems += _model_problems(p["gt_model"], "ground-truth")
        problems += _model_problems(p["reference"], "reference")
        if not p["test_list"].is_file():
            problems.append(f"missing test image list {p['test_list']}")
    if problems:
        raise FileNotFoundError(f"Cambridge scene {scene} is incomplete:\n  "
                                + "\n  ".join(problems))
    test_names, _ = posed_test_names(p["test_list"], p["gt_model"], "ground-truth model")
    ref = colmap.read_model(p["reference"], with_points2D=False)
    tests = set(test_names)
    db_names = sorted(im.name for im in ref.images.values() if im.registered
                      and im.name not in tests)
    if not db_names:
        raise ValueError(f"The reference model {p['reference']} holds no training image")
    require_images(p["images"], test_names + db_names, "the models")
    posenet = {k: len(read_posenet_list(p[f"posenet_{k}"])) if p[f"posenet_{k}"].is_file()
               else None for k in POSENET_LISTS}
    return {"scene": scene, "images": p["images"], "gt_model": p["gt_model"],
            "reference": p["reference"], "test_list": p["test_list"], "test_names": test_names,
            "db_names": db_names, "num_points3D": int(len(ref.point3D_ids)),
            "query_pairs": None, "posenet": posenet}


def check_layout(dataset: Path, scenes: list[str] | None = None) -> dict[str, dict]:
    """:func:`check_scene` of every scene (None: the :func:`available_scenes`) -> ``{scene:
    info}``; the missing files of all scenes are reported together."""
    return check_scenes(dataset, scenes, SCENES, available_scenes, check_scene, "Cambridge",
                        f"folders <dataset>/<Scene>/ and <dataset>/{MODELS_DIR}/<Scene>/")
