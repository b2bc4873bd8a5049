"""What the localizers (:mod:`casp_hloc.localize_sfm`, :mod:`casp_hloc.localize_inloc`) share:
query statuses and the PnP status ladder (:func:`estimate_pose`), the check of an earlier run,
the outputs beside the poses file (``<results>_logs.pkl`` in hloc's layout,
``<results>_summary.json``) and the CLI tail.

Fallback poses: a query that cannot be localized still gets a line in the poses file (the
benchmark servers expect one per query) when the localizer's ``fallback`` is on; the pose is
the localizer's documented guess (the retrieved database image with the most matches). The
query keeps its failure status; fallbacks are counted (``num_fallback``) and named
(``fallback``: query -> where its pose came from) in the summary and the log, never counted
as localized."""
from __future__ import annotations

import json
import logging
import pickle
import time
from collections import Counter
from pathlib import Path

import numpy as np

from . import colmap
from .conf import merge
from .utils import h5, io, keypoint_sets, records
from .utils.cli import run_cli
from .utils.poses import write_poses

logger = logging.getLogger("casp_hloc")

STATUSES = ("localized", "no_retrieval", "no_matches", "no_3d_points", "pnp_failed",
            "too_few_inliers")


def check_inputs_fit(retrieval: dict[str, list[str]], features_file, matches_file,
                     features: Path, matches: Path, retrieval_path: Path,
                     max_checked: int = 2000) -> None:
    """Refuse inputs that cannot belong together, instead of giving every query a fallback:
    a features file that holds none of the queries, a matches file that holds none of the
    query pairs, or matches whose indices leave the keypoints of ``features`` (a matches file
    of another features file). Queries that are merely hard still reach PnP and the fallback.
    Index checks read at most ``max_checked`` pairs."""
    with h5.open_h5(features_file) as ff, h5.open_h5(matches_file) as fm:
        _check_fit(retrieval, ff, fm, features, matches, retrieval_path, max_checked)


def _check_fit(retrieval, features_file, matches_file, features, matches, retrieval_path,
               max_checked) -> None:
    queries = [q for q, dbs in retrieval.items() if dbs]
    if not queries:
        return
    with_kp = [q for q in queries if h5.has_keypoints(features_file, q)]
    if not with_kp:
        raise ValueError(f"{features} holds none of the {len(queries)} queries of "
                         f"{retrieval_path} (e.g. {queries[0]!r}): it is not the features file "
                         "that matched these queries")
    pairs = [(q, d) for q in with_kp for d in retrieval[q]]
    found = []
    for q, d in pairs:
        if h5.has_pair(matches_file, q, d):
            found.append((q, d, *h5.find_pair(matches_file, q, d)))
    if not found:
        raise ValueError(f"{matches} holds none of the {len(pairs)} query pairs of "
                         f"{retrieval_path} (e.g. {pairs[0][0]} {pairs[0][1]}): it is not the "
                         "matches file of these pairs")
    recorded = keypoint_sets.recorded_keypoint_sets(matches_file)
    if recorded:
        for name in sorted({n for q, d, _, _ in found[:max_checked] for n in (q, d)}):
            if name in recorded and h5.has_keypoints(features_file, name):
                keypoint_sets.check_indexed_keypoints(recorded, name, h5.read_keypoints(features_file, name),
                                           matches, features)
    counts: dict[str, int | None] = {}
    for q, d, key, reverse in found[:max_checked]:
        first, second = (d, q) if reverse else (q, d)
        for name in (first, second):
            if name not in counts:
                counts[name] = h5.num_keypoints(features_file, name)
        n0, n1 = counts[first], counts[second]
        if n0 is None or n1 is None:
            continue  # an image without keypoints: that query's own failure
        matches0 = h5.read_matches0(matches_file, key)
        worst = int(matches0.max()) if len(matches0) else -1
        if len(matches0) > n0 or worst >= n1:
            raise ValueError(
                f"{matches} does not index the keypoints of {features}: pair {first} {second} "
                f"has {len(matches0)} match slots for {n0} keypoints of {first} and indices up "
                f"to {worst} for {n1} keypoints of {second}. Use the features file the matching "
                "wrote with this matches file.")


def estimate_pose(p2d: np.ndarray, p3d: np.ndarray, camera: dict, num_matches: int, conf: dict
                  ) -> tuple[str, dict | None]:
    """The status ladder of one query: ``no_matches`` (no 2D-2D match), ``no_3d_points`` (no
    match reaches a 3D point), ``pnp_failed``, ``too_few_inliers`` (below
    ``conf["min_num_inliers"]``) or ``localized``; with the PnP result (None before PnP or when
    it fails). ``conf`` holds the localizer's ``ransac``, ``refinement`` and ``seed`` entries."""
    if num_matches == 0:
        return "no_matches", None
    if len(p2d) == 0:
        return "no_3d_points", None
    ret = colmap.estimate_absolute_pose(
        p2d, p3d, camera, max_error=conf["ransac"]["max_error"],
        min_inlier_ratio=conf["ransac"]["min_inlier_ratio"], seed=conf["seed"],
        refine_focal_length=conf["refinement"]["refine_focal_length"],
        refine_extra_params=conf["refinement"]["refine_extra_params"])
    if ret is None:
        return "pnp_failed", None
    if ret["num_inliers"] < conf["min_num_inliers"]:
        return "too_few_inliers", ret
    return "localized", ret


