"""SfM benchmark: ``casp_hloc.reconstruct`` (CasP matches) vs COLMAP's own SIFT pipeline.

    python benchmarks/bench_sfm.py --outputs outputs/bench_sfm [--weights casp_hloc_lite]
        [--datasets sacre_coeur fountain-P11 Herz-Jesus-P8] [--methods sift casp]

Datasets (reference material, read-only): ``../shared/datasets/sacre_coeur/mapping`` (10
Flickr photos, no ground truth) and ``../shared/data/multiview_strecha/<scene>`` (images
1536x1024 with LIDAR-registered ground-truth poses in ``colmap_text/``). Both methods run in
the same invocation on the same machine, with the same camera setup (COLMAP's image
reader, ``--camera_mode`` default auto, SIMPLE_RADIAL, focal prior from EXIF or
1.2*max(W,H); ``--known_intrinsics`` uses the Strecha ground-truth PINHOLE intrinsics,
kept fixed, for both) and the same mapper seed.

A third method, ``sift_h5``, feeds OpenCV SIFT + mutual-NN ratio-test matches through the
same hloc-h5 -> ``reconstruct`` route as CasP (a real-data check of that route that needs
no weights); ``colmap_sift_h5`` does the same with COLMAP's SIFT written by
``casp_hloc.match_sift``.

Reported per (dataset, method): wall time (and its parts), registered images, 3D points,
mean track length, mean reprojection error; for Strecha also the camera-centre error
(metres) and rotation error (degrees) after a similarity alignment (Umeyama on the camera
centres) of the largest model to the ground truth. The table is printed and everything is
written to ``<outputs>/bench_sfm.json``.

The CasP half needs weights (``--weights``: a name from casp_hloc.weights or a path; the
shipped default when omitted). Without any, it is skipped with a message: the SIFT half
always runs. CPU-only runs of CasP at 1024 px are slow (minutes per scene); use
``--resize_max`` to trade accuracy for time, and report it.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path

from casp_hloc import colmap, evaluate, reconstruct
from casp_hloc.conf import merge
from casp_hloc.utils import io
from casp_hloc.utils.image import list_images
from colmap_sift import sift_reconstruct

ROOT = Path(__file__).resolve().parents[1]

logger = logging.getLogger("casp_hloc")
SHARED = ROOT.parent / "shared"
STRECHA = ("fountain-P11", "Herz-Jesus-P8", "Herz-Jesus-P25")


def dataset_paths(name: str) -> tuple[Path, Path | None]:
    """(image dir, ground-truth model dir or None)."""
    if name == "sacre_coeur":
        return SHARED / "datasets" / "sacre_coeur" / "mapping", None
    if name in STRECHA:
        base = SHARED / "data" / "multiview_strecha" / name
        return base / "images", base / "colmap_text"
    raise ValueError(f"Unknown dataset {name!r}; known: sacre_coeur, {', '.join(STRECHA)}")


def gt_poses(gt_dir: Path | None) -> dict | None:
    if gt_dir is None:
        return None
    model = colmap.read_model(gt_dir)
    return {im.name: (im.R, im.t) for im in model.images.values() if im.registered}


def gt_camera(gt_dir: Path) -> dict:
    model = colmap.read_model(gt_dir, with_points2D=False)
    cams = list(model.cameras.values())
    return cams[0]


def model_rows(model_dir: Path, gt: dict | None) -> dict:
    """What a row takes from the model itself (read once): the points seen in >= 3 images
    (comparable across mapper attempts, which differ in whether two-view tracks are kept:
    ``triangulation.ignore_two_view_tracks``) and, with ground truth, the pose accuracy."""
    model = colmap.read_model(model_dir, with_points2D=False)
    row = {"num_points3D_track3": int((model.track_lengths >= 3).sum())}
    if gt is not None:
        poses = {im.name: (im.R, im.t) for im in model.images.values() if im.registered}
        acc = evaluate.sfm_accuracy(poses, gt)
        acc.pop("per_image", None)
        row.update(acc)
    return row


def run_sift(images: Path, out: Path, gt: dict | None, args, cam: dict | None) -> dict:
    mapper = dict(reconstruct.confs["casp_sfm"]["mapper"])
    if cam is not None:
        mapper.update(ba_refine_focal_length=False, ba_refine_extra_params=False)
    t0 = time.perf_counter()
    res = sift_reconstruct(
        images, out, camera_mode=args.camera_mode,
        camera_model=cam["model"] if cam else "SIMPLE_RADIAL",
        camera_params=",".join(map(str, cam["params"])) if cam else None,
        num_threads=args.num_threads, seed=0, mapper_options=mapper)
    total = time.perf_counter() - t0
    row = {"time_s": total, **{f"time_{k}_s": v for k, v in res["timings"].items()},
           "num_models": len(res["models"])}
    if not res["models"]:
        return {**row, "num_reg_images": 0, "status": "no model"}
    best, stats = res["models"][0]
    return {**row, **stats, **model_rows(best, gt), "status": "ok"}


CASP_VARIANTS = {  # method -> match_pairs conf overrides
    "casp": {},                                   # the preset (fast mode, encoder cache on)
    "casp_exact": {"model": {"fast": False}},     # the official float32 forward, cache on
    "casp_nocache": {"model": {"fast": False}, "encoder_cache_mb": 0},  # the release before
}


def run_casp(images: Path, out: Path, gt: dict | None, args, cam: dict | None,
             variant: str = "casp") -> dict:
    from casp_hloc import match_pairs
    matcher = merge(match_pairs.confs[args.matcher_conf],
                    {"model": {"resize_max": args.resize_max}} if args.resize_max else {})
    matcher = merge(matcher, CASP_VARIANTS[variant])
    conf = {"matcher": matcher, "num_threads": args.num_threads}
    kw = {}
    if cam is not None:
        conf = merge(reconstruct.confs["casp_sfm_fixed_intrinsics"], conf)
        kw = {"camera_model": cam["model"], "camera_params": ",".join(map(str, cam["params"]))}
    t0 = time.perf_counter()
    try:
        sfm = reconstruct.main(images, out, conf=conf, camera_mode=args.camera_mode,
                               weights=args.weights, overwrite=True, **kw)
    except reconstruct.ReconstructionError as e:
        return {"time_s": time.perf_counter() - t0, "num_reg_images": 0, "status": str(e)}
    total = time.perf_counter() - t0
    s = json.loads((sfm / "summary.json").read_text())
    keys = ("num_images", "num_reg_images", "num_cameras", "num_points3D", "num_observations",
            "mean_track_length", "mean_reprojection_error", "num_models")
    return {"time_s": total, **{f"time_{k}_s": v for k, v in s["timings"].items()},
            **{k: s[k] for k in keys}, **model_rows(sfm, gt), "status": "ok"}


def sift_h5(images: Path, out: Path, names: list[str], pairs: list[tuple[str, str]],
            num_features: int = 8192, ratio: float = 0.8) -> tuple[Path, Path]:
    """OpenCV SIFT (RootSIFT) + mutual nearest neighbours with a ratio test, written as
    hloc h5 files (pixel centres at integers, as OpenCV's keypoints)."""
    import cv2
    import numpy as np

    from casp_hloc.utils import h5
    from casp_hloc.utils.image import read_image

    out.mkdir(parents=True, exist_ok=True)
    feats, matches = out / "feats-sift.h5", out / "matches-sift.h5"
    sift = cv2.SIFT_create(nfeatures=num_features)
    desc = {}
    with h5.open_h5(feats, "w") as fh:
        for n in names:
            img = read_image(images / n, grayscale=True)
            kps, d = sift.detectAndCompute(img, None)
            kp = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
            d = np.zeros((0, 128), np.float32) if d is None else d
            d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-8)).astype(np.float32)
            desc[n] = d
            h5.write_features(fh, n, kp, np.array([k.response for k in kps], np.float32),
                              (img.shape[1], img.shape[0]))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    with h5.open_h5(matches, "w") as fh:
        for a, b in pairs:
            m0 = np.full(len(desc[a]), -1, np.int32)
            if len(desc[a]) >= 2 and len(desc[b]) >= 2:
                fwd = bf.knnMatch(desc[a], desc[b], k=2)
                back = bf.knnMatch(desc[b], desc[a], k=1)
                bwd = {m[0].queryIdx: m[0].trainIdx for m in back if m}
                for m in fwd:
                    if len(m) == 2 and m[0].distance < ratio * m[1].distance \
                            and bwd.get(m[0].trainIdx) == m[0].queryIdx:
                        m0[m[0].queryIdx] = m[0].trainIdx
            h5.write_matches(fh, a, b, m0, (m0 >= 0).astype(np.float32))
    return feats, matches


