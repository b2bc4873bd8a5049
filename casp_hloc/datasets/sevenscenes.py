"""7-Scenes (Microsoft RGB-D 7-Scenes): the expected layout, its readers and its checker.

The embedded mini dataset that writes this layout is :mod:`casp_hloc.datasets.mini_sevenscenes`.

Layout (hloc's ``datasets/7scenes``: the dataset plus hloc's SfM models and retrieval pairs)::

    <dataset>/
      <scene>/seq-XX/frame-XXXXXX.color.png           RGB frames (640x480)
      <scene>/seq-XX/frame-XXXXXX.pose.txt            4x4 camera-to-world matrix (metres)
      <scene>/seq-XX/frame-XXXXXX.depth.png           uint16 depth in mm, 65535 = invalid
      <scene>/TrainSplit.txt, TestSplit.txt           lines 'sequence1', ... (optional here)
      7scenes_sfm_triangulated/<scene>/triangulated/
        {cameras,images,points3D}.bin                 SfM model of ALL images (+ 3D points)
        list_test.txt                                 the test images, one per line
      7scenes_densevlad_retrieval_top_10/<scene>_top10.txt   retrieval pairs 'query db'

Scenes: chess, fire, heads, office, pumpkin, redkitchen, stairs. Image names are relative to
``<dataset>/<scene>`` (``seq-03/frame-000000.color.png``). As in hloc, the SfM model is the
ground truth (its test images' poses) and, without its test images, the reference of the
database images. The pose files (:func:`read_pose_file`) and depth maps (:func:`read_depth`) are
not used by the pipeline (hloc's ``--use_dense_depth`` is not implemented); they are read and
validated here for users and tests.

Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from .common import check_scenes, missing_model_files, posed_test_names, require_images

logger = logging.getLogger("casp_hloc")

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
SFM_DIR = "7scenes_sfm_triangulated"
RETRIEVAL_DIR = "7scenes_densevlad_retrieval_top_10"
TEST_LIST = "list_test.txt"
SPLITS = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
DEPTH_INVALID = 65535
ROTATION_TOL = 1e-3  # max |R^T R - I| of a pose file's rotation block


# ----------------------------------------------------------------------------- frame files
def read_pose_file(path: Path) -> np.ndarray:
    """The (4, 4) camera-to-world matrix of a ``frame-XXXXXX.pose.txt`` (metres). Raises
    ValueError naming the file (and line) unless it holds 4 lines of 4 finite numbers forming a
    rigid transform: last row (0, 0, 0, 1), a rotation block orthonormal within
    :data:`ROTATION_TOL` with determinant +1."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pose file does not exist: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        text = line.strip()
        if not text:
            continue
        fields = text.split()
        if len(fields) != 4:
            raise ValueError(f"{path}:{lineno}: expected 4 numbers per line, got {len(fields)}: "
                             f"{text!r}")
        try:
            row = [float(v) for v in fields]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value in {text!r}") from None
        if not np.isfinite(row).all():
            raise ValueError(f"{path}:{lineno}: non-finite value in {text!r}")
        rows.append(row)
    if len(rows) != 4:
        raise ValueError(f"{path}: expected a 4x4 matrix (4 lines), got {len(rows)} line(s)")
    T = np.array(rows, np.float64)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise ValueError(f"{path}:4: the last row must be '0 0 0 1' (a rigid transform), got "
                         f"{T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise ValueError(f"{path}: the rotation block is not a rotation (max |R^T R - I| = "
                         f"{err:.2g}, det {np.linalg.det(R):.4g}): not a camera-to-world pose")
    return T


def cam_from_world(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world ``(R, t)`` of a camera-to-world (4, 4) matrix (7-Scenes pose files)."""
    T = np.asarray(T, np.float64)
    R = T[:3, :3].T
    return R, -R @ T[:3, 3]


def pose_file_text(R: np.ndarray, t: np.ndarray) -> str:
    """The content of a pose file for a cam_from_world pose (the inverse of
    :func:`read_pose_file` + :func:`cam_from_world`), in the dataset's style."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ t
    return "".join("\t".join(f"{v:.10e}" for v in row) + "\t\n" for row in T)


def read_depth(path: Path) -> np.ndarray:
    """A ``frame-XXXXXX.depth.png`` as (H, W) float32 metres, NaN where invalid (65535, or 0).
    Raises naming the file unless it is a single-channel 16-bit PNG."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Depth map does not exist: {path}")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise ValueError(f"Cannot read depth map (corrupt or not an image): {path}")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"Depth map {path} must be single-channel uint16 (millimetres), got "
                         f"{depth.dtype} with shape {depth.shape}")
    out = depth.astype(np.float32) / 1000.0
    out[(depth == DEPTH_INVALID) | (depth == 0)] = np.nan
    return out


def read_split(path: Path) -> list[str]:
    """The sequence folders (``seq-01``, ...) of a ``TrainSplit.txt`` / ``TestSplit.txt``
    (lines ``sequence1``, ...); errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Split file does not exist: {path}")
    seqs = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        text = line.strip()
        if not text:
            continue
        m = re.fullmatch(r"sequence(\d+)", text)
        if m is None:
            raise ValueError(f"{path}:{lineno}: expected 'sequence<N>', got {text!r}")
        seqs.append(f"seq-{int(m.group(1)):02d}")
    if not seqs:
        raise ValueError(f"Split file {path} names no sequence")
    return seqs


# ----------------------------------------------------------------------------- layout
def scene_paths(dataset: Path, scene: str) -> dict[str, Path]:
    """Where the files of ``scene`` are (nothing is checked)."""
    dataset = Path(dataset)
    model = dataset / SFM_DIR / scene / "triangulated"
    return {"images": dataset / scene, "model": model, "test_list": model / TEST_LIST,
            "retrieval": dataset / RETRIEVAL_DIR / f"{scene}_top10.txt",
            **{f"split_{k}": dataset / scene / v for k, v in SPLITS.items()}}


def available_scenes(dataset: Path) -> list[str]:
    """The scenes of :data:`SCENES` (in that order) that ``dataset`` holds."""
    dataset = Path(dataset)
    return [s for s in SCENES if (dataset / s).is_dir() or (dataset / SFM_DIR / s).is_dir()]


def check_scene(dataset: Path, scene: str) -> dict:
    """Check one scene before any work; return ``{"scene", "images", "gt_model", "reference"
    (both the SfM model), "test_list", "test_names", "db_names" (the model's other images),
    "num_points3D", "query_pairs" (the DenseVLAD pairs file, None if absent), "splits":
    {split: sequences or None}}``. Raises FileNotFoundError naming every missing file or folder
    (the sequences of the split files included), ValueError naming a malformed file and line."""
    p = scene_paths(dataset, scene)
    problems = []
    if not p["images"].is_dir():
        problems.append(f"missing image folder {p['images']} (unzip {scene}.zip and its "
                        f"seq-XX.zip files into {Path(dataset)})")
    if not p["model"].is_dir():
        problems.append(f"missing SfM model folder {p['model']} (unzip {SFM_DIR}.zip into "
                        f"{Path(dataset)})")
    else:
        problems += missing_model_files(p["model"])
        if not p["test_list"].is_file():
            problems.append(f"missing test image list {p['test_list']}")
    splits = {}
    for k in SPLITS:
        f = p[f"split_{k}"]
        splits[k] = read_split(f) if f.is_file() else None
        problems += [f"missing sequence folder {p['images'] / s} (named in {f})"
                     for s in splits[k] or () if p["images"].is_dir()
                     and not (p["images"] / s).is_dir()]
    if problems:
        raise FileNotFoundError(f"7-Scenes scene {scene} is incomplete:\n  "
                                + "\n  ".join(problems))
    test_names, model = posed_test_names(p["test_list"], p["model"], "SfM model")
    names = {im.name for im in model.images.values() if im.registered}
    tests = set(test_names)
    db_names = sorted(names - tests)
    if not db_names:
        raise ValueError(f"The SfM model {p['model']} holds no image besides the test images")
    require_images(p["images"], test_names + db_names, "the SfM model")
    return {"scene": scene, "images": p["images"], "gt_model": p["model"],
            "reference": p["model"], "test_list": p["test_list"], "test_names": test_names,
            "db_names": db_names, "num_points3D": int(len(model.point3D_ids)),
            "query_pairs": p["retrieval"] if p["retrieval"].is_file() else None,
            "splits": splits}


def check_layout(dataset: Path, scenes: list[str] | None = None) -> dict[str, dict]:
    """:func:`check_scene` of every scene (None: the :func:`available_scenes`) -> ``{scene:
    info}``; the missing files of all scenes are reported together."""
    return check_scenes(dataset, scenes, SCENES, available_scenes, check_scene, "7-Scenes",
                        f"folders <dataset>/<scene>/ and <dataset>/{SFM_DIR}/<scene>/")