THRESHOLD_RANGE = (0.002, 0.03)  # PnP threshold / image size usually chosen (hloc's presets)


def log_pnp_threshold(max_error: float, sizes: list[int], min_num_inliers: int,
                      extra: str = "") -> None:
    """Log the PnP threshold in pixels and as a fraction of the median query size (long side);
    warn when that fraction is outside :data:`THRESHOLD_RANGE` (thresholds are in pixels and
    must be scaled with the image size: hloc's 12 px are for ~1600 px Aachen queries, 48 px for
    4032 px InLoc queries)."""
    if not sizes:
        return
    size = float(np.median(sizes))
    frac = max_error / max(size, 1.0)
    logger.info("PnP: LO-RANSAC within %g px (%.2f%% of the median query size, %d px); a pose "
                "needs >= %d inliers%s.", max_error, 100 * frac, size, min_num_inliers, extra)
    lo, hi = THRESHOLD_RANGE
    if not lo <= frac <= hi:
        logger.warning("The PnP threshold %g px is %s for %d px queries (%.2f%% of the size; the "
                       "presets use %.1f-%.1f%%): scale ransac.max_error with the image size.",
                       max_error, "large" if frac > hi else "small", size, 100 * frac,
                       100 * lo, 100 * hi)


def side_files(results: Path) -> tuple[Path, Path]:
    """``(summary json, logs pickle)`` written beside the poses file ``results``."""
    return Path(f"{results}_summary.json"), Path(f"{results}_logs.pkl")


def previous_run_done(results: Path, conf: dict, inputs: dict, overwrite: bool, skip_same: bool = True) -> bool:
    """True when ``results`` exists from a run with the same conf and inputs and ``skip_same``
    (nothing to do); raises when it was made with another conf, unless ``overwrite``."""
    summary_path, _ = side_files(results)
    if not Path(results).exists():
        return False
    old = records.check_record(summary_path, {"conf": conf}, overwrite, subject=results,
                               keys=("conf",))
    if old is not None and skip_same and old.get("inputs") == inputs:
        logger.info("Localization already done in %s (same conf and inputs); skipping.", results)
        return True
    return False


def write_outputs(results: Path, poses: dict, logs: dict, conf: dict, inputs: dict, t0: float,
                  prepend_camera_name: bool = False, fallbacks: dict | None = None,
                  fallback_rule: str = "") -> Path:
    """Write the poses file, the per-query logs and the summary (each atomically); log the
    counts per status. ``logs`` maps each query to a dict with its ``status``; ``poses``
    holds the localized queries, ``fallbacks`` {query: {"pose": (qvec, t), "source": ...}}
    the failed ones that get a fallback pose line (``fallback_rule`` describes it)."""
    results = Path(results)
    summary_path, logs_path = side_files(results)
    fallbacks = fallbacks or {}
    counts = Counter(lg["status"] for lg in logs.values())
    n = len(logs)
    failed = {q: lg["status"] for q, lg in logs.items() if lg["status"] != "localized"}
    logger.info("Localized %d / %d queries (%.1f%%); failures: %s", counts["localized"], n,
                100.0 * counts["localized"] / max(n, 1),
                {k: v for k, v in counts.items() if k != "localized"} or "none")
    if fallbacks:
        items = sorted(fallbacks.items())
        named = ", ".join(f"{q} ({failed[q]} -> {fb['source']})" for q, fb in items[:20])
        more = f", ... ({len(items) - 20} more in {summary_path.name})" if len(items) > 20 else ""
        logger.warning("%d failed quer%s got a fallback pose (%s): %s%s", len(fallbacks),
                       "y" if len(fallbacks) == 1 else "ies", fallback_rule, named, more)
    missing = sorted(set(failed) - set(fallbacks))
    if missing:
        logger.warning("%d quer%s have no line in %s (%s), e.g. %s", len(missing),
                       "y" if len(missing) == 1 else "ies", results,
                       "fallback off" if not conf.get("fallback", False) else "no fallback pose",
                       missing[:3])
    write_poses(results, {**poses, **{q: fb["pose"] for q, fb in fallbacks.items()}},
                prepend_camera_name=prepend_camera_name)
    io.write_bytes(logs_path, pickle.dumps({"conf": conf, **inputs, "loc": logs}))
    summary = {"conf": records.jsonable(conf), "inputs": inputs, "num_queries": n,
               "num_localized": counts["localized"], "status_counts": {s: counts[s] for s in STATUSES},
               "failed": failed, "num_fallback": len(fallbacks),
               "fallback": {q: fb["source"] for q, fb in sorted(fallbacks.items())},
               "fallback_rule": fallback_rule if fallbacks else None,
               "num_without_pose": len(missing), "time_s": time.perf_counter() - t0}
    records.write_record(summary_path, summary)
    return results


def localizer_cli(parser, main, confs: dict, argv=None) -> Path:
    """Parse, merge ``--conf`` with trailing overrides, run ``main`` and print the count."""
    def resolve_conf(args: dict, overrides: dict) -> None:
        args["conf"] = merge(confs[args["conf"]], overrides)

    def report(out: Path, args: dict) -> None:
        s = json.loads(side_files(out)[0].read_text())
        extra = f", {s['num_fallback']} with a fallback pose" if s.get("num_fallback") else ""
        print(f"Localized {s['num_localized']} / {s['num_queries']} queries{extra} -> {out}")

    return run_cli(parser, main, resolve_conf, report, argv)
