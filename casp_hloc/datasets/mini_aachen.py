"""The embedded mini Aachen-like dataset: a generator writing the layout of
:mod:`casp_hloc.datasets.aachen` (generated on first use, cached).

    python -m casp_hloc.datasets.mini_aachen [--dataset_root DIR] [--variant default|small] [--overwrite]

Beside the official layout it writes ``pairs/pairs-query-gt<k>.txt`` (a retrieval-style
query -> database list ranked by ground-truth view overlap, top-1 first, plus one distractor
per query), ``ground_truth/poses_day.txt`` / ``poses_night.txt`` (cam_from_world, Aachen
submission format) and the manifest ``casp_hloc_mini.json``.

The mini scene is :mod:`casp_hloc.synthetic` (textured ground, walls and boxes; world unit
= 1 m), rendered exactly: database images (320x240) from an arc around it, day queries in between
with mild photometric change, "night" queries darkened, colour-cast, blurred and noisy.
The reference model's 2D points are exact projections of random surface points plus 0.3 px
noise (like a SIFT model: it only provides poses, intrinsics and covisibility).
Variants for tests: ``small`` (6 database images, 2 day + 2 night queries, 160x120 px),
``small_poses_only`` (the same with a reference model of poses only: no 3D or 2D points, as
from a rig or another tool) and ``small_day_only`` (no night queries: an empty night list).
Aachen v1.0 variants (``v1_0``, the default of :mod:`casp_hloc.pipelines.aachen_v1_0`, and
``small_v1_0``) write the v1.0 layout of the same scene: ``images/images_upright/`` without
sequence frames and the reference model as ``3D-models/aachen_cvpr2018_db.nvm`` (our own NVM
writer, :mod:`casp_hloc.datasets.nvm`) with ``database_intrinsics.txt``;
``small_v1_0_nvm_only`` leaves the intrinsics file out.
Pixel convention: keypoints are handled in the hloc convention (pixel centres at integers);
camera parameters are COLMAP's (principal point (W/2, H/2) for a centred camera).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .aachen import IMAGE_DIRS, MODEL_DIR, NVM_INTRINSICS, NVM_MODEL, QUERY_LISTS
from .nvm import NVMCamera, NVMModel, write_nvm
from .common import (build_variant, default_root, generated_by, generator_parser,
                     overlap_scores, photometric, write_colmap_binary, write_image, write_lines,
                     write_pose_file)
from ..utils.cli import print_main, run as run_cli_main
from ..utils.parsers import write_pairs
from ..utils.pixels import hloc_to_colmap

GENERATOR_VERSION = 1
GENERATOR_ID = "casp_hloc.datasets.aachen"  # the manifest's generator id (kept: caches stay valid)


@dataclass(frozen=True)
class Variant:
    db_size: tuple[int, int]
    query_size: tuple[int, int]
    night_size: tuple[int, int]
    num_db: int
    num_sequence: int        # of the database images, how many are v1.1 "sequence" frames (.png)
    num_day: int
    num_night: int
    num_points: int          # random surface points of the reference model
    num_retrieved: int       # db images per query in the retrieval-style pairs file
    seed: int = 0
    model_points: bool = True  # False: the reference model has poses only (no 3D points)
    version: str = "1.1"       # "1.0": the v1.0 layout (NVM reference model, images/images_upright)
    intrinsics_file: bool = True  # v1.0: write 3D-models/database_intrinsics.txt


VARIANTS = {
    # README / CLI default: 12 database images, 4 day + 4 night queries, 320x240 px
    "default": Variant((320, 240), (320, 240), (317, 238), 12, 2, 4, 4, 4000, 4),
    # tests: tiny images, few images
    "small": Variant((160, 120), (160, 120), (158, 118), 6, 1, 2, 2, 1500, 3),
    # tests: the same, but the reference model has poses only (no 3D points, no 2D points)
    "small_poses_only": Variant((160, 120), (160, 120), (158, 118), 6, 1, 2, 2, 1500, 3,
                                model_points=False),
    # tests: the same, without night queries (an empty night list)
    "small_day_only": Variant((160, 120), (160, 120), (158, 118), 6, 1, 2, 0, 1500, 3),
    # Aachen v1.0 (python -m casp_hloc.pipelines.aachen_v1_0): the same scene, the reference
    # model as a VisualSfM NVM file with database_intrinsics.txt, no sequence frames
    "v1_0": Variant((320, 240), (320, 240), (317, 238), 12, 0, 4, 4, 4000, 4, version="1.0"),
    "small_v1_0": Variant((160, 120), (160, 120), (158, 118), 6, 0, 2, 2, 1500, 3, version="1.0"),
    # tests: v1.0 without database_intrinsics.txt (cameras from the NVM and the image sizes)
    "small_v1_0_nvm_only": Variant((160, 120), (160, 120), (158, 118), 6, 0, 2, 2, 1500, 3,
                                   version="1.0", intrinsics_file=False),
}


def variants(version: str) -> list[str]:
    """The variant names of one Aachen version ("1.1" or "1.0")."""
    return [k for k, v in VARIANTS.items() if v.version == version]


def dataset_dir(root: Path | None = None, variant: str = "default") -> Path:
    root = default_root() if root is None else Path(root)
    return root / ("mini_aachen" if variant == "default" else f"mini_aachen_{variant}")


def _write_nvm(out: Path, db, tracks, colors, variant: Variant) -> int:
    """The v1.0 reference model: an NVM file of the database views and the tracks' points
    (measurements centred on the image centre, no distortion: the images are pinhole renders),
    and ``database_intrinsics.txt`` when the variant has it; returns the number of points."""
    obs = [(pid, i, k, kp[k]) for i, (kp, ids) in enumerate(zip(tracks.keypoints, tracks.point_ids))
           for k, pid in enumerate(ids)] if variant.model_points else []
    used = sorted({o[0] for o in obs})
    index = {pid: j for j, pid in enumerate(used)}
    centre = np.array([[v.width, v.height] for v in db], np.float64) / 2.0  # COLMAP convention
    cameras = [NVMCamera(v.name, float(v.K[0, 0]), v.R, -v.R.T @ v.t, 0.0) for v in db]
    images = np.array([o[1] for o in obs], np.int64)
    xy = (hloc_to_colmap(np.array([o[3] for o in obs], np.float64).reshape(-1, 2))
          - centre[images].reshape(-1, 2))
    model = NVMModel(cameras, tracks.points3D[used].reshape(-1, 3),
                     np.array([colors[pid] for pid in used], np.uint8).reshape(-1, 3),
                     np.array([index[o[0]] for o in obs], np.int64),
                     images, np.array([o[2] for o in obs], np.int64), xy)
    write_nvm(out / NVM_MODEL, model)
    if variant.intrinsics_file:
        write_lines(out / NVM_INTRINSICS, [_camera_line(v) for v in db])
    return len(used)


def _views(rng, n, angles_deg, radius, height, size, fov, prefix_fn, jitter=0.15):
    from ..synthetic import View, intrinsics, look_at

    views = []
    for i in range(n):
        a = np.deg2rad(angles_deg[i])
        r = radius[0] + (radius[1] - radius[0]) * rng.random()
        h = height[0] + (height[1] - height[0]) * rng.random()
        c = np.array([r * np.sin(a), -r * np.cos(a), h]) + rng.normal(0, jitter, 3) * [1, 1, 0.3]
        target = np.array([0.0, 0.0, 0.8]) + rng.normal(0, 0.6, 3) * [1, 1, 0.3]
        R, t = look_at(c, target)
        w, hgt = size
        f_deg = fov[0] + (fov[1] - fov[0]) * rng.random()
        views.append(View(prefix_fn(i), intrinsics(w, hgt, f_deg), w, hgt, R, t))
    return views


def _camera(view) -> dict:
    K = view.K
    return {"model": "SIMPLE_RADIAL", "width": view.width, "height": view.height,
            "params": np.array([K[0, 0], K[0, 2], K[1, 2], 0.0])}


def _camera_line(view) -> str:
    c = _camera(view)
    return " ".join([view.name, c["model"], str(c["width"]), str(c["height"])]
                    + [f"{p:.6f}" for p in c["params"]])


def build_views(variant: Variant):
    """The mini dataset's scene and cameras: ``(scene, db_views, day_views, night_views)``
    (:class:`casp_hloc.synthetic.View`, exact cam_from_world poses and COLMAP-convention K);
    deterministic, so tests can rebuild exact ground truth (e.g. tracks) for a dataset."""
    from ..synthetic import make_scene

    rng = np.random.default_rng(variant.seed)
    scene = make_scene(seed=variant.seed, num_boxes=5, room=7.0, wall_height=4.0)
    n_db, n_seq = variant.num_db, variant.num_sequence

    def db_name(i):
        if i >= n_db - n_seq:
            return f"sequences/nexus4_sequences/sequence_1/aachen_nexus4_seq1_{i:04d}.png"
        return f"db/{1000 + 17 * i}.jpg"

    db_angles = np.linspace(-80, 80, n_db)
    db = _views(rng, n_db, db_angles, (5.2, 6.0), (1.5, 2.2), variant.db_size, (55, 65), db_name)
    step = db_angles[1] - db_angles[0]
    day_angles = rng.uniform(-70, 70, variant.num_day) + step / 2
    night_angles = rng.uniform(-70, 70, variant.num_night) - step / 2
    day = _views(rng, variant.num_day, day_angles, (4.5, 5.8), (1.4, 2.0), variant.query_size,
                 (55, 65), lambda i: f"query/day/nexus5x/IMG_20161227_1602{10 + i:02d}.jpg")
    night = _views(rng, variant.num_night, night_angles, (4.5, 5.8), (1.4, 2.0),
                   variant.night_size, (58, 66),
                   lambda i: f"query/night/nexus5x/IMG_20161227_1915{10 + i:02d}.jpg")
    return scene, db, day, night


def generate(out: Path, variant: Variant) -> dict:
    """Write the mini Aachen dataset into ``out`` (see the module docstring); returns the
    manifest extras."""
    from ..synthetic import project

    scene, db, day, night = build_views(variant)
    n_db = len(db)
    rng = np.random.default_rng(variant.seed + 1)  # photometric changes
    images = out / IMAGE_DIRS[0 if variant.version == "1.1" else 1]

    # database images + reference model (poses, intrinsics, points for covisibility)
    db_images = []
    for v in db:
        img, _ = scene.render_view(v)
        write_image(images / v.name, img)
        db_images.append(img)
    tracks = scene.make_tracks(db, num_points=variant.num_points, seed=variant.seed,
                               noise_px=0.3)
    cameras, model_images = {}, []
    for i, (v, kp, ids) in enumerate(zip(db, tracks.keypoints, tracks.point_ids)):
        cameras[i + 1] = _camera(v)
        if not variant.model_points:
            kp, ids = np.zeros((0, 2)), np.zeros(0, np.int64) - 1
        model_images.append({"image_id": i + 1, "name": v.name, "camera_id": i + 1, "R": v.R,
                             "t": v.t, "xys": kp, "point3D_ids": ids + 1})
    obs: dict[int, list] = {}
    for i, (v, kp, ids) in enumerate(zip(db, tracks.keypoints, tracks.point_ids)):
        for k, pid in enumerate(ids):
            obs.setdefault(int(pid), []).append((i, k))
    points = []
    for pid in sorted(obs):
        track = obs[pid]
        errs, rgb = [], []
        for i, k in track:
            xy = tracks.keypoints[i][k]
            exact, _ = project(tracks.points3D[pid:pid + 1], db[i].K, db[i].R, db[i].t)
            errs.append(float(np.linalg.norm(exact[0] - xy)))
            x, y = np.clip(np.round(xy).astype(int), 0, [db[i].width - 1, db[i].height - 1])
            rgb.append(db_images[i][y, x])
        points.append({"point3D_id": pid + 1, "xyz": tracks.points3D[pid],
                       "rgb": np.mean(rgb, 0).astype(np.uint8), "error": float(np.mean(errs)),
                       "track": [(i + 1, k) for i, k in track]})
    if not variant.model_points:
        points = []
    if variant.version == "1.0":
        num_points = _write_nvm(out, db, tracks, {p["point3D_id"] - 1: p["rgb"] for p in points},
                                variant)
    else:
        write_colmap_binary(out / MODEL_DIR, cameras, model_images, points)
        num_points = len(points)

    # queries: images, intrinsics lists, ground truth, retrieval-style pairs
    pairs, gt = [], {}
    for group, views in (("day", day), ("night", night)):
        for v in views:
            img, depth = scene.render_view(v)
            if group == "day":
                img = photometric(img, rng, gain=rng.uniform(0.9, 1.1), gamma=rng.uniform(0.9, 1.1),
                                  tint=rng.uniform(0.95, 1.05, 3), noise=1.5)
            else:
                img = photometric(img, rng, gain=0.4, gamma=1.7, tint=(1.15, 0.85, 0.55),
                                  noise=5.0, blur=0.8)
            write_image(images / v.name, img)
            scores = overlap_scores(scene, v, depth, db)
            order = [int(j) for j in np.argsort(-scores, kind="stable")]
            top = order[:variant.num_retrieved - 1]
            distractor = order[-1]
            pairs += [(v.name, db[j].name) for j in top + [distractor]]
        write_lines(out / QUERY_LISTS[group], [_camera_line(v) for v in views])
        if views:  # an empty list (e.g. day-only) has no ground truth to evaluate
            write_pose_file(out / "ground_truth" / f"poses_{group}.txt",
                            {v.name: (v.R, v.t) for v in views})
            gt[group] = f"ground_truth/poses_{group}.txt"
    pairs_file = f"pairs/pairs-query-gt{variant.num_retrieved}.txt"
    write_pairs(out / pairs_file, pairs)
    return {"query_pairs": pairs_file, "ground_truth": gt,
            "num_db": n_db, "num_queries": {"day": len(day), "night": len(night)},
            "num_points3D": num_points}


def main(dataset_root: Path | None = None, variant: str = "default",
         overwrite: bool = False) -> Path:
    """Generate (or reuse) the embedded mini Aachen dataset; returns its folder."""
    return build_variant(GENERATOR_ID, GENERATOR_VERSION, VARIANTS, variant,
                         dataset_dir(dataset_root, variant), generate, overwrite)


def is_mini(dataset: Path) -> bool:
    return generated_by(dataset, GENERATOR_ID)


def build_parser():
    return generator_parser("python -m casp_hloc.datasets.mini_aachen",
                            "Generate the embedded mini Aachen-like dataset.", VARIANTS)


def cli(argv=None):
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
