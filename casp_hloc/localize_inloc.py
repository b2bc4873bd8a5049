"""Localize InLoc queries: database keypoints lifted to 3D with the cutouts' scans, then PnP.

    python -m casp_hloc.localize_inloc --dataset_dir datasets/inloc --retrieval pairs.txt \\
        --features feats.h5 --matches matches.h5 --results poses.txt

There is no SfM model. For each query (the keys of the retrieval/pairs file) and each
retrieved cutout with at least ``skip_matches`` matches (read with
:func:`casp_hloc.utils.h5.get_matches`, either stored order), the matched cutout keypoints are
lifted to 3D by sampling the cutout's ``XYZcut`` (``<cutout>.mat``, scan frame) bilinearly,
falling back to the nearest pixel where a bilinear neighbour has no depth (NaN), and
moved to the floor frame with the scan's ``P_after_GICP``
(``database/alignments/<floor>/transformations/<bldg>_trans_<scan>.txt``, lines 8-11). The
2D-3D correspondences of all cutouts are concatenated (the lifting visits the cutouts in order, so
each ``.mat`` is read once however many queries retrieved it) and COLMAP's LO-RANSAC P3P +
refinement estimates ``cam_from_world`` with InLoc's query intrinsics
(:func:`casp_hloc.datasets.inloc.query_camera`: SIMPLE_PINHOLE, f = 28/36 * max(W, H),
principal point (W/2, H/2)).

Pixel convention: keypoints are hloc-convention pixels (centres at integers) both for the
XYZcut lookup (row y, column x = pixel centre (x, y)) and for PnP, where
:mod:`casp_hloc.colmap` applies COLMAP's +0.5 to match the COLMAP-convention principal point
(hloc passes the raw keypoints with that principal point: a 0.5 px bias it does not have here).

Fallback (``fallback``, on by default; ``--no_fallback`` / ``fallback=False`` turns it off): a
query that cannot be localized still gets a line, the pose of the retrieved cutout with the
most matches to it (ties and queries without any match: the earlier in the retrieval list).
A cutout's pose is estimated from its own scan: a grid of its pixels against their
``XYZcut`` points (floor frame), P4Pf (focal length estimated) + refinement. Fallbacks are
counted (``num_fallback``) and named (``fallback``: query -> cutout) in the log and the summary,
never counted as localized; without the fallback a failed query has no line.

Thresholds: ``ransac.max_error`` is in pixels of the query image (hloc's 48 px for InLoc's
4032x3024 queries; the ``small_images`` preset scales it for ~400 px images); the log states it
as a fraction of the median query size.

Outputs: ``results`` (``IMG_0731.JPG qw qx qy qz tx ty tz``, InLoc's submission format, one line
per localized query and per fallback), ``<results>_logs.pkl`` and ``<results>_summary.json``.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import colmap
from .conf import merge, to_json
from .datasets.inloc import alignment_file, query_camera, read_alignment, read_xyzcut, scan_file
from .utils import h5, io
from .utils.image import read_image
from .utils.parsers import parse_retrieval
from .utils.cli import run as run_cli_main
from .utils.pixels import resized_to_original
from .localize_common import (check_inputs_fit, estimate_pose, localizer_cli, log_pnp_threshold,
                              previous_run_done, write_outputs)

logger = logging.getLogger("casp_hloc")

confs = {
    "default": {
        "ransac": {"max_error": 48.0, "min_inlier_ratio": 0.1},  # px at 4032x3024 (hloc's 48)
        "refinement": {"refine_focal_length": False, "refine_extra_params": False},
        "skip_matches": 20,       # ignore a cutout with fewer matches (hloc's notebook: 20)
        "min_num_inliers": 10,    # accept a pose only with at least this many inliers
        "focal_ratio": 28.0 / 36.0,  # f = focal_ratio * max(W, H) (InLoc's iPhone 7 convention)
        "fallback": True,         # failed queries get a fallback pose (module docs)
        "seed": 0,                # RANSAC seed (None = non-deterministic)
    },
}
# the same procedure for small images (e.g. the embedded mini dataset, 400 px wide queries):
# the RANSAC threshold scaled with the image size (48 px * 400 / 4032 ~ 5 px)
confs["small_images"] = merge(confs["default"], {"ransac": {"max_error": 6.0}, "skip_matches": 10})



def lift_keypoints(xyz: np.ndarray, keypoints: np.ndarray, image_size: tuple[int, int] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N,3) and validity (N,) of hloc-convention keypoints (N,2) sampled from an
    (H,W,3) ``XYZcut``: bilinear where all four neighbours have depth, else the nearest pixel;
    keypoints are clamped to the pixel-centre range. If the image size (W, H) differs from the
    scan's, keypoints are mapped with the resize rule (about pixel corners)."""
    h, w = xyz.shape[:2]
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if image_size is not None and tuple(image_size) != (w, h):
        kp = resized_to_original(kp, np.array([w / image_size[0], h / image_size[1]]))  # to scan px
    x = np.clip(kp[:, 0], 0, w - 1)
    y = np.clip(kp[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    bil = ((1 - ax) * (1 - ay) * xyz[y0, x0] + ax * (1 - ay) * xyz[y0, x1]
           + (1 - ax) * ay * xyz[y1, x0] + ax * ay * xyz[y1, x1])
    near = xyz[np.rint(y).astype(np.int64), np.rint(x).astype(np.int64)]
    out = np.where(np.isfinite(bil).all(1, keepdims=True), bil, near)
    valid = np.isfinite(out).all(1)
    return out, valid


def _image_size(ff, dataset_dir: Path, name: str) -> tuple[int, int]:
    size = h5.read_image_size(ff, name)
    if size is None:  # e.g. a features file written by hloc: read the image itself
        img = read_image(dataset_dir / name, grayscale=True)
        size = (img.shape[1], img.shape[0])
    return size


def lift_matches(dataset_dir: Path, retrieval: dict[str, list[str]], ff, fm,
                 skip_matches: int) -> dict[tuple[str, str], dict]:
    """Per (query, cutout) pair: the matched query keypoints ``p2d`` (K,2) and floor-frame
    ``p3d`` (K,3) of the cutout keypoints that have depth, ``num_matches``, or ``skipped`` (why).

    Visits the cutouts in sorted order and reads each ``XYZcut`` once for all the queries that
    retrieved it (netvlad40: 14,240 pairs but ~2,000 cutouts of 46 MB each)."""
    by_cutout: dict[str, list[str]] = {}
    for q, retrieved in retrieval.items():
        if h5.has_keypoints(ff, q):
            for r in retrieved:
                by_cutout.setdefault(r, []).append(q)
    kp_query: dict[str, np.ndarray] = {}
    alignments: dict[Path, np.ndarray] = {}
    out: dict[tuple[str, str], dict] = {}
    for r in tqdm(sorted(by_cutout), desc="Lifting cutouts", unit="cutout"):
        todo = []
        for q in by_cutout[r]:
            try:
                m, _ = h5.get_matches(fm, q, r)
            except ValueError:
                out[q, r] = {"skipped": "not in the matches file"}
                continue
            if len(m) < max(1, skip_matches):
                out[q, r] = {"skipped": f"{len(m)} matches", "num_matches": len(m)}
                continue
            todo.append((q, m))
        if not todo:
            continue
        kpr = h5.read_keypoints(ff, r)
        xyz = read_xyzcut(scan_file(dataset_dir, r))
        path = alignment_file(dataset_dir, r)
        if path not in alignments:
            alignments[path] = read_alignment(path)
        P = alignments[path]
        size = h5.read_image_size(ff, r)
        for q, m in todo:
            if q not in kp_query:
                kp_query[q] = h5.read_keypoints(ff, q)
            if m[:, 0].max() >= len(kp_query[q]) or m[:, 1].max() >= len(kpr):
                raise ValueError(f"Matches ({q}, {r}) index keypoints beyond those of the features "
                                 "file: were they made with another features file?")
            X, valid = lift_keypoints(xyz, kpr[m[:, 1]], size)
            out[q, r] = {"p2d": kp_query[q][m[valid, 0]], "p3d": X[valid] @ P[:3, :3].T + P[:3, 3],
                         "num_matches": len(m)}
    return out


def correspondences(lifted: list[tuple[str, dict]]) -> dict:
    """Concatenate one query's ``(cutout, lifted pair)`` list (retrieval order): 2D query
    keypoints (N,2), floor-frame 3D points (N,3), per-cutout counts (``{"p2d", "p3d", "db",
    "num_matches", "skipped"}``)."""
    p2d, p3d, used, skipped = [], [], [], []
    num_matches = 0
    for r, pair in lifted:
        if "skipped" in pair:
            skipped.append((r, pair["skipped"]))
            continue
        num_matches += pair["num_matches"]
        p2d.append(pair["p2d"])
        p3d.append(pair["p3d"])
        used.append((r, len(pair["p2d"]), pair["num_matches"]))
    cat = (lambda a, d: np.concatenate(a) if a else np.zeros((0, d)))
    return {"p2d": cat(p2d, 2), "p3d": cat(p3d, 3), "db": used, "num_matches": num_matches,
            "skipped": skipped}


FALLBACK_RULE = ("pose of the retrieved cutout with the most matches, estimated from the "
                 "cutout's scan")


def cutout_pose(dataset_dir: Path, cutout: str, grid: int = 40, seed: int | None = 0
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """cam_from_floor (qvec wxyz, t) of a cutout from its own scan: a ``grid`` x ``grid`` lattice
    of pixel centres with depth against their ``XYZcut`` points moved to the floor frame, P4Pf
    (focal length estimated, principal point at the image centre) + refinement. None when too
    few pixels have depth or no pose is found."""
    xyz = read_xyzcut(scan_file(dataset_dir, cutout))
    P = read_alignment(alignment_file(dataset_dir, cutout))
    h, w = xyz.shape[:2]
    xs = np.unique(np.linspace(0, w - 1, grid).round().astype(int))
    ys = np.unique(np.linspace(0, h - 1, grid).round().astype(int))
    gx, gy = np.meshgrid(xs, ys)
    X = xyz[gy.ravel(), gx.ravel()]
    ok = np.isfinite(X).all(1)
    if ok.sum() < 12:
        return None
    p2d = np.stack([gx.ravel(), gy.ravel()], 1)[ok].astype(np.float64)
    p3d = X[ok] @ P[:3, :3].T + P[:3, 3]
    cam = {"model": "SIMPLE_PINHOLE", "width": w, "height": h,
           "params": np.array([float(max(w, h)), w / 2.0, h / 2.0])}
    ret = colmap.estimate_absolute_pose(p2d, p3d, cam, max_error=0.01 * max(w, h), seed=seed,
                                        estimate_focal_length=True, refine_focal_length=True)
    if ret is None or ret["num_inliers"] < 0.5 * len(p2d):
        return None
    return ret["qvec"], ret["t"]


def _fallback(dataset_dir: Path, retrieved: list[str], pairs: list[dict], cache: dict,
              seed: int | None) -> dict | None:
    """The fallback of a failed query (module docstring) from its retrieved cutouts and their
    lifted pairs (``num_matches`` where known)."""
    order = sorted(range(len(retrieved)), key=lambda k: -pairs[k].get("num_matches", 0))
    for k in order:
        r = retrieved[k]
        if r not in cache:
            try:
                cache[r] = cutout_pose(dataset_dir, r, seed=seed)
            except (FileNotFoundError, ValueError) as err:
                logger.warning("No fallback pose from cutout %s: %s", r, err)
                cache[r] = None
        if cache[r] is not None:
            n = pairs[k].get("num_matches", 0)
            return {"pose": cache[r], "source": f"{r} ({n} matches)", "db": r, "num_matches": n}
    return None


def main(dataset_dir: Path, retrieval: Path, features: Path, matches: Path, results: Path,
         conf: dict | None = None, skip_matches: int | None = None,
         ransac_thresh: float | None = None, fallback: bool | None = None,
         overwrite: bool = False) -> Path:
    """Localize every query of ``retrieval`` (``query cutout`` lines, names relative to
    ``dataset_dir``) and write the poses file ``results``; returns ``results``.

    ``conf`` overrides ``confs["default"]``; ``skip_matches``, ``ransac_thresh`` (px) and
    ``fallback`` override the conf when given. A finished ``results`` made with the same conf and inputs is kept
    (returned as is); one made with another conf raises unless ``overwrite``."""
    conf = merge(confs["default"], conf or {})
    if skip_matches is not None:
        conf["skip_matches"] = int(skip_matches)
    if ransac_thresh is not None:
        conf["ransac"]["max_error"] = float(ransac_thresh)
    if fallback is not None:
        conf["fallback"] = bool(fallback)
    dataset_dir, results = Path(dataset_dir), Path(results)
    io.require_paths(((dataset_dir, "dataset folder"), (retrieval, "retrieval/pairs file"),
                     (features, "features file"), (matches, "matches file")))
    inputs = {"dataset_dir": str(dataset_dir), "retrieval": str(retrieval),
              "features": str(features), "matches": str(matches)}
    if previous_run_done(results, conf, inputs, overwrite):
        return results
    logger.info("InLoc localization conf: %s", to_json(conf))
    t0 = time.perf_counter()
    ret = parse_retrieval(retrieval)
    if not ret:
        raise ValueError(f"No queries in {retrieval}")
    poses, logs, fallbacks = {}, {}, {}
    cutout_poses: dict = {}
    with h5.open_h5(features) as ff, h5.open_h5(matches) as fm:
        check_inputs_fit(ret, ff, fm, features, matches, retrieval)
        lifted = lift_matches(dataset_dir, ret, ff, fm, conf["skip_matches"])
        log_pnp_threshold(conf["ransac"]["max_error"],
                          [max(_image_size(ff, dataset_dir, q)) for q in ret if q in ff],
                          conf["min_num_inliers"],
                          f"; cutouts with fewer than {conf['skip_matches']} matches are skipped")
        for q, retrieved in tqdm(ret.items(), desc="Localizing", unit="query"):
            log: dict = {"db": retrieved, "PnP_ret": None}
            pairs = [lifted.pop((q, r), {"skipped": "query has no keypoints"}) for r in retrieved]
            if not h5.has_keypoints(ff, q):
                status = "no_matches"
                log["error"] = f"query has no keypoints in {features}"
            else:
                w, h = _image_size(ff, dataset_dir, q)
                cam = query_camera(w, h)
                cam["params"][0] = conf["focal_ratio"] * max(w, h)
                corr = correspondences(list(zip(retrieved, pairs)))
                log.update({"camera": cam, "num_matches": corr["num_matches"],
                            "cutouts_used": corr["db"], "cutouts_skipped": corr["skipped"],
                            "keypoints_query": corr["p2d"], "points3D": corr["p3d"]})
                status, pnp = estimate_pose(corr["p2d"], corr["p3d"], cam, corr["num_matches"],
                                            conf)
                log["PnP_ret"] = pnp
                if status == "localized":
                    poses[q] = (pnp["qvec"], pnp["t"])
            log["status"] = status
            if status != "localized" and conf["fallback"]:
                fb = _fallback(dataset_dir, retrieved, pairs, cutout_poses, conf["seed"])
                if fb is not None:
                    fallbacks[q] = fb
                    log["fallback"] = {k: v for k, v in fb.items() if k != "pose"}
            logs[q] = log
    return write_outputs(results, poses, logs, conf, inputs, t0, fallbacks=fallbacks,
                         fallback_rule=FALLBACK_RULE)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.localize_inloc",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--dataset_dir", type=Path, required=True,
                        help="InLoc root (query/, database/cutouts/, database/alignments/)")
    parser.add_argument("--retrieval", type=Path, required=True,
                        help="pairs file 'query cutout' (e.g. hloc's pairs-query-netvlad40.txt)")
    parser.add_argument("--features", type=Path, required=True,
                        help="features h5 (queries + cutouts)")
    parser.add_argument("--matches", type=Path, required=True, help="query-cutout matches h5")
    parser.add_argument("--results", type=Path, required=True, help="poses file to write")
    parser.add_argument("--conf", default="default", choices=list(confs),
                        help="preset, default: %(default)s")
    parser.add_argument("--skip_matches", type=int, default=None,
                        help="ignore cutouts with fewer matches (overrides the conf)")
    parser.add_argument("--ransac_thresh", type=float, default=None,
                        help="RANSAC max error in px (overrides the conf)")
    parser.add_argument("--no_fallback", dest="fallback", action="store_const", const=False,
                        default=None, help="no pose line for queries that cannot be localized "
                                           "(default: a fallback pose, see the module docs)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("overrides", nargs="*", default=[], help="conf overrides key.sub=value")
    return parser


def cli(argv=None) -> Path:
    return localizer_cli(build_parser(), main, confs, argv)


if __name__ == "__main__":
    run_cli_main(cli)
