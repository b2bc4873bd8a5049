"""Shared evaluation helpers: the SIFT + ratio-test baseline, the CasP matcher, AUC, tables.

All keypoints are in original-image pixels with pixel centres at integers (OpenCV convention).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from ..utils import io
from ..utils.image import to_gray_float
from ..utils.pixels import original_to_resized


def auc(errors, thresholds) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1], with the
    recall linearly interpolated between sorted errors (the SuperGlue / LoFTR ``pose_auc`` rule;
    failures count as infinite error)."""
    errors = np.sort(np.asarray(errors, np.float64))
    n = len(errors)
    out = []
    for t in thresholds:
        if n == 0:
            out.append(0.0)
            continue
        e = np.concatenate([[0.0], errors[errors < t], [t]])
        r = np.concatenate([[0.0], np.arange(1, (errors < t).sum() + 1) / n])
        r = np.concatenate([r, [r[-1]]])
        out.append(float(np.trapezoid(r, e) / t) if hasattr(np, "trapezoid") else float(np.trapz(r, e) / t))
    return out


def to_uint8_gray(image: np.ndarray) -> np.ndarray:
    return np.round(to_gray_float(image) * 255).astype(np.uint8)


class SiftMatcher:
    """OpenCV SIFT + Lowe ratio test (mutual nearest neighbours not required)."""

    name = "sift"

    def __init__(self, ratio: float = 0.8, max_features: int = 8000, resize_max: int | None = None):
        self.ratio, self.resize_max = ratio, resize_max
        self.sift = cv2.SIFT_create(nfeatures=max_features)
        self.fingerprint = f"opencv-sift-{cv2.__version__}-ratio{ratio}-n{max_features}-r{resize_max}"

    def _detect(self, image: np.ndarray):
        g = to_uint8_gray(image)
        s = 1.0
        if self.resize_max and max(g.shape) > self.resize_max:
            s = self.resize_max / max(g.shape)
            g = cv2.resize(g, (round(g.shape[1] * s), round(g.shape[0] * s)), interpolation=cv2.INTER_AREA)
        kps, desc = self.sift.detectAndCompute(g, None)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        # Back to original pixels: the detector's image is the original scaled by s, i.e. an
        # "original" whose "resized" version is the image the points are wanted in.
        pts = original_to_resized(pts, s)
        return pts, desc

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict:
        p0, d0 = self._detect(image0)
        p1, d1 = self._detect(image1)
        empty = {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
                 "scores": np.zeros(0, np.float32)}
        if d0 is None or d1 is None or len(p0) < 2 or len(p1) < 2:
            return empty
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if not good:
            return empty
        i0 = np.array([m.queryIdx for m in good])
        i1 = np.array([m.trainIdx for m in good])
        return {"keypoints0": p0[i0], "keypoints1": p1[i1],
                "scores": np.array([1.0 - m.distance / 512 for m in good], np.float32)}


class CaspEval:
    """Wraps :class:`casp_hloc.matchers.CasPMatcher` for the evaluation loops."""

    name = "casp"

    def __init__(self, weights: str | None, resize_max: int, threshold: float | None = None,
                 model: str | None = None, device: str | None = None,
                 train_size: int | None = None):
        from ..matchers import CasPMatcher

        given = {"threshold": threshold, "model": model, "train_size": train_size}
        conf = {k: v for k, v in given.items() if v is not None}  # None: the weights' own
        self.matcher = CasPMatcher(weights=weights, resize_max=resize_max, device=device, **conf)
        self.fingerprint = self.matcher.fingerprint

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict:
        return self.matcher.match(image0, image1)


def timed_match(matcher, image0, image1) -> tuple[dict, float]:
    t0 = time.perf_counter()
    out = matcher.match(image0, image1)
    return out, time.perf_counter() - t0


def format_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Plain-text table: columns = (key, header, format)."""
    head = [h for _, h, _ in columns]
    body = [[(f.format(r[k]) if r.get(k) is not None else "-") for k, _, f in columns] for r in rows]
    widths = [max(len(h), *(len(b[c]) for b in body)) if body else len(h) for c, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(b) for b in body])


def method_summary(per_pair: list[dict], method, thresholds) -> dict:
    """AUC (in %) at ``thresholds`` of the per-pair ``error`` of ``method`` and its mean matches,
    inliers and seconds per pair."""
    recs = [r[method.name] for r in per_pair]
    a = auc([r["error"] for r in recs], thresholds)

    def mean(key):
        return float(np.mean([r[key] for r in recs])) if recs else 0.0

    return {**{f"auc@{t}": 100 * v for t, v in zip(thresholds, a)}, "matches": mean("matches"),
            "inliers": mean("inliers"), "time": mean("time"), "fingerprint": method.fingerprint}


def write_result(json_path: Path, result: dict) -> Path:
    """Write an evaluation result as JSON atomically (NaN -> null)."""
    return io.write_json(json_path, result, indent=2,
                         default=lambda x: None if x != x else str(x))


def result_table(result: dict, columns: list[tuple[str, str, str]]) -> str:
    """The printed table of an evaluation result: a title line, then one row per method."""
    rows = [{"method": k, **v} for k, v in result["methods"].items()]
    return f"{result['data']} ({result['n_pairs']} pairs)\n" + format_table(rows, [("method", "method", "{}")] + columns)


def eval_parser(prog: str, description: str, ransac_thresh: float, ransac_help: str) -> argparse.ArgumentParser:
    """The evaluation CLIs' shared flags (keywords of their ``main``)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--weights", default=None, help="path / weights-table name / 'random'; default: shipped")
    p.add_argument("--resize_max", type=int, default=640)
    p.add_argument("--json", dest="json_path", type=Path, default=None)
    p.add_argument("--max_pairs", type=int, default=None)
    p.add_argument("--ransac_thresh", type=float, default=ransac_thresh, help=ransac_help)
    p.add_argument("--threshold", type=float, default=None, help="CasP coarse threshold (default: matcher's)")
    p.add_argument("--model", default=None, help="casp_lite | casp_full (default: matcher's)")
    p.add_argument("--no_sift", dest="sift", action="store_false")
    p.add_argument("--device", default=None)
    return p


def match_agreement(reference: dict, other: dict, tolerances=(0.5, 1.0)) -> dict:
    """How well ``other`` reproduces the ``reference`` matches (e.g. a fast mode against the
    exact one). Both dicts hold ``keypoints0`` / ``keypoints1`` (N, 2) in the same pixels.

    Returns ``within_<t>``: the fraction of reference matches that have a match in ``other``
    with all four coordinates within ``t`` px (max norm), for each tolerance; ``same``: the
    fraction with exactly equal keypoints; ``n_reference``, ``n_other``.
    """
    from scipy.spatial import cKDTree

    ref = np.concatenate([reference["keypoints0"], reference["keypoints1"]], 1).astype(np.float64)
    oth = np.concatenate([other["keypoints0"], other["keypoints1"]], 1).astype(np.float64)
    out = {"n_reference": len(ref), "n_other": len(oth)}
    if len(ref) == 0 or len(oth) == 0:
        out.update({f"within_{t:g}": float(len(ref) == 0) for t in tolerances}, same=float(len(ref) == 0))
        return out
    dist, _ = cKDTree(oth).query(ref, k=1, p=np.inf)
    for t in tolerances:
        out[f"within_{t:g}"] = float((dist <= t).mean())
    out["same"] = float((dist == 0).mean())
    return out