def run_sift_h5(images: Path, out: Path, gt: dict | None, args, cam: dict | None,
                colmap_sift: bool = False) -> dict:
    """Our reconstruct on OpenCV-SIFT (or, ``colmap_sift``, casp_hloc.match_sift) h5 files: the
    import route CasP uses, on real data."""
    names = list_images(images)
    pairs = reconstruct.pairs_for_images(names)
    t0 = time.perf_counter()
    if colmap_sift:
        from casp_hloc import match_sift
        out.mkdir(parents=True, exist_ok=True)
        feats = out / "feats-colmap-sift.h5"
        matches = match_sift.main(images, feats, out / "matches-colmap-sift.h5")
    else:
        feats, matches = sift_h5(images, out, names, pairs)
    t_feat = time.perf_counter() - t0
    conf = {"num_threads": args.num_threads}
    kw = {}
    if cam is not None:
        conf = merge(reconstruct.confs["casp_sfm_fixed_intrinsics"], conf)
        kw = {"camera_model": cam["model"], "camera_params": ",".join(map(str, cam["params"]))}
    try:
        sfm = reconstruct.main(images, out, conf=conf, camera_mode=args.camera_mode,
                               features=feats, matches=matches, overwrite=True, **kw)
    except reconstruct.ReconstructionError as e:
        return {"time_s": time.perf_counter() - t0, "num_reg_images": 0, "status": str(e)}
    total = time.perf_counter() - t0
    s = json.loads((sfm / "summary.json").read_text())
    keys = ("num_images", "num_reg_images", "num_cameras", "num_points3D", "num_observations",
            "mean_track_length", "mean_reprojection_error", "num_models")
    return {"time_s": total, "time_features_matching_s": t_feat,
            **{f"time_{k}_s": v for k, v in s["timings"].items()},
            **{k: s[k] for k in keys}, **model_rows(sfm, gt), "status": "ok"}


