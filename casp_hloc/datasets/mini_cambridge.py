"""The embedded mini Cambridge-Landmarks-like dataset: a generator writing the layout of
:mod:`casp_hloc.datasets.cambridge` (generated on first use, cached).

    python -m casp_hloc.datasets.mini_cambridge [--dataset_root DIR] [--variant default|small] [--overwrite]

One scene, ``ShopFacade``, rendered from :mod:`casp_hloc.synthetic` (textured ground, walls and
boxes; world unit = 1 m): training frames ``seq1/`` and ``seq3/`` on two arcs around the scene,
test frames ``seq2/`` in between with a mild photometric change (another day), PNG, 320x180
(``small``: 192x108). The real layout exactly: ``ShopFacade/dataset_train.txt`` and
``dataset_test.txt`` (PoseNet format), ``CambridgeLandmarks_Colmap_Retriangulated_1024px/
ShopFacade/{empty_all,model_train}/`` (COLMAP text models), ``list_query.txt``,
``list_db.txt``. Like hloc's "1024px" models, whose cameras are smaller than the frames, the
models' SIMPLE_RADIAL cameras are at another size than the images: twice it
(:data:`MODEL_SCALE`), so the pipeline's rescale is exercised. ``model_train``'s 2D points are
the exact projections of random surface points plus 0.3 px noise (like a SIFT model: it gives
poses, intrinsics and covisibility).

Beside the layout: ``pairs/ShopFacade/pairs-query-gt<k>.txt`` (a retrieval-style list: per test
image the ``k - 1`` training images of largest ground-truth overlap, then one distractor),
``ground_truth/poses_ShopFacade.txt`` (cam_from_world, ``seq2/frame00001.png qw qx qy qz tx ty
tz``) and the manifest ``casp_hloc_mini.json``. Variants: ``default`` and ``small`` (tests).
Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cambridge import posenet_lines, scene_paths
from .common import (arc_views, build_variant, default_root, generated_by, generator_parser,
                     photometric, retrieval_pairs, track_model, write_colmap_text, write_image,
                     write_lines)
from ..utils.cli import print_main, run as run_cli_main
from ..utils.parsers import write_pairs
from ..utils.poses import rotmat_to_qvec, write_poses

GENERATOR_VERSION = 1
GENERATOR_ID = "casp_hloc.datasets.mini_cambridge"
SCENE = "ShopFacade"
MODEL_SCALE = 2  # the "1024px" models' cameras are twice the image size


@dataclass(frozen=True)
class Variant:
    size: tuple[int, int]    # image size (W, H)
    num_seq1: int            # training frames of seq1 / seq3, test frames of seq2
    num_seq3: int
    num_test: int
    num_points: int          # random surface points of model_train
    num_retrieved: int       # training images per test image in the retrieval-style pairs
    seed: int = 0


VARIANTS = {
    # README / CLI default: 12 training frames, 4 test frames, 320x180 px
    "default": Variant((320, 180), 6, 6, 4, 4000, 4),
    # tests: 6 training frames, 2 test frames, 192x108 px
    "small": Variant((192, 108), 3, 3, 2, 1500, 3),
}


def dataset_dir(root: Path | None = None, variant: str = "default") -> Path:
    root = default_root() if root is None else Path(root)
    return root / ("mini_cambridge" if variant == "default" else f"mini_cambridge_{variant}")


def build_views(variant: Variant):
    """The mini dataset's scene and cameras: ``(scene, train_views, test_views)``
    (:class:`casp_hloc.synthetic.View` at the image size, exact cam_from_world poses,
    COLMAP-convention K); deterministic, so tests can rebuild exact ground truth."""
    from ..synthetic import make_scene

    rng = np.random.default_rng(variant.seed)
    scene = make_scene(seed=variant.seed + 11, num_boxes=5, room=7.0, wall_height=4.0)
    n1, n3, nt = variant.num_seq1, variant.num_seq3, variant.num_test
    a1 = np.linspace(-60, 60, n1)
    step = a1[1] - a1[0]
    a3 = a1 + step / 2
    seq1 = arc_views(rng, [f"seq1/frame{i + 1:05d}.png" for i in range(n1)], a1, (5.4, 5.9),
                     (1.6, 1.9), variant.size, (58, 64))
    seq3 = arc_views(rng, [f"seq3/frame{i + 1:05d}.png" for i in range(n3)], a3, (4.8, 5.3),
                     (1.4, 1.7), variant.size, (58, 64))
    at = np.sort(rng.uniform(-50, 50, nt)) + step / 4
    test = arc_views(rng, [f"seq2/frame{i + 1:05d}.png" for i in range(nt)], at, (5.0, 5.6),
                     (1.5, 1.8), variant.size, (58, 64))
    return scene, seq1 + seq3, test


def _model_camera(view) -> dict:
    """The view's camera as the "1024px" models give it: SIMPLE_RADIAL at MODEL_SCALE times the
    image size (focal and principal point scaled, COLMAP convention; no distortion)."""
    K = view.K
    return {"model": "SIMPLE_RADIAL", "width": view.width * MODEL_SCALE,
            "height": view.height * MODEL_SCALE,
            "params": np.array([K[0, 0] * MODEL_SCALE, K[0, 2] * MODEL_SCALE,
                                K[1, 2] * MODEL_SCALE, 0.0])}


def generate(out: Path, variant: Variant) -> dict:
    """Write the mini Cambridge dataset into ``out`` (see the module docstring); returns the
    manifest extras."""
    scene, train, test = build_views(variant)
    paths = scene_paths(out, SCENE)
    rng = np.random.default_rng(variant.seed + 1)  # photometric changes
    train_rgb, test_depth = [], []
    for v in train:
        img, _ = scene.render_view(v)
        write_image(paths["images"] / v.name, img)
        train_rgb.append(img)
    for v in test:
        img, depth = scene.render_view(v)
        img = photometric(img, rng, gain=rng.uniform(0.85, 1.1), gamma=rng.uniform(0.9, 1.15),
                          tint=rng.uniform(0.93, 1.05, 3), noise=1.5)
        write_image(paths["images"] / v.name, img)
        test_depth.append(depth)

    # model_train: training images + 3D points (2D points at the model's camera size)
    tracks = scene.make_tracks(train, num_points=variant.num_points, seed=variant.seed,
                               noise_px=0.3)
    rows, points = track_model(train, tracks, train_rgb, list(range(1, len(train) + 1)),
                               scale=MODEL_SCALE)
    views = train + test
    cameras = {i + 1: _model_camera(v) for i, v in enumerate(views)}
    write_colmap_text(paths["reference"], {i: cameras[i] for i in range(1, len(train) + 1)},
                      rows, points)
    # empty_all: every image's pose, no points (the ground truth)
    empty = [{"image_id": i + 1, "name": v.name, "camera_id": i + 1, "R": v.R, "t": v.t,
              "xys": np.zeros((0, 2)), "point3D_ids": np.zeros(0, np.int64)}
             for i, v in enumerate(views)]
    write_colmap_text(paths["gt_model"], cameras, empty, [])
    write_lines(paths["test_list"], [v.name for v in test])
    write_lines(paths["db_list"], [v.name for v in train])
    write_lines(paths["posenet_train"], posenet_lines({v.name: (v.R, v.t) for v in train}))
    write_lines(paths["posenet_test"], posenet_lines({v.name: (v.R, v.t) for v in test}))

    gt_file = f"ground_truth/poses_{SCENE}.txt"
    write_poses(out / gt_file, {v.name: (rotmat_to_qvec(v.R), v.t) for v in test},
                prepend_camera_name=True, decimals=10)
    pairs_file = f"pairs/{SCENE}/pairs-query-gt{variant.num_retrieved}.txt"
    write_pairs(out / pairs_file, retrieval_pairs(scene, test, test_depth, train,
                                                  variant.num_retrieved))
    return {"scenes": [SCENE], "query_pairs": "pairs", "query_pairs_file": {SCENE: pairs_file},
            "ground_truth": {SCENE: gt_file}, "num_db": len(train), "num_queries": len(test),
            "image_size": list(variant.size), "model_scale": MODEL_SCALE,
            "num_points3D": len(points)}


def main(dataset_root: Path | None = None, variant: str = "default",
         overwrite: bool = False) -> Path:
    """Generate (or reuse) the embedded mini Cambridge dataset; returns its folder."""
    return build_variant(GENERATOR_ID, GENERATOR_VERSION, VARIANTS, variant,
                         dataset_dir(dataset_root, variant), generate, overwrite)


def is_mini(dataset: Path) -> bool:
    return generated_by(dataset, GENERATOR_ID)


def build_parser():
    return generator_parser("python -m casp_hloc.datasets.mini_cambridge",
                            "Generate the embedded mini Cambridge-Landmarks-like dataset.",
                            VARIANTS)


def cli(argv=None):
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
