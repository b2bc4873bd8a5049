"""The embedded mini 7-Scenes-like dataset: a generator writing the layout of
:mod:`casp_hloc.datasets.sevenscenes` (generated on first use, cached).

    python -m casp_hloc.datasets.mini_sevenscenes [--dataset_root DIR] [--variant default|small] [--overwrite]

One scene, ``chess``, rendered from :mod:`casp_hloc.synthetic` (world unit = 1 m) with one
fixed camera (like the Kinect): training sequences ``seq-01``, ``seq-02`` and the test sequence
``seq-03`` (mild photometric change), each frame as ``frame-XXXXXX.color.png`` (320x240;
``small``: 160x120), ``frame-XXXXXX.pose.txt`` (the exact camera-to-world matrix, agreeing with
the SfM model) and ``frame-XXXXXX.depth.png`` (the exact z-depth in mm, 65535 where the ray
hits nothing; unlike the real sensor's, registered to the colour frame). The real layout
exactly: ``chess/TrainSplit.txt`` / ``TestSplit.txt``, ``7scenes_sfm_triangulated/chess/
triangulated/{cameras,images,points3D}.bin`` (every image, one SIMPLE_PINHOLE camera, 2D points
= exact projections of random surface points plus 0.3 px noise) with ``list_test.txt``, and
``7scenes_densevlad_retrieval_top_10/chess_top10.txt`` (retrieval-style pairs: per test image
the ``k - 1`` training images of largest ground-truth overlap, then one distractor).

Beside the layout: ``ground_truth/poses_chess.txt`` (cam_from_world of the test images,
``seq-03/frame-000000.color.png qw qx qy qz tx ty tz``) and the manifest
``casp_hloc_mini.json``. Variants: ``default`` and ``small`` (tests).
Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .common import (arc_views, build_variant, default_root, generated_by, generator_parser,
                     photometric, retrieval_pairs, track_model, write_colmap_binary, write_image,
                     write_lines)
from .sevenscenes import DEPTH_INVALID, pose_file_text, scene_paths
from ..utils import io
from ..utils.cli import print_main, run as run_cli_main
from ..utils.parsers import write_pairs
from ..utils.poses import rotmat_to_qvec, write_poses

GENERATOR_VERSION = 1
GENERATOR_ID = "casp_hloc.datasets.mini_sevenscenes"
SCENE = "chess"
FOV_DEG = 60.0  # the one camera's horizontal field of view


@dataclass(frozen=True)
class Variant:
    size: tuple[int, int]    # image size (W, H)
    num_seq1: int            # frames of seq-01 / seq-02 (training), seq-03 (test)
    num_seq2: int
    num_test: int
    num_points: int          # random surface points of the SfM model
    num_retrieved: int       # training images per test image in the retrieval pairs
    seed: int = 0


VARIANTS = {
    # README / CLI default: 12 training frames, 4 test frames, 320x240 px
    "default": Variant((320, 240), 6, 6, 4, 4000, 4),
    # tests: 6 training frames, 2 test frames, 160x120 px
    "small": Variant((160, 120), 3, 3, 2, 1500, 3),
}


def dataset_dir(root: Path | None = None, variant: str = "default") -> Path:
    root = default_root() if root is None else Path(root)
    return root / ("mini_7scenes" if variant == "default" else f"mini_7scenes_{variant}")


def frame_name(seq: int, frame: int, kind: str = "color") -> str:
    """``seq-XX/frame-XXXXXX.<kind>.<png|txt>`` (kind: color, depth, pose)."""
    return f"seq-{seq:02d}/frame-{frame:06d}.{kind}.{'txt' if kind == 'pose' else 'png'}"


def build_views(variant: Variant):
    """The mini dataset's scene and cameras: ``(scene, train_views, test_views)``
    (:class:`casp_hloc.synthetic.View`, one shared K, exact cam_from_world poses);
    deterministic, so tests can rebuild exact ground truth."""
    from ..synthetic import make_scene

    rng = np.random.default_rng(variant.seed)
    scene = make_scene(seed=variant.seed + 7, num_boxes=5, room=7.0, wall_height=4.0)
    n1, n2, nt = variant.num_seq1, variant.num_seq2, variant.num_test
    a1 = np.linspace(-60, 60, n1)
    step = a1[1] - a1[0]
    fov = (FOV_DEG, FOV_DEG)
    seq1 = arc_views(rng, [frame_name(1, i) for i in range(n1)], a1, (5.2, 5.8), (1.3, 1.7),
                     variant.size, fov)
    seq2 = arc_views(rng, [frame_name(2, i) for i in range(n2)], a1 + step / 2, (4.8, 5.3),
                     (1.5, 1.9), variant.size, fov)
    at = np.sort(rng.uniform(-50, 50, nt)) + step / 4
    test = arc_views(rng, [frame_name(3, i) for i in range(nt)], at, (5.0, 5.5), (1.4, 1.8),
                     variant.size, fov)
    return scene, seq1 + seq2, test


def _depth_png(depth: np.ndarray) -> bytes:
    mm = np.round(depth.astype(np.float64) * 1000.0)
    mm[(depth <= 0) | (mm >= DEPTH_INVALID)] = DEPTH_INVALID
    ok, buf = cv2.imencode(".png", mm.astype(np.uint16))
    if not ok:
        raise RuntimeError("PNG encoding of a depth map failed")
    return buf.tobytes()


def generate(out: Path, variant: Variant) -> dict:
    """Write the mini 7-Scenes dataset into ``out`` (see the module docstring); returns the
    manifest extras."""
    scene, train, test = build_views(variant)
    paths = scene_paths(out, SCENE)
    rng = np.random.default_rng(variant.seed + 1)  # photometric changes
    views = train + test
    rgbs, test_depths = [], []
    for i, v in enumerate(views):
        img, depth = scene.render_view(v)
        rgbs.append(img)
        if i >= len(train):
            img = photometric(img, rng, gain=rng.uniform(0.85, 1.1),
                              gamma=rng.uniform(0.9, 1.15), tint=rng.uniform(0.93, 1.05, 3),
                              noise=1.5)
            test_depths.append(depth)
        write_image(paths["images"] / v.name, img)
        stem = v.name[:-len(".color.png")]
        io.write_bytes(paths["images"] / f"{stem}.depth.png", _depth_png(depth))
        io.write_text(paths["images"] / f"{stem}.pose.txt", pose_file_text(v.R, v.t))
    write_lines(paths["split_train"], ["sequence1", "sequence2"])
    write_lines(paths["split_test"], ["sequence3"])

    # the SfM model of every image (one camera) + 3D points, its test list
    tracks = scene.make_tracks(views, num_points=variant.num_points, seed=variant.seed,
                               noise_px=0.3)
    rows, points = track_model(views, tracks, rgbs, [1] * len(views))
    K = views[0].K
    camera = {"model": "SIMPLE_PINHOLE", "width": variant.size[0], "height": variant.size[1],
              "params": np.array([K[0, 0], K[0, 2], K[1, 2]])}
    write_colmap_binary(paths["model"], {1: camera}, rows, points)
    write_lines(paths["test_list"], [v.name for v in test])
    write_pairs(paths["retrieval"], retrieval_pairs(scene, test, test_depths, train,
                                                    variant.num_retrieved))
    gt_file = f"ground_truth/poses_{SCENE}.txt"
    write_poses(out / gt_file, {v.name: (rotmat_to_qvec(v.R), v.t) for v in test},
                prepend_camera_name=True, decimals=10)
    return {"scenes": [SCENE], "ground_truth": {SCENE: gt_file}, "num_db": len(train),
            "num_queries": len(test), "image_size": list(variant.size),
            "num_points3D": len(points)}


def main(dataset_root: Path | None = None, variant: str = "default",
         overwrite: bool = False) -> Path:
    """Generate (or reuse) the embedded mini 7-Scenes dataset; returns its folder."""
    return build_variant(GENERATOR_ID, GENERATOR_VERSION, VARIANTS, variant,
                         dataset_dir(dataset_root, variant), generate, overwrite)


def is_mini(dataset: Path) -> bool:
    return generated_by(dataset, GENERATOR_ID)


def build_parser():
    return generator_parser("python -m casp_hloc.datasets.mini_sevenscenes",
                            "Generate the embedded mini 7-Scenes-like dataset.", VARIANTS)


def cli(argv=None):
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
