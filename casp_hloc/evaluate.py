"""Pose errors and localization recall against ground truth (pure numpy).

    python -m casp_hloc.evaluate --results poses.txt --ground_truth gt_poses.txt --thresholds aachen

Both files are poses files (``name qw qx qy qz tx ty tz``, cam_from_world, see
:mod:`casp_hloc.utils.poses`). Errors: rotation = angle of ``R_est R_gt^T`` (degrees);
translation = distance between the camera centres (metres, i.e. the world unit), as on
visuallocalization.net. A ground-truth query missing from the results counts as a failure
(infinite error), so recall is over ALL ground-truth queries.

Threshold presets (metres, degrees): ``aachen`` (0.25, 2) / (0.5, 5) / (5, 10);
``inloc`` (0.25, 10) / (0.5, 10) / (1.0, 10); ``cambridge`` and ``7scenes`` (hloc's evaluation of
both): (0.01, 1) / (0.02, 2) / (0.03, 3) / (0.05, 5) / (0.25, 2) / (0.5, 5) / (5, 10). Also:
similarity alignment (Umeyama) of camera centres for SfM accuracy against ground truth.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .utils import io
from .utils.poses import Pose, qvec_to_rotmat, read_poses, rotation_angle
from .utils.cli import parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")

# hloc's Cambridge / 7-Scenes evaluation (Cambridge/utils.py): the same seven for both
_SCENE_THRESHOLDS = ((0.01, 1.0), (0.02, 2.0), (0.03, 3.0), (0.05, 5.0), (0.25, 2.0), (0.5, 5.0),
                     (5.0, 10.0))
THRESHOLDS = {
    "aachen": ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0)),
    "inloc": ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0)),
    "cambridge": _SCENE_THRESHOLDS,
    "7scenes": _SCENE_THRESHOLDS,
}
# the error of a query without a result where medians count it (hloc's Cambridge evaluation)
MISSING_ERROR = (180.0, float("inf"))


def rotation_error(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle (degrees) of the rotation taking R_gt to R_est."""
    return rotation_angle(np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T)


def pose_errors(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """(rotation error deg, camera-centre error in world units) of cam_from_world poses."""
    R_est, R_gt = np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64)
    c_est = -R_est.T @ np.asarray(t_est, np.float64)
    c_gt = -R_gt.T @ np.asarray(t_gt, np.float64)
    return rotation_error(R_est, R_gt), float(np.linalg.norm(c_est - c_gt))


def parse_thresholds(spec: str | Sequence) -> tuple[tuple[float, float], ...]:
    """A preset name, or "0.25,2;0.5,5" (metres,degrees;...), or a sequence of pairs."""
    if isinstance(spec, str):
        if spec in THRESHOLDS:
            return THRESHOLDS[spec]
        try:
            out = tuple(tuple(float(v) for v in item.split(","))
                        for item in spec.split(";") if item)
        except ValueError:
            out = ()
        if not out or any(len(t) != 2 for t in out):
            raise ValueError(f"Thresholds must be one of {list(THRESHOLDS)} or 'm,deg;m,deg;...', "
                             f"got {spec!r}")
        return out
    out = tuple((float(a), float(b)) for a, b in spec)
    if not out:
        raise ValueError("Empty threshold list")
    return out


def recall(errors: Mapping[str, tuple[float, float]], thresholds, num_queries: int | None = None
           ) -> list[float]:
    """Fraction of queries (``num_queries``, default ``len(errors)``) with translation error
    <= t AND rotation error <= r, per (t metres, r degrees) threshold. ``errors`` maps
    name -> (rotation deg, translation m); absent queries count as failures."""
    thresholds = parse_thresholds(thresholds)
    n = len(errors) if num_queries is None else int(num_queries)
    if n == 0:
        return [0.0 for _ in thresholds]
    e = np.array(list(errors.values()), np.float64).reshape(-1, 2)
    return [float(np.sum((e[:, 1] <= t) & (e[:, 0] <= r)) / n) for t, r in thresholds]


