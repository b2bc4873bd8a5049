"""Localize query images against a triangulated SfM model (2D-3D through the matches + PnP).

    python -m casp_hloc.localize_sfm --reference_sfm sfm_casp \\
        --queries queries_with_intrinsics.txt --retrieval pairs-query.txt \\
        --features feats.h5 --matches matches-loc.h5 --results poses.txt

For each query (hloc's ``name MODEL W H params...`` list): the matches to each retrieved
database image give query keypoint -> database keypoint -> 3D point (a query keypoint may
link to several 3D points; all are kept once). COLMAP's LO-RANSAC P3P + refinement then
estimates ``cam_from_world``. A pose is accepted only with at least ``min_num_inliers``
inliers (pycolmap "succeeds" with 3). Optionally, the retrieved images are split into
covisibility clusters and the cluster with the most inliers wins.

Fallback (``fallback``, on by default; ``--no_fallback`` / ``fallback=False`` turns it off): a
query that cannot be localized (any status but ``localized``) still gets a line, the pose of
the retrieved database image with the most matches to it (ties: the earlier in the retrieval
list; hloc uses the top-1 retrieved image); when none of its retrieved images is in the model,
the pose of the model image that observes the most 3D points. Such queries keep their failure
status, are never counted as localized, and are counted (``num_fallback``) and named
(``fallback``: query -> source image) in the log and the summary. Without the fallback a failed
query has no line (the benchmark servers then count it as not localized).

Thresholds: ``ransac.max_error`` is in pixels of the query image (hloc's 12 px for Aachen's
~1600 px queries; scale it with the image size, e.g. the mini dataset's 320 px uses 6 px); the
log states it as a fraction of the median query size.

Outputs: ``results`` (``name qw qx qy qz tx ty tz``, cam_from_world, one line per localized
query and per fallback), ``<results>_logs.pkl`` (per query: status, retrieved images, matches,
PnP output, fallback source) and ``<results>_summary.json`` (conf, counts per status, failure
reasons, fallbacks).

Pixel convention: query keypoints are read from the h5 in the hloc convention (pixel
centres at integers); :mod:`casp_hloc.colmap` applies COLMAP's +0.5 before PnP. Query
intrinsics are COLMAP's (as in hloc's query lists).
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import colmap
from .conf import merge, to_json
from .utils import h5, io
from .utils.parsers import parse_image_lists, parse_retrieval
from .utils.cli import run as run_cli_main
from .localize_common import (check_inputs_fit, estimate_pose, localizer_cli, log_pnp_threshold,
                              previous_run_done, write_outputs)
from .utils.pixels import hloc_to_colmap
from .utils.poses import rotmat_to_qvec

logger = logging.getLogger("casp_hloc")

confs = {
    "default": {
        "ransac": {"max_error": 12.0, "min_inlier_ratio": 0.1},  # px (hloc's ransac_thresh)
        "refinement": {"refine_focal_length": False, "refine_extra_params": False},
        "min_num_inliers": 10,            # accept a pose only with at least this many inliers
        "covisibility_clustering": False,
        "fallback": True,                 # failed queries get a fallback pose (module docs)
        "seed": 0,                        # RANSAC seed (None = non-deterministic)
    },
}
confs["aachen"] = merge(confs["default"], {})
confs["aachen_covis"] = merge(confs["default"], {"covisibility_clustering": True})
confs["inloc"] = merge(confs["default"], {"ransac": {"max_error": 48.0}})



def _clusters(model: colmap.SfMModel, image_ids: list[int]) -> list[list[int]]:
    """Connected components of ``image_ids`` under 'share a 3D point', largest first."""
    obs = {i: set(model.images[i].point3D_ids[model.images[i].point3D_ids >= 0].tolist())
           for i in image_ids}
    left = list(image_ids)
    clusters = []
    while left:
        stack, comp = [left.pop(0)], []
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in list(left):
                if obs[i] & obs[j]:
                    left.remove(j)
                    stack.append(j)
        clusters.append(sorted(comp))
    clusters.sort(key=len, reverse=True)
    return clusters


def correspondences_2d3d(model: colmap.SfMModel, qname: str, db_ids: list[int], matches_file,
                         ) -> tuple[np.ndarray, np.ndarray, int, list[list[int]], int]:
    """``(query keypoint indices (N,), 3D point ids (N,), matches with a 3D point, db
    positions, all matches)`` over ``db_ids``: unique (keypoint, point) pairs, and for each the
    positions in ``db_ids`` of the images whose matches gave it (hloc's
    ``keypoint_index_to_db``)."""
    by_pair: dict[tuple[int, int], list[int]] = {}
    num_matches = num_total = 0
    for pos, i in enumerate(db_ids):
        im = model.images[i]
        try:
            m, _ = h5.get_matches(matches_file, qname, im.name)
        except ValueError:
            logger.debug("No matches for (%s, %s)", qname, im.name)
            continue
        num_total += len(m)
        if not len(m):
            continue
        if m[:, 1].max() >= len(im.point3D_ids):
            raise ValueError(f"Matches ({qname}, {im.name}) index database keypoints beyond the "
                             f"{len(im.point3D_ids)} of the model: the model was not triangulated "
                             "from the features these matches refer to")
        pid = im.point3D_ids[m[:, 1]]
        ok = pid >= 0
        num_matches += int(ok.sum())
        for kp, p3d in zip(m[ok, 0].tolist(), pid[ok].tolist()):
            by_pair.setdefault((kp, p3d), []).append(pos)
    if not by_pair:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), num_matches, [], num_total
    keys = sorted(by_pair)
    pairs = np.array(keys, np.int64).reshape(-1, 2)
    return pairs[:, 0], pairs[:, 1], num_matches, [by_pair[k] for k in keys], num_total


def _pose_from(model, qname, qcam, kpq, db_ids, fm, conf):
    """The pose of one query from ``db_ids``; its log carries hloc's keys (``db`` model image
    ids, ``keypoints_query`` COLMAP pixels of the 2D-3D correspondences, ``points3D_ids``,
    ``num_matches`` with a 3D point, ``keypoint_index_to_db``) so that hloc's
    ``visualization.visualize_loc`` and analysis read it, plus ``db_names``."""
    idx, pids, num_matches, db_pos, num_total = correspondences_2d3d(model, qname, db_ids, fm)
    log = {"db": list(db_ids), "db_names": [model.images[i].name for i in db_ids],
           "num_matches": num_matches, "num_matches_2d2d": num_total, "keypoint_idx": idx,
           "keypoints_query": hloc_to_colmap(kpq[idx]), "points3D_ids": pids.tolist(),
           "points3D_xyz": None,
           "keypoint_index_to_db": (idx.tolist(), list(zip(pids.tolist(), db_pos))),
           "PnP_ret": None}
    status, log["PnP_ret"] = estimate_pose(kpq[idx], model.lookup_xyz(pids), qcam, num_total,
                                           conf)
    return status, log


FALLBACK_RULE = ("pose of the retrieved database image with the most matches (or, without a "
                 "retrieved image in the model, of the model image with the most 3D points)")


def fallback_pose(model: colmap.SfMModel, qname: str, db_ids: list[int], matches_file
                  ) -> dict | None:
    """The fallback of a failed query (module docstring): ``{"pose": (qvec wxyz, t),
    "source": "<db name> (<n> matches)", "db": name, "num_matches": n}`` or None for an empty
    model."""
    best = None
    for i in db_ids:
        im = model.images[i]
        if not im.registered:
            continue
        try:
            n = len(h5.get_matches(matches_file, qname, im.name)[0])
        except ValueError:
            n = 0
        if best is None or n > best[1]:
            best = (im, n)
    if best is not None:
        im, n = best
        source = f"{im.name} ({n} matches)"
    else:
        registered = [im for im in model.images.values() if im.registered]
        if not registered:
            return None
        im = max(registered, key=lambda m: (int((m.point3D_ids >= 0).sum()), m.name))
        n = 0
        source = f"{im.name} (no retrieved image in the model: the image with the most 3D points)"
    return {"pose": (rotmat_to_qvec(im.R), im.t.copy()), "source": source, "db": im.name,
            "num_matches": n}


def _with_arguments(conf: dict | None, ransac_thresh, covisibility_clustering, min_num_inliers,
                    fallback) -> dict:
    """``confs["default"]`` merged with ``conf``, then the keyword overrides that were given."""
    conf = merge(confs["default"], conf or {})
    if ransac_thresh is not None:
        conf["ransac"]["max_error"] = float(ransac_thresh)
    if covisibility_clustering is not None:
        conf["covisibility_clustering"] = bool(covisibility_clustering)
    if min_num_inliers is not None:
        conf["min_num_inliers"] = int(min_num_inliers)
    if fallback is not None:
        conf["fallback"] = bool(fallback)
    return conf


def _localize_query(model: colmap.SfMModel, qname: str, qcam: dict, db_ids: list[int], ff, fm,
                    conf: dict, features: Path) -> dict:
    """The log of one query (its ``status``, the PnP result, per-cluster results with
    covisibility clustering) from its retrieved model images ``db_ids``."""
    log: dict = {"db": list(db_ids), "db_names": [model.images[i].name for i in db_ids],
                 "PnP_ret": None, "covisibility_clustering": conf["covisibility_clustering"]}
    if not db_ids:
        status = "no_retrieval"
    elif not h5.has_keypoints(ff, qname):
        status = "no_matches"
        log["error"] = f"query has no keypoints in {features}"
    else:
        kpq = h5.read_keypoints(ff, qname)
        if conf["covisibility_clustering"]:
            best = None
            log["log_clusters"] = []  # hloc's keys: the clusters' logs, the best one's index
            for k, cluster in enumerate(_clusters(model, db_ids)):
                st, lg = _pose_from(model, qname, qcam, kpq, cluster, fm, conf)
                log["log_clusters"].append({"status": st, **lg})
                ninl = lg["PnP_ret"]["num_inliers"] if lg["PnP_ret"] else -1
                if best is None or ninl > best[2]:
                    best = (st, lg, ninl, k)
            status, lg, _, k = best
            log["best_cluster"] = k if lg["PnP_ret"] is not None else None
            log.update({key: v for key, v in lg.items() if key not in ("db", "db_names")})
        else:
            status, lg = _pose_from(model, qname, qcam, kpq, db_ids, fm, conf)
            log.update(lg)
    log["status"] = status
    return log


def _model_ids(retrieved: list[str], name_to_id: dict, missing_db: set) -> list[int]:
    """Model image ids of the retrieved names (the others are added to ``missing_db``)."""
    db_ids = []
    for n in retrieved:
        if n in name_to_id:
            db_ids.append(name_to_id[n])
        else:
            missing_db.add(n)
    return db_ids


def check_model_fits(model: colmap.SfMModel, db_ids: set[int], features_file, features: Path,
                     reference_sfm: str) -> None:
    """Refuse a model whose database images have another number of keypoints than in the
    features file: the matches index that file, so their indices would point at other 2D points
    (or beyond the model's)."""
    for i in sorted(db_ids):
        im = model.images[i]
        n = h5.num_keypoints(features_file, im.name)
        if n is not None and n != len(im.point3D_ids):
            raise ValueError(
                f"{reference_sfm} does not fit {features}: image {im.name} has {n} keypoints in "
                f"the features file but {len(im.point3D_ids)} in the model, so the features file "
                "changed after the model was made (match_pairs with extend_keypoints, or an "
                "overwrite that recomputed this image's keypoints). Triangulate the model again "
                "from this features file, or match the queries into the features file the model "
                "was made from without extend_keypoints (the default keeps mapping keypoints "
                "fixed).")


def hloc_config(config: dict | None) -> dict:
    """hloc's ``config`` of ``localize_sfm.main`` (``{"estimation": {"ransac": {...}},
    "refinement": {...}}``, pycolmap's option names) as an override of our conf; options that
    have no meaning here are refused by name."""
    if not config:
        return {}
    unknown = sorted(set(config) - {"estimation", "refinement"})
    estimation = dict(config.get("estimation") or {})
    unknown += [f"estimation.{k}" for k in sorted(set(estimation) - {"ransac"})]
    if unknown:
        raise ValueError(f"config: unsupported hloc option(s) {', '.join(unknown)} (supported: "
                         "estimation.ransac.{max_error, min_inlier_ratio}, refinement."
                         "{refine_focal_length, refine_extra_params})")
    out: dict = {}
    if "ransac" in estimation:
        out["ransac"] = dict(estimation["ransac"])
    if config.get("refinement"):
        out["refinement"] = dict(config["refinement"])
    return out


def main(reference_sfm, queries: Path | list, retrieval: Path, features: Path,
         matches: Path, results: Path, ransac_thresh: float | None = None,
         covisibility_clustering: bool | None = None, prepend_camera_name: bool = False,
         config: dict | None = None, conf: dict | None = None,
         min_num_inliers: int | None = None, fallback: bool | None = None,
         overwrite: bool = False) -> Path:
    """Localize every query of ``queries`` (a query list with intrinsics, a glob of several such
    lists as hloc takes them, or a list of ``(name, camera dict)``) against ``reference_sfm``
    (a model directory or a ``pycolmap.Reconstruction``, e.g. what ``triangulation.main``
    returned) and write the poses file ``results``; returns ``results``.
    The positional order and ``config`` (:func:`hloc_config`) are hloc's.

    ``conf`` overrides ``confs["default"]``; ``ransac_thresh`` (px),
    ``covisibility_clustering``, ``min_num_inliers`` and ``fallback`` override the conf when
    given. Queries that fail get a fallback pose line (unless ``fallback`` is off) and are
    listed in the summary/logs."""
    if config:
        conf = merge(merge(confs["default"], conf or {}), hloc_config(config))
    conf = _with_arguments(conf, ransac_thresh, covisibility_clustering, min_num_inliers, fallback)
    results = Path(results)
    in_memory = colmap.is_reconstruction(reference_sfm) and not isinstance(reference_sfm,
                                                                           os.PathLike)
    inputs = {"reference_sfm": "<pycolmap.Reconstruction in memory>" if in_memory
              else str(reference_sfm), "retrieval": str(retrieval),
              "features": str(features), "matches": str(matches)}
    io.require_paths(([] if in_memory else [(reference_sfm, "reference model")]) +
                     [(retrieval, "retrieval/pairs file"), (features, "features file"),
                      (matches, "matches file")])
    previous_run_done(results, conf, inputs, overwrite, skip_same=False)  # localizing again is cheap
    logger.info("Localization conf: %s", to_json(conf))
    t0 = time.perf_counter()
    query_list = parse_image_lists(queries) if isinstance(queries, (str, Path)) else list(queries)
    if not query_list:
        raise ValueError("No queries to localize")
    ret_dict = parse_retrieval(retrieval)
    model = colmap.read_model(reference_sfm)
    name_to_id = model.name_to_id()
    logger.info("Localizing %d queries against %s (%d images, %d points).", len(query_list),
                inputs["reference_sfm"], len(model.images), len(model.point3D_ids))
    log_pnp_threshold(conf["ransac"]["max_error"],
                      [max(int(c["width"]), int(c["height"])) for _, c in query_list],
                      conf["min_num_inliers"])

    poses, logs, fallbacks = {}, {}, {}
    missing_db: set = set()
    with h5.open_h5(features) as ff, h5.open_h5(matches) as fm:
        check_model_fits(model, {name_to_id[n] for q, _ in query_list
                                 for n in ret_dict.get(q, []) if n in name_to_id},
                         ff, features, inputs["reference_sfm"])
        check_inputs_fit({q: ret_dict.get(q, []) for q, _ in query_list}, ff, fm, features,
                         matches, retrieval)
        for qname, qcam in tqdm(query_list, desc="Localizing", unit="query"):
            db_ids = _model_ids(ret_dict.get(qname, []), name_to_id, missing_db)
            log = logs[qname] = _localize_query(model, qname, qcam, db_ids, ff, fm, conf, features)
            if log["status"] == "localized":
                poses[qname] = (log["PnP_ret"]["qvec"], log["PnP_ret"]["t"])
            elif conf["fallback"]:
                fb = fallback_pose(model, qname, db_ids, fm)
                if fb is not None:
                    fallbacks[qname] = fb
                    log["fallback"] = {k: v for k, v in fb.items() if k != "pose"}
    if missing_db:
        logger.warning("%d retrieved image(s) are not in the model, e.g. %s", len(missing_db),
                       sorted(missing_db)[:3])
    return write_outputs(results, poses, logs, conf, inputs, t0, prepend_camera_name,
                         fallbacks=fallbacks, fallback_rule=FALLBACK_RULE)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.localize_sfm",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--reference_sfm", type=Path, required=True, help="triangulated model")
    parser.add_argument("--queries", type=Path, required=True,
                        help="query list with intrinsics (name MODEL W H params...), or a quoted glob "
                             "of several, e.g. 'queries/*_time_queries_with_intrinsics.txt'")
    parser.add_argument("--retrieval", type=Path, required=True, help="query -> db pairs file")
    parser.add_argument("--features", type=Path, required=True, help="features h5 (query + db)")
    parser.add_argument("--matches", type=Path, required=True, help="query-db matches h5")
    parser.add_argument("--results", type=Path, required=True, help="poses file to write")
    parser.add_argument("--conf", default="default", choices=list(confs),
                        help="preset, default: %(default)s")
    parser.add_argument("--ransac_thresh", type=float, default=None,
                        help="RANSAC max error in px (overrides the conf)")
    parser.add_argument("--covisibility_clustering", action="store_true", default=None,
                        help="localize per covisibility cluster (overrides the conf)")
    parser.add_argument("--min_num_inliers", type=int, default=None,
                        help="minimum PnP inliers for a pose (overrides the conf)")
    parser.add_argument("--no_fallback", dest="fallback", action="store_const", const=False,
                        default=None, help="no pose line for queries that cannot be localized "
                                           "(default: a fallback pose, see the module docs)")
    parser.add_argument("--prepend_camera_name", action="store_true")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("overrides", nargs="*", default=[], help="conf overrides key.sub=value")
    return parser


def cli(argv=None) -> Path:
    return localizer_cli(build_parser(), main, confs, argv)


if __name__ == "__main__":
    run_cli_main(cli)
