"""Homography evaluation on the ``pairs.tsv`` layout (e.g. ``homography_cmp_homogr``, ``homography_evd``).

``DIR/pairs.tsv``: tab-separated ``name img0 img1 ...`` (lines starting with ``#`` are comments);
``DIR/<name>/<img0>``, ``DIR/<name>/<img1>`` and ``DIR/<name>/H_0to1.txt`` (3x3, p1 ~ H @ p0, pixel
coordinates of the stored images, centres at integers). For each method (CasP and the OpenCV SIFT
baseline, same run) the homography is estimated with ``cv2.findHomography`` (RANSAC) from the
matches in original pixels; the error is the mean distance of the four image-0 corners mapped by
the estimate and by the ground truth (infinite on failure); AUC@3/5/10 px summarise it.

    python -m casp_hloc.eval.homography --data DIR [--weights W] [--resize_max 640] [--json out.json]
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..utils.image import read_image
from .common import CaspEval, SiftMatcher, eval_parser, method_summary, result_table, timed_match, write_result
from ..utils.cli import parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")

THRESHOLDS = (3, 5, 10)


def read_pairs(data: Path) -> list[dict]:
    """Parse ``data/pairs.tsv`` -> list of {name, img0, img1, H (3, 3)}; errors name file and line."""
    path = Path(data) / "pairs.tsv"
    if not path.exists():
        raise FileNotFoundError(f"No pairs.tsv in {data}")
    pairs = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        cols = line.split("\t") if "\t" in line else line.split()
        if len(cols) < 3:
            raise ValueError(f"{path}:{n}: expected 'name img0 img1 ...', got {line!r}")
        name, i0, i1 = cols[:3]
        hp = Path(data) / name / "H_0to1.txt"
        if not hp.exists():
            raise FileNotFoundError(f"{path}:{n}: missing ground truth {hp}")
        H = np.loadtxt(hp, dtype=np.float64)
        if H.shape != (3, 3):
            raise ValueError(f"{hp}: expected a 3x3 matrix, got shape {H.shape}")
        pairs.append({"name": name, "img0": Path(data) / name / i0, "img1": Path(data) / name / i1, "H": H})
    return pairs


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, w: int, h: int) -> float:
    """Mean distance (px) of the 4 image-0 corners (pixel centres) mapped by H_est vs H_gt."""
    if H_est is None:
        return float("inf")
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], np.float64)
    a, b = c @ H_est.T, c @ H_gt.T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)
    return float(d.mean()) if np.isfinite(d).all() else float("inf")


def match_precision(kp0: np.ndarray, kp1: np.ndarray, H_gt: np.ndarray, thresh: float = 5.0) -> tuple[float, int]:
    """Share and count of matches whose image-1 point lies within ``thresh`` px of the ground-truth
    warp of its image-0 point (original pixels): a RANSAC-free measure of the matcher itself."""
    if len(kp0) == 0:
        return 0.0, 0
    p = np.concatenate([kp0.astype(np.float64), np.ones((len(kp0), 1))], 1) @ H_gt.T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.linalg.norm(p[:, :2] / p[:, 2:] - kp1.astype(np.float64), axis=1)
    ok = np.isfinite(d) & (d < thresh)
    return float(ok.mean()), int(ok.sum())


def estimate(kp0: np.ndarray, kp1: np.ndarray, thresh: float) -> tuple[np.ndarray | None, int]:
    if len(kp0) < 4:
        return None, 0
    H, mask = cv2.findHomography(kp0.astype(np.float64), kp1.astype(np.float64), cv2.RANSAC, thresh,
                                 maxIters=10000, confidence=0.9999)
    if H is None:
        return None, 0
    return H, int(mask.sum())


def main(data: Path, weights: str | None = None, resize_max: int = 640, json_path: Path | None = None,
         max_pairs: int | None = None, ransac_thresh: float = 3.0, threshold: float | None = None,
         model: str | None = None, sift: bool = True, device: str | None = None,
         train_size: int | None = None) -> dict:
    """Evaluate CasP (and SIFT) on ``data``; returns {"methods": {name: summary}, "pairs": [...]}
    and writes it to ``json_path`` if given."""
    pairs = read_pairs(Path(data))[:max_pairs]
    methods = [CaspEval(weights, resize_max, threshold=threshold, model=model, device=device,
                        train_size=train_size)]
    if sift:
        methods.append(SiftMatcher())
    per_pair = []
    for p in tqdm(pairs, desc="homography", mininterval=5.0):
        im0, im1 = read_image(p["img0"], grayscale=True), read_image(p["img1"], grayscale=True)
        rec = {"name": p["name"]}
        for m in methods:
            out, dt = timed_match(m, im0, im1)
            H, n_in = estimate(out["keypoints0"], out["keypoints1"], ransac_thresh)
            err = corner_error(H, p["H"], im0.shape[1], im0.shape[0])
            prec, correct = match_precision(out["keypoints0"], out["keypoints1"], p["H"])
            rec[m.name] = {"error": err, "matches": int(len(out["keypoints0"])), "inliers": n_in, "time": dt,
                           "precision@5": prec, "correct@5": correct}
        per_pair.append(rec)
        logger.debug("%s %s", p["name"], rec)
    summary = {}
    for m in methods:
        errs = [r[m.name]["error"] for r in per_pair]
        finite = [e for e in errs if np.isfinite(e)]
        summary[m.name] = {**method_summary(per_pair, m, THRESHOLDS),
                           "mean_error_finite": float(np.mean(finite)) if finite else None,
                           "failures": len(errs) - len(finite),
                           "precision@5": float(np.mean([r[m.name]["precision@5"] for r in per_pair]))
                           if per_pair else 0.0,
                           "correct@5": float(np.median([r[m.name]["correct@5"] for r in per_pair]))
                           if per_pair else 0.0}
    result = {"data": str(data), "n_pairs": len(per_pair), "resize_max": resize_max, "weights": weights,
              "ransac_thresh": ransac_thresh, "methods": summary, "pairs": per_pair}
    if json_path is not None:
        write_result(json_path, result)
    return result


def table(result: dict) -> str:
    return result_table(result, [
        ("auc@3", "AUC@3", "{:.1f}"), ("auc@5", "AUC@5", "{:.1f}"),
        ("auc@10", "AUC@10", "{:.1f}"), ("mean_error_finite", "mean err (px, finite)", "{:.2f}"),
        ("failures", "fail", "{}"), ("matches", "matches", "{:.0f}"), ("inliers", "inliers", "{:.0f}"),
        ("precision@5", "precision <5 px", "{:.3f}"), ("correct@5", "correct (median)", "{:.0f}"),
        ("time", "s/pair", "{:.3f}")])


def cli(argv=None) -> None:
    p = eval_parser("python -m casp_hloc.eval.homography", __doc__.split("\n\n")[0], 3.0,
                    "RANSAC reprojection threshold in original-image pixels")
    args = parse_args(p, argv)
    print(table(main(**vars(args))))


if __name__ == "__main__":
    run_cli_main(cli)
