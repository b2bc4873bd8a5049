"""The embedded mini InLoc-like dataset: a generator writing the layout of
:mod:`casp_hloc.datasets.inloc` (generated on first use, cached).

    python -m casp_hloc.datasets.mini_inloc [--dataset_root DIR] [--variant default|small] [--overwrite]

Beside the layout it writes ``pairs/pairs-query-gt<k>.txt`` (per query the cutouts of its floor
ranked by ground-truth overlap, top-1 first, plus one cutout of the other floor as a
distractor), ``ground_truth/poses_<floor>.txt`` (cam_from_floor-frame poses of the queries
of that floor, submission format) and ``casp_hloc_mini.json``. Each floor is its own
synthetic room (world unit 1 m) with its own frame, like InLoc's DUC1 and DUC2.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common import (build_variant, default_root, generated_by, generator_parser,
                     overlap_scores, photometric, write_image, write_lines, write_pose_file)
from .inloc import ALIGNMENT_DIR, CUTOUT_DIR, QUERY_DIR, parse_cutout_name, query_camera
from ..utils.cli import print_main, run as run_cli_main
from ..utils.parsers import write_pairs

GENERATOR_VERSION = 1
GENERATOR_ID = "casp_hloc.datasets.inloc"  # the manifest's generator id (kept: caches stay valid)


@dataclass(frozen=True)
class Variant:
    cutout_size: tuple[int, int]
    query_size: tuple[int, int]
    scans: tuple[tuple[str, ...], tuple[str, ...]]  # scan ids of DUC1, DUC2
    yaws: tuple[int, ...]
    queries_per_floor: int
    num_retrieved: int
    seed: int = 0


VARIANTS = {
    "default": Variant((320, 240), (400, 300), (("024", "025"), ("110", "111")), (0, 30, 60), 3, 4),
    "small": Variant((160, 120), (160, 120), (("024", "025"), ("110", "111")), (15, 45), 1, 3),
}
FLOORS = ("DUC1", "DUC2")


def dataset_dir(root: Path | None = None, variant: str = "default") -> Path:
    root = default_root() if root is None else Path(root)
    return root / ("mini_inloc" if variant == "default" else f"mini_inloc_{variant}")


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _alignment_lines(P: np.ndarray, floor: str, scan: str) -> list[str]:
    head = [
        "# casp_hloc mini InLoc scan alignment (synthetic).",
        f"# floor {floor}, scan {scan}",
        "# Lines 8-11 hold P_after_GICP, the 4x4 rigid transform from the scan frame",
        "# (the frame of XYZcut in the cutouts' .mat files) to the floor frame,",
        "# applied to column vectors [x y z 1]^T. Lines 1-7 are free text.",
        "#",
        "P_after_GICP:",
    ]
    return head + [" ".join(f"{v:.12f}" for v in row) for row in P]


def build_floors(variant: Variant) -> dict:
    """The mini dataset's geometry per floor: ``{floor: {"scene", "scans": {scan: P (4,4)
    scan -> floor}, "cutouts": [View], "queries": [View]}}`` (exact cam_from_floor poses,
    COLMAP-convention K); deterministic, so tests can rebuild exact ground truth."""
    from ..synthetic import View, intrinsics, look_at, make_scene

    rng = np.random.default_rng(variant.seed)
    floors = {}
    qid = 731
    for fi, floor in enumerate(FLOORS):
        scene = make_scene(seed=variant.seed + 11 + fi, num_boxes=4, room=6.0, wall_height=3.0)
        scans, cutouts = {}, []
        for si, scan in enumerate(variant.scans[fi]):
            centre = np.array([(-1.6 if si == 0 else 1.6) + rng.normal(0, 0.2),
                               -4.6 + rng.normal(0, 0.2), 1.5 + rng.normal(0, 0.05)])
            mid = np.mean(variant.yaws)
            # scan frame: yaw so that the middle cutout faces the room (+y), tiny tilt
            R_scan = (_rot_z(np.deg2rad(90.0 - mid + rng.normal(0, 5.0)))
                      @ _rot_x(np.deg2rad(rng.normal(0, 1.0))))
            P = np.eye(4)
            P[:3, :3], P[:3, 3] = R_scan, centre
            scans[scan] = P
            for yaw in variant.yaws:
                pitch = 0
                d_scan = np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw)), -0.12])
                R, t = look_at(centre, centre + R_scan @ d_scan)
                w, h = variant.cutout_size
                name = f"{CUTOUT_DIR}/{floor}/{scan}/DUC_cutout_{scan}_{yaw}_{pitch}.jpg"
                cutouts.append(View(name, intrinsics(w, h, 60.0), w, h, R, t))
        queries = []
        for _ in range(variant.queries_per_floor):
            c = np.array([rng.uniform(-2.2, 2.2), rng.uniform(-4.3, -3.0), rng.uniform(1.2, 1.8)])
            target = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.0, 2.5),
                               rng.uniform(0.6, 1.4)])
            R, t = look_at(c, target)
            w, h = variant.query_size
            f, cx, cy = query_camera(w, h)["params"]
            K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
            queries.append(View(f"{QUERY_DIR}/IMG_{qid:04d}.JPG", K, w, h, R, t))
            qid += 1
        floors[floor] = {"scene": scene, "scans": scans, "cutouts": cutouts, "queries": queries}
    return floors


def generate(out: Path, variant: Variant) -> dict:
    """Write the mini InLoc dataset into ``out`` (see the module docstring)."""
    from scipy.io import savemat

    from ..synthetic import backproject

    floors = build_floors(variant)
    rng = np.random.default_rng(variant.seed + 1)  # scan holes, photometric changes
    for floor, fl in floors.items():
        scene = fl["scene"]
        for scan, P in fl["scans"].items():
            write_lines(out / ALIGNMENT_DIR / floor / "transformations" / f"DUC_trans_{scan}.txt",
                        _alignment_lines(P, floor, scan))
        for view in fl["cutouts"]:
            P = fl["scans"][parse_cutout_name(view.name)["scan"]]
            img, depth = scene.render_view(view)
            write_image(out / view.name, img, jpeg_quality=95)
            w, h = view.width, view.height
            ys, xs = np.mgrid[0:h, 0:w]
            xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
            X = backproject(xy, depth.ravel(), view.K, view.R, view.t)
            X_scan = (X - P[:3, 3]) @ P[:3, :3]  # R_scan^T (X - c)
            X_scan[depth.ravel() <= 0] = np.nan
            xyz = X_scan.reshape(h, w, 3)
            for _ in range(2):  # scanner holes (missing returns)
                cx, cy = rng.integers(0, w), rng.integers(0, h)
                r = max(3, int(min(w, h) * rng.uniform(0.04, 0.08)))
                xyz[(xs - cx) ** 2 + (ys - cy) ** 2 < r * r] = np.nan
            savemat(str(out / f"{view.name}.mat"), {"XYZcut": xyz.astype(np.float32)},
                    do_compression=True)

    pairs, gt, groups = [], {}, {}
    for fi, floor in enumerate(FLOORS):
        scene, cutouts, queries = (floors[floor][k] for k in ("scene", "cutouts", "queries"))
        other = floors[FLOORS[1 - fi]]["cutouts"]
        for v in queries:
            img, depth = scene.render_view(v)
            img = photometric(img, rng, gain=rng.uniform(0.8, 1.2), gamma=rng.uniform(0.85, 1.15),
                              tint=rng.uniform(0.92, 1.08, 3), noise=2.0, blur=0.5)
            write_image(out / v.name, img, jpeg_quality=92)
            scores = overlap_scores(scene, v, depth, cutouts)
            order = [int(j) for j in np.argsort(-scores, kind="stable")]
            picked = [cutouts[j].name for j in order[:variant.num_retrieved - 1]]
            picked.append(other[int(rng.integers(0, len(other)))].name)
            pairs += [(v.name, r) for r in picked]
        write_pose_file(out / "ground_truth" / f"poses_{floor}.txt",
                        {v.name: (v.R, v.t) for v in queries})
        gt[floor] = f"ground_truth/poses_{floor}.txt"
        groups[floor] = [v.name for v in queries]
    pairs_file = f"pairs/pairs-query-gt{variant.num_retrieved}.txt"
    write_pairs(out / pairs_file, pairs)
    return {"pairs": pairs_file, "ground_truth": gt, "groups": groups,
            "num_cutouts": sum(len(f["cutouts"]) for f in floors.values())}


def main(dataset_root: Path | None = None, variant: str = "default",
         overwrite: bool = False) -> Path:
    """Generate (or reuse) the embedded mini InLoc dataset; returns its folder."""
    return build_variant(GENERATOR_ID, GENERATOR_VERSION, VARIANTS, variant,
                         dataset_dir(dataset_root, variant), generate, overwrite)


def is_mini(dataset: Path) -> bool:
    return generated_by(dataset, GENERATOR_ID)


def build_parser():
    return generator_parser("python -m casp_hloc.datasets.mini_inloc",
                            "Generate the embedded mini InLoc-like dataset.", VARIANTS)


def cli(argv=None):
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
