"""Relative-pose evaluation on SuperGlue-format pairs (``pairs_with_gt.txt`` + ``images/``).

Each line: ``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`` with K for the stored image size and
X1 = R X0 + t. Matches (original pixels, centres at integers) are normalised with K, the essential
matrix is estimated with RANSAC (``ransac_thresh`` px divided by the mean focal length) and
decomposed with ``cv2.recoverPose``; the pose error is max(rotation error, translation-direction
error) in degrees (180 on failure), summarised by AUC@5/10/20. SIFT runs in the same loop.

    python -m casp_hloc.eval.relpose --data DIR [--weights W] [--resize_max 640] [--json out.json]
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..utils.image import read_image
from ..utils.poses import rotation_angle
from .common import CaspEval, SiftMatcher, eval_parser, method_summary, result_table, timed_match, write_result
from ..utils.cli import parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")

THRESHOLDS = (5, 10, 20)


def read_pairs(data: Path, pairs_file: str = "pairs_with_gt.txt") -> list[dict]:
    path = Path(data) / pairs_file
    if not path.exists():
        raise FileNotFoundError(f"No {pairs_file} in {data}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        c = line.split()
        if len(c) != 38:
            raise ValueError(f"{path}:{n}: expected 38 columns (name0 name1 rot0 rot1 K0 K1 T), got {len(c)}")
        if int(c[2]) or int(c[3]):
            raise ValueError(f"{path}:{n}: EXIF rotations {c[2]},{c[3]} are not supported (expected 0 0)")
        v = np.array(c[4:], np.float64)
        img_dir = Path(data) / "images"
        out.append({"name0": c[0], "name1": c[1], "img0": img_dir / c[0], "img1": img_dir / c[1],
                    "K0": v[:9].reshape(3, 3), "K1": v[9:18].reshape(3, 3), "T": v[18:].reshape(4, 4)})
    return out


def angle_error_mat(R1: np.ndarray, R2: np.ndarray) -> float:
    return rotation_angle(np.asarray(R1, np.float64).T @ np.asarray(R2, np.float64))


def angle_error_vec(v1: np.ndarray, v2: np.ndarray) -> float:
    n = np.linalg.norm(v1) * np.linalg.norm(v2)
    if n == 0:
        return 180.0
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(v1, v2)), np.dot(v1, v2))))


def estimate_pose(kp0, kp1, K0, K1, thresh: float = 0.5, conf: float = 0.99999):
    """(R, t, n_inliers) from pixel matches, or None with fewer than 5 matches / no solution."""
    if len(kp0) < 5:
        return None
    f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    n0 = (kp0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    n1 = (kp1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thresh / f, prob=conf, method=cv2.RANSAC)
    except cv2.error as err:  # degenerate samples can make OpenCV's 5-point solver assert
        logger.debug("findEssentialMat failed (%d matches): %s", len(kp0), err)
        return None
    if E is None:
        return None
    best = None
    for e in np.split(E, len(E) // 3):
        n, R, t, _ = cv2.recoverPose(e, n0, n1, np.eye(3), 1e9, mask=mask.copy())
        if best is None or n > best[2]:
            best = (R, t[:, 0], int(n))
    return best


def pose_error(T: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    err_t = angle_error_vec(t, T[:3, 3])
    err_t = min(err_t, 180 - err_t)  # the essential matrix fixes t only up to sign
    return angle_error_mat(R, T[:3, :3]), err_t


def main(data: Path, weights: str | None = None, resize_max: int = 640, json_path: Path | None = None,
         max_pairs: int | None = None, ransac_thresh: float = 0.5, threshold: float | None = None,
         model: str | None = None, sift: bool = True, device: str | None = None) -> dict:
    """Evaluate CasP (and SIFT) relative pose; returns the results dict (also written to ``json_path``)."""
    pairs = read_pairs(Path(data))[:max_pairs]
    methods = [CaspEval(weights, resize_max, threshold=threshold, model=model, device=device)]
    if sift:
        methods.append(SiftMatcher())
    per_pair = []
    for p in tqdm(pairs, desc="relpose", mininterval=5.0):
        im0, im1 = read_image(p["img0"], grayscale=True), read_image(p["img1"], grayscale=True)
        rec = {"name0": p["name0"], "name1": p["name1"]}
        for m in methods:
            out, dt = timed_match(m, im0, im1)
            est = estimate_pose(out["keypoints0"].astype(np.float64), out["keypoints1"].astype(np.float64),
                                p["K0"], p["K1"], ransac_thresh)
            if est is None:
                err_r = err_t = 180.0
                n_in = 0
            else:
                err_r, err_t = pose_error(p["T"], est[0], est[1])
                n_in = est[2]
            rec[m.name] = {"err_R": err_r, "err_t": err_t, "error": max(err_r, err_t),
                           "matches": int(len(out["keypoints0"])), "inliers": n_in, "time": dt}
        per_pair.append(rec)
    summary = {}
    for m in methods:
        errs = [r[m.name]["error"] for r in per_pair]
        summary[m.name] = {**method_summary(per_pair, m, THRESHOLDS),
                           "median_error": float(np.median(errs)) if errs else None}
    result = {"data": str(data), "n_pairs": len(per_pair), "resize_max": resize_max, "weights": weights,
              "ransac_thresh": ransac_thresh, "methods": summary, "pairs": per_pair}
    if json_path is not None:
        write_result(json_path, result)
    return result


def table(result: dict) -> str:
    return result_table(result, [
        ("auc@5", "AUC@5", "{:.1f}"), ("auc@10", "AUC@10", "{:.1f}"),
        ("auc@20", "AUC@20", "{:.1f}"), ("median_error", "median err (deg)", "{:.1f}"),
        ("matches", "matches", "{:.0f}"), ("inliers", "inliers", "{:.0f}"), ("time", "s/pair", "{:.3f}")])


def cli(argv=None) -> None:
    p = eval_parser("python -m casp_hloc.eval.relpose", __doc__.split("\n\n")[0], 0.5,
                    "pixels (divided by the mean focal)")
    args = parse_args(p, argv)
    print(table(main(**vars(args))))


if __name__ == "__main__":
    run_cli_main(cli)