def evaluate(results: Path | Mapping[str, Pose], ground_truth: Path | Mapping[str, Pose],
             thresholds="aachen", only_gt_names: bool = True, exact_names: bool = False,
             missing_in_medians: bool = False) -> dict:
    """Compare two pose sets -> {"errors": {name: (rot deg, trans m)}, "recall": [...],
    "thresholds", "num_queries", "num_localized", "missing": [...], "median_rotation_deg",
    "median_translation_m"}. Names are matched exactly, then by basename (``exact_names``: only
    exactly, for names such as Cambridge's ``seq2/frame00001.png`` whose basenames repeat).
    The medians are over the localized queries, or with ``missing_in_medians`` over every
    ground-truth query, a missing one counting as :data:`MISSING_ERROR` (180 deg, inf m), as
    hloc's Cambridge / 7-Scenes evaluation does (``errors`` holds the localized ones only)."""
    res = read_poses(results) if isinstance(results, (str, Path)) else dict(results)
    gt = read_poses(ground_truth) if isinstance(ground_truth, (str, Path)) else dict(ground_truth)
    if not gt:
        raise ValueError("The ground truth holds no poses")
    by_base = {} if exact_names else {Path(k).name: k for k in res}
    errors, missing = {}, []
    for name, (q_gt, t_gt) in gt.items():
        key = name if name in res else by_base.get(Path(name).name)
        if key is None:
            missing.append(name)
            continue
        q_est, t_est = res[key]
        errors[name] = pose_errors(qvec_to_rotmat(q_est), t_est, qvec_to_rotmat(q_gt), t_gt)
    extra = sorted(set(res) - set(errors) - {by_base.get(Path(n).name) for n in errors})
    if extra:
        logger.warning("%d result(s) have no ground truth, e.g. %s", len(extra), extra[:3])
    thr = parse_thresholds(thresholds)
    e = np.array(list(errors.values()) + ([MISSING_ERROR] * len(missing) if missing_in_medians
                                          else []), np.float64).reshape(-1, 2)
    return {
        "thresholds": [list(t) for t in thr],
        "recall": recall(errors, thr, num_queries=len(gt)),
        "num_queries": len(gt), "num_localized": len(errors), "missing": missing,
        "median_rotation_deg": float(np.median(e[:, 0])) if len(e) else float("inf"),
        "median_translation_m": float(np.median(e[:, 1])) if len(e) else float("inf"),
        "errors": errors,
    }


def format_recall(report: Mapping) -> str:
    return " / ".join(f"{100 * r:.1f}" for r in report["recall"]) + "  (" + ", ".join(
        f"{t:g}m,{r:g}deg" for t, r in report["thresholds"]) + ")"


def align_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama) ``dst ~ s * R @ src + t`` for (N,3) points, N >= 3."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"Need matching (N>=3, 3) point sets, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if with_scale and var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def sfm_accuracy(est: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 gt: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """Align estimated cameras to ground truth by a similarity on the centres of the common
    images, then per-image centre error (GT units) and rotation error (deg). Poses are
    cam_from_world ``(R, t)``. Returns medians/means/maxima and the per-image errors."""
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        return {"num_common": len(names), "error": "fewer than 3 common images"}
    c_est = np.array([-est[n][0].T @ est[n][1] for n in names])
    c_gt = np.array([-gt[n][0].T @ gt[n][1] for n in names])
    s, R, t = align_similarity(c_est, c_gt)
    per = {}
    for n, ce, cg in zip(names, c_est, c_gt):
        # world_gt = s R world_est + t  =>  R_cam_from_gt = R_est R^T
        r_err = rotation_error(est[n][0] @ R.T, gt[n][0])
        per[n] = (r_err, float(np.linalg.norm(s * R @ ce + t - cg)))
    e = np.array(list(per.values()))
    return {"num_common": len(names), "scale": s,
            "median_center_error": float(np.median(e[:, 1])),
            "mean_center_error": float(e[:, 1].mean()),
            "max_center_error": float(e[:, 1].max()),
            "median_rotation_error_deg": float(np.median(e[:, 0])),
            "mean_rotation_error_deg": float(e[:, 0].mean()),
            "max_rotation_error_deg": float(e[:, 0].max()), "per_image": per}


def main(results: Path, ground_truth: Path, thresholds: str = "aachen",
         output: Path | None = None) -> Path | None:
    """Evaluate ``results`` against ``ground_truth``; log the recall and, if ``output`` is
    given, write the report (JSON with per-query errors) there and return it."""
    report = evaluate(results, ground_truth, thresholds)
    logger.info("Recall %s over %d queries (%d localized); median errors %.3f m, %.3f deg",
                format_recall(report), report["num_queries"], report["num_localized"],
                report["median_translation_m"], report["median_rotation_deg"])
    if output is None:
        return None
    errors = {k: list(v) for k, v in report["errors"].items()}
    return io.write_json(output, {**report, "errors": errors}, indent=2)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.evaluate",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, required=True, help="estimated poses file")
    parser.add_argument("--ground_truth", type=Path, required=True, help="ground-truth poses file")
    parser.add_argument("--thresholds", default="aachen",
                        help=f"{list(THRESHOLDS)} or 'm,deg;m,deg;...', default: %(default)s")
    parser.add_argument("--output", type=Path, default=None, help="JSON report to write")
    return parser


def cli(argv=None) -> dict:
    args = parse_args(build_parser(), argv)
    rep = evaluate(args.results, args.ground_truth, args.thresholds)
    main(**vars(args))
    print(f"Recall {format_recall(rep)}: {rep['num_localized']} / {rep['num_queries']} localized")
    return rep


if __name__ == "__main__":
    run_cli_main(cli)