def weights_available(spec) -> str | None:
    """None if usable, else the reason."""
    if spec == "random":
        return None
    try:
        from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights
        resolve_weights(spec or DEFAULT_WEIGHTS)
    except Exception as e:  # missing file / unknown name
        return str(e).splitlines()[0]
    return None


def fmt(v, spec):
    return format(v, spec) if isinstance(v, (int, float)) else "-"


def print_table(rows: list[dict]) -> None:
    head = ("dataset", "method", "time s", "reg/total", "points (>= 3 views)", "track", "reproj px",
            "centre err m (med/max)", "rot err deg (med/max)")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        centre = (f"{fmt(r.get('median_center_error'), '.4f')} / "
                  f"{fmt(r.get('max_center_error'), '.4f')}" if "median_center_error" in r else "-")
        rot = (f"{fmt(r.get('median_rotation_error_deg'), '.3f')} / "
               f"{fmt(r.get('max_rotation_error_deg'), '.3f')}"
               if "median_rotation_error_deg" in r else "-")
        print(f"| {r['dataset']} | {r['method']} | {fmt(r.get('time_s'), '.1f')} | "
              f"{r.get('num_reg_images', 0)}/{r.get('num_images_dataset', '?')} | "
              f"{r.get('num_points3D', '-')} ({r.get('num_points3D_track3', '-')}) | "
              f"{fmt(r.get('mean_track_length'), '.2f')} | "
              f"{fmt(r.get('mean_reprojection_error'), '.3f')} | {centre} | {rot} |")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--outputs", type=Path, default=ROOT / "outputs" / "bench_sfm")
    p.add_argument("--datasets", nargs="+",
                   default=["sacre_coeur", "fountain-P11", "Herz-Jesus-P8"])
    p.add_argument("--methods", nargs="+", default=["sift", "casp"],
                   choices=["sift", "sift_h5", "colmap_sift_h5", *CASP_VARIANTS],
                   help="sift: COLMAP's pipeline; sift_h5: OpenCV SIFT h5 files through our "
                        "reconstruct (the import route CasP uses); colmap_sift_h5: COLMAP SIFT h5 "
                        "files (casp_hloc.match_sift) through it; casp: CasP matches (the preset: "
                        "fast mode, encoder cache); casp_exact: model.fast=False; casp_nocache: "
                        "model.fast=False encoder_cache_mb=0 (the path before the cache)")
    p.add_argument("--weights", default=None, help="CasP weights (name or path); default: shipped")
    p.add_argument("--matcher_conf", default="casp_sfm", help="match_pairs preset for CasP")
    p.add_argument("--resize_max", type=int, default=None, help="override the matcher's resize_max")
    p.add_argument("--camera_mode", default="auto", choices=colmap.CAMERA_MODES)
    p.add_argument("--known_intrinsics", action="store_true",
                   help="Strecha: use the GT PINHOLE intrinsics (fixed) for both methods")
    p.add_argument("--num_threads", type=int, default=2)
    args = p.parse_args(argv)
    if not SHARED.exists():
        print(f"{SHARED} is not available: nothing to benchmark")
        return []
    args.outputs.mkdir(parents=True, exist_ok=True)
    from casp_hloc.utils import cpu

    print(f"CPU: {cpu.describe()}; {args.num_threads} thread(s)")
    skip_casp = (weights_available(args.weights)
                 if any(m in CASP_VARIANTS for m in args.methods) else None)
    if skip_casp:
        print(f"CasP half skipped: {skip_casp}")
    rows = []
    for ds in args.datasets:
        images, gt_dir = dataset_paths(ds)
        gt = gt_poses(gt_dir)
        cam = gt_camera(gt_dir) if (args.known_intrinsics and gt_dir is not None) else None
        n_images = len(list_images(images))
        for method in args.methods:
            if method in CASP_VARIANTS and skip_casp:
                continue
            out = args.outputs / ds / method
            if out.exists():
                shutil.rmtree(out)
            logger.info("=== %s / %s ===", ds, method)
            fn = {"sift": run_sift, "sift_h5": run_sift_h5,
                  "colmap_sift_h5": lambda *a: run_sift_h5(*a, colmap_sift=True),
                  **{v: (lambda *a, v=v: run_casp(*a, variant=v)) for v in CASP_VARIANTS}}[method]
            row = fn(images, out, gt, args, cam)
            row.update(dataset=ds, method=method, num_images_dataset=n_images,
                       weights=args.weights if method in CASP_VARIANTS else None,
                       resize_max=args.resize_max if method in CASP_VARIANTS else None,
                       known_intrinsics=cam is not None)
            rows.append(row)
            print_table([row])
    print()
    print_table(rows)
    for r in rows:
        if r.get("status") != "ok":
            print(f"{r['dataset']} / {r['method']}: {r.get('status')}")
    io.write_json(args.outputs / "bench_sfm.json", rows, indent=2, default=str)
    return rows


if __name__ == "__main__":
    main()
