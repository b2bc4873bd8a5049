"""Triangulate our features/matches with the known poses of a reference COLMAP model.

    python -m casp_hloc.triangulation --sfm_dir out/sfm_casp --reference_model sfm_sift \\
        --pairs pairs-db-covis20.txt --features feats.h5 --matches matches.h5

Steps: a database mirroring the reference model's ids; keypoints from the features h5
(hloc convention, pixel centres at integers; the +0.5 COLMAP shift is applied inside
:mod:`casp_hloc.colmap`); matches of every pair; verification (default: the known-pose
epipolar filter, threshold ``max_epipolar_error`` px of the original images, converted to
the normalised plane per camera with its focal length; or COLMAP RANSAC; or none); then
COLMAP's ``triangulate_points`` with the reference poses (and intrinsics) fixed. The model
is written into ``sfm_dir`` together with ``triangulation.json`` (conf, inputs, stats) and a
3D view to open in a browser, ``sfm_dir/model.html`` (:mod:`casp_hloc.viz_3d`).
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from . import colmap, viz_3d
from .conf import merge, parse_overrides, to_json
from .utils import h5, io, keypoint_sets, records
from .utils.parsers import parse_pairs, write_pairs
from .utils.cli import parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")

confs = {
    # hloc's default: keep matches consistent with the known poses (symmetric epipolar distance)
    "default": {
        "verification": "known_poses",   # known_poses | ransac | none
        "max_epipolar_error": 4.0,       # px, known-pose filter threshold
        "min_match_score": None,         # drop matches with score <= this
        "ransac": {"max_error": 4.0, "max_num_trials": 20000, "min_inlier_ratio": 0.1,
                   "min_num_inliers": 15},  # verification == "ransac"
        # COLMAP IncrementalPipelineOptions used by triangulate_points (COLMAP's defaults)
        "mapper": {
            "triangulation": {"min_angle": 1.5, "ignore_two_view_tracks": True,
                              "create_max_angle_error": 2.0, "merge_max_reproj_error": 4.0,
                              "complete_max_reproj_error": 4.0},
            "mapper": {"filter_max_reproj_error": 4.0, "filter_min_tri_angle": 1.5},
        },
        "refine_intrinsics": False,
        "num_threads": -1,
        "seed": 0,
    },
}
confs["ransac"] = merge(confs["default"], {"verification": "ransac"})
confs["no_verification"] = merge(confs["default"], {"verification": "none"})
confs["strict"] = merge(confs["default"], {"max_epipolar_error": 2.0})

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
VERIFICATIONS = ("known_poses", "ransac", "none")


# ----------------------------------------------------------------------------- import helpers
def iter_keypoints(features: Path, names: list[str], allow_missing: bool = True
                   ) -> Iterator[tuple[str, np.ndarray]]:
    """Yield (name, keypoints (K,2) hloc convention) for ``names``; images absent from the
    features file yield (0,2) (with a warning listing them) unless ``allow_missing=False``."""
    missing = []
    with h5.open_h5(features) as fh:
        for name in names:
            if h5.has_keypoints(fh, name):
                yield name, h5.read_keypoints(fh, name)
            else:
                missing.append(name)
                if not allow_missing:
                    raise KeyError(f"No keypoints for image '{name}' in {features}")
                yield name, np.zeros((0, 2), np.float32)
    if missing:
        logger.warning("%d image(s) have no keypoints in %s (imported without), e.g. %s",
                       len(missing), features, missing[:3])


def iter_matches(matches: Path, pairs: list[tuple[str, str]], num_keypoints: dict[str, int],
                 min_match_score: float | None = None, skip_missing: bool = False
                 ) -> Iterator[tuple[str, str, np.ndarray]]:
    """Yield (name0, name1, (M,2) int64) for every pair, validating the indices against
    ``num_keypoints``. A pair absent from ``matches`` raises (or is skipped with a count
    when ``skip_missing``)."""
    n_missing = 0
    with h5.open_h5(matches) as fh:
        for n0, n1 in pairs:
            for n in (n0, n1):
                if n not in num_keypoints:
                    raise ValueError(f"Pair ({n0}, {n1}): image '{n}' is not among the images "
                                     f"being imported (wrong pairs file or model?)")
            try:
                m, scores = h5.get_matches(fh, n0, n1)
            except ValueError:
                if skip_missing:
                    n_missing += 1
                    continue
                raise ValueError(f"Pair ({n0}, {n1}) of the pairs file is missing from the matches "
                                 f"file {matches}") from None
            if min_match_score is not None:
                m = m[scores > min_match_score]
            if len(m) and (m[:, 0].max() >= num_keypoints[n0]
                           or m[:, 1].max() >= num_keypoints[n1]):
                raise ValueError(f"Pair ({n0}, {n1}) in {matches}: match indices exceed the "
                                 f"keypoint counts ({num_keypoints[n0]}, {num_keypoints[n1]}); "
                                 "were the matches made with another features file?")
            yield n0, n1, m
    if n_missing:
        logger.warning("%d pair(s) are not in %s and were skipped", n_missing, matches)


def import_features_and_matches(database: Path, name_to_id: dict[str, int], features: Path,
                                matches: Path, pairs: list[tuple[str, str]],
                                min_match_score: float | None = None,
                                geometry_config: str | None = None,
                                skip_missing_pairs: bool = False) -> dict:
    """Keypoints of every database image and the matches of ``pairs`` into ``database``."""
    names = sorted(name_to_id, key=name_to_id.get)
    counts: dict[str, int] = {}
    recorded = keypoint_sets.recorded_keypoint_sets(matches)  # what the matches index (files of ours)

    def counted():
        for name, kp in iter_keypoints(features, names):
            keypoint_sets.check_indexed_keypoints(recorded, name, kp, matches, features)
            counts[name] = len(kp)
            yield name, kp

    colmap.import_keypoints(database, name_to_id, counted())
    stats = colmap.import_matches(
        database, name_to_id,
        iter_matches(matches, pairs, counts, min_match_score, skip_missing_pairs),
        geometry_config=geometry_config)
    stats["images_with_keypoints"] = sum(1 for v in counts.values() if v > 0)
    stats["num_keypoints"] = int(sum(counts.values()))
    return stats


def move_model(src: Path, dst: Path) -> None:
    """Move the complete model of ``src`` into ``dst``: each file made durable, then atomically
    replaced; files of an older model in ``dst`` that the new one lacks (``rigs.bin``...) are
    removed only after. The caller marks the run record unfinished first (:func:`mark_running`),
    so that a kill in between is redone, never taken for a finished model."""
    dst.mkdir(parents=True, exist_ok=True)
    for f in MODEL_FILES:
        if (src / f).exists():
            io.publish(src / f, dst / f)
        elif (dst / f).exists():
            (dst / f).unlink()


def mark_running(record: Path, conf: dict, inputs: dict) -> None:
    """Replace ``record`` by one of this conf and inputs with ``status: running``: until the
    run writes its final record, a rerun redoes it (and another conf is still refused)."""
    records.write_record(record, {"status": "running", "conf": records.jsonable(conf),
                                  "inputs": inputs})


def _check_resume(record: Path, conf: dict, inputs: dict, overwrite: bool) -> dict | None:
    old = records.check_record(record, {"conf": conf, "inputs": inputs}, overwrite,
                               subject=record.parent, keys=("conf", "inputs"))
    if old is not None and old.get("status") != "running" and \
            all((record.parent / f).exists() for f in MODEL_FILES[:3]):
        return old
    return None


def _with_arguments(conf: dict | None, max_epipolar_error, min_match_score) -> dict:
    """``confs["default"]`` merged with ``conf``, then the keyword overrides that were given."""
    conf = merge(confs["default"], conf or {})
    if max_epipolar_error is not None:
        conf["max_epipolar_error"] = float(max_epipolar_error)
    if min_match_score is not None:
        conf["min_match_score"] = float(min_match_score)
    if conf["verification"] not in VERIFICATIONS:
        raise ValueError(f"verification must be one of {VERIFICATIONS}, "
                         f"got {conf['verification']!r}")
    return conf


def _database(sfm_dir: Path, reference_model: Path, pairs: Path, pair_list: list, features: Path,
              matches: Path, conf: dict) -> tuple[Path, dict]:
    """``sfm_dir/database.db`` with the reference images, keypoints and matches of the pairs;
    returns ``(database, import stats)``."""
    database = sfm_dir / "database.db"
    name_to_id = colmap.create_database_from_model(reference_model, database)
    unknown = sorted({n for p in pair_list for n in p if n not in name_to_id})
    if unknown:
        raise ValueError(f"{len(unknown)} image(s) of the pairs file {pairs} are not in the "
                         f"reference model {reference_model}, e.g. {unknown[:3]}")
    geometry_config = "calibrated" if conf["verification"] == "none" else None
    import_stats = import_features_and_matches(database, name_to_id, features, matches, pair_list,
                                               conf["min_match_score"], geometry_config)
    logger.info("Imported %d keypoints (%d images), %d matches over %d pairs (%d empty).",
                import_stats["num_keypoints"], import_stats["images_with_keypoints"],
                import_stats["matches"], import_stats["pairs"], import_stats["empty"])
    return database, import_stats


def _verify(sfm_dir: Path, database: Path, reference_model: Path, pair_list: list, conf: dict,
            verbose: bool) -> dict:
    """Geometric verification of the imported matches (``conf["verification"]``); its stats."""
    if conf["verification"] == "known_poses":
        return colmap.verify_with_known_poses(database, reference_model,
                                              conf["max_epipolar_error"], pairs=pair_list)
    if conf["verification"] == "ransac":
        pairs_file = write_pairs(sfm_dir / "pairs-verification.txt", pair_list)
        r = conf["ransac"]
        verify_stats = colmap.verify_matches(database, pairs_file, max_error=r["max_error"],
                                             max_num_trials=r["max_num_trials"],
                                             min_inlier_ratio=r["min_inlier_ratio"],
                                             min_num_inliers=r["min_num_inliers"],
                                             seed=conf["seed"], verbose=verbose)
        logger.info("RANSAC verification (%g px) kept %d / %d matches (%.1f%%) and %d / %d pairs "
                    "(the others had fewer than %d inliers).", r["max_error"],
                    verify_stats["num_inlier_matches"], verify_stats["num_matches"],
                    100.0 * verify_stats["num_inlier_matches"]
                    / max(verify_stats["num_matches"], 1),
                    verify_stats["num_verified_pairs"], verify_stats["num_matched_pairs"],
                    r["min_num_inliers"])
        return verify_stats
    logger.info("No verification: every imported match is triangulated.")
    return {}


def _triangulate(sfm_dir: Path, reference_model: Path, database: Path, image_dir: Path | None,
                 conf: dict, verbose: bool) -> dict:
    """Triangulate with the fixed reference poses into a temporary folder, move the model into
    ``sfm_dir``; returns its stats."""
    tmp = sfm_dir / ".triangulation.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    colmap.triangulate_points(reference_model, database, tmp, image_dir=image_dir,
                              options=conf["mapper"], refine_intrinsics=conf["refine_intrinsics"],
                              num_threads=conf["num_threads"], seed=conf["seed"], verbose=verbose)
    move_model(tmp, sfm_dir)
    shutil.rmtree(tmp, ignore_errors=True)
    return colmap.model_stats(sfm_dir)


def _log_stats(sfm_dir: Path, stats: dict) -> None:
    if stats["num_points3D"] == 0:
        logger.warning("Triangulation produced 0 points (no verified matches?) in %s", sfm_dir)
    logger.info("Triangulated %d points, %d observations, mean track length %.2f, "
                "mean reprojection error %.3f px.", stats["num_points3D"],
                stats["num_observations"], stats["mean_track_length"],
                stats["mean_reprojection_error"])


# ----------------------------------------------------------------------------- main
def main(sfm_dir: Path, reference_model: Path, image_dir: Path | None, pairs: Path,
         features: Path, matches: Path, conf: dict | None = None,
         max_epipolar_error: float | None = None, min_match_score: float | None = None,
         overwrite: bool = False, verbose: bool = False,
         skip_geometric_verification: bool = False, estimate_two_view_geometries: bool = False,
         mapper_options: dict | None = None) -> colmap.Reconstruction:
    """Triangulate ``features``/``matches`` of ``pairs`` with the fixed poses of
    ``reference_model``; write the model into ``sfm_dir`` and return it as a
    ``pycolmap.Reconstruction`` (as hloc's; it also stands for ``sfm_dir``, see
    :class:`casp_hloc.colmap.Reconstruction`). The positional order is hloc's; ``image_dir``
    (None allowed) only gives point colours.

    ``conf`` overrides ``confs["default"]`` (strict keys); ``max_epipolar_error`` (px) and
    ``min_match_score`` override the conf when given; hloc's keywords too:
    ``skip_geometric_verification`` (verification "none"), ``estimate_two_view_geometries``
    (COLMAP RANSAC instead of the known-pose filter), ``mapper_options`` (merged into
    ``conf["mapper"]``, COLMAP's IncrementalPipelineOptions). Keypoints are hloc-convention
    pixels. A finished ``sfm_dir`` with the same conf and inputs is returned as is; one made
    with another conf raises unless ``overwrite``."""
    conf = _with_arguments(conf, max_epipolar_error, min_match_score)
    if skip_geometric_verification and estimate_two_view_geometries:
        raise ValueError("skip_geometric_verification and estimate_two_view_geometries "
                         "exclude each other")
    if skip_geometric_verification:
        conf["verification"] = "none"
    elif estimate_two_view_geometries:
        conf["verification"] = "ransac"
    if mapper_options:
        conf["mapper"] = merge(conf["mapper"], mapper_options)
    sfm_dir, reference_model = Path(sfm_dir), Path(reference_model)
    io.require_paths(((reference_model, "reference model"), (pairs, "pairs file"),
                     (features, "features file"), (matches, "matches file")))
    inputs = {"reference_model": str(reference_model), "pairs": str(pairs),
              "features": str(features), "matches": str(matches)}
    record = sfm_dir / "triangulation.json"
    if _check_resume(record, conf, inputs, overwrite) is not None:
        logger.info("Triangulation already done in %s (same conf); skipping.", sfm_dir)
        if not (sfm_dir / "model.html").exists():
            viz_3d.main(sfm_dir, sfm_dir / "model.html")
        return colmap.Reconstruction(sfm_dir)
    logger.info("Triangulation conf: %s", to_json(conf))
    colmap.check_version()
    sfm_dir.mkdir(parents=True, exist_ok=True)
    mark_running(record, conf, inputs)
    t0 = time.perf_counter()
    pair_list = parse_pairs(pairs, allow_empty=True)
    database, import_stats = _database(sfm_dir, reference_model, pairs, pair_list, features,
                                       matches, conf)
    verify_stats = _verify(sfm_dir, database, reference_model, pair_list, conf, verbose)
    stats = _triangulate(sfm_dir, reference_model, database, image_dir, conf, verbose)
    stats.update({"import": import_stats, "verification": verify_stats,
                  "time_s": time.perf_counter() - t0})
    _log_stats(sfm_dir, stats)
    records.write_record(record, {"conf": records.jsonable(conf), "inputs": inputs, "stats": stats})
    viz_3d.main(sfm_dir, sfm_dir / "model.html")
    return colmap.Reconstruction(sfm_dir)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.triangulation",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--sfm_dir", type=Path, required=True, help="output model directory")
    parser.add_argument("--reference_model", "--reference_sfm_model", type=Path, required=True,
                        dest="reference_model",
                        help="COLMAP model with the known poses and intrinsics "
                             "(--reference_sfm_model: hloc's name)")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file to triangulate")
    parser.add_argument("--features", type=Path, required=True, help="features h5")
    parser.add_argument("--matches", type=Path, required=True, help="matches h5")
    parser.add_argument("--image_dir", type=Path, default=None,
                        help="images (only for point colours), default: %(default)s")
    parser.add_argument("--conf", default="default", choices=list(confs),
                        help="preset, default: %(default)s")
    parser.add_argument("--max_epipolar_error", type=float, default=None,
                        help="known-pose filter threshold in px (overrides the conf)")
    parser.add_argument("--min_match_score", type=float, default=None,
                        help="drop matches scoring <= this (overrides the conf)")
    parser.add_argument("--skip_geometric_verification", action="store_true",
                        help="no verification of the matches (hloc's flag)")
    parser.add_argument("--estimate_two_view_geometries", action="store_true",
                        help="COLMAP RANSAC instead of the known-pose filter (hloc's flag)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's output")
    parser.add_argument("overrides", nargs="*", default=[],
                        help="conf overrides key.sub=value, e.g. mapper.triangulation.min_angle=2")
    return parser


def cli(argv=None) -> Path:
    args = vars(parse_args(build_parser(), argv))
    conf = merge(confs[args.pop("conf")], parse_overrides(args.pop("overrides")))
    out = main(conf=conf, **args).path
    stats = json.loads((out / "triangulation.json").read_text())["stats"]
    print(f"Triangulated {stats['num_points3D']} points, track length "
          f"{stats['mean_track_length']:.2f}, reprojection error "
          f"{stats['mean_reprojection_error']:.3f} px -> {out}")
    return out


if __name__ == "__main__":
    run_cli_main(cli)
