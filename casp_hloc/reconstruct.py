"""One command from a folder of images to a COLMAP model with CasP matches.

    python -m casp_hloc.reconstruct --image_dir DIR --outputs DIR [--pairs FILE] [--conf casp_sfm]
        [--camera_mode auto|single|per_folder|per_image] [--features F.h5 --matches M.h5]

Steps (each resumable, every output written atomically):

1. **Pairs** (``outputs/pairs-sfm.txt``) unless ``--pairs`` is given. Strategy
   (:func:`pairs_for_images`): with at most ``pairs.exhaustive_max_images`` images, all
   pairs. Beyond that, a retrieval-free *sequential + logarithmic* scheme in name order:
   each image is paired with its next ``pairs.window`` images and with the images
   2^k positions ahead (2^k > window), so about ``n * (window + log2 n)`` pairs instead
   of ``n^2 / 2``. It suits captures whose file names follow the capture order (videos,
   walks, turntables); for unordered collections set ``pairs.retrieval=K`` (each image's K
   most similar images by :mod:`casp_hloc.extract_global` descriptors, no download:
   ``pairs-retrieval.txt``) or give retrieval pairs via ``--pairs``.
2. **Matching** with ``casp_hloc.match_pairs`` (preset ``conf["matcher"]``) into
   ``outputs/`` — skipped when ``--features`` and ``--matches`` are given (e.g. ground
   truth, or files made elsewhere; pairs absent from them are skipped with a warning).
3. **Database** ``outputs/sfm/database.db``: COLMAP's image reader (``camera_mode``,
   ``camera_model``, ``camera_params``), keypoints (hloc convention; the +0.5 COLMAP shift
   is applied inside :mod:`casp_hloc.colmap`), matches, COLMAP RANSAC verification.
4. **Incremental mapping** (:func:`_map`): a first attempt with ``conf["mapper"]``; while
   the largest model registers fewer than ``retry_below`` (95 %) of the images, the relaxed
   ``retries`` follow (lower initialisation / registration thresholds, two-view tracks kept,
   another seed). Attempt k writes its models to ``outputs/sfm/models/attempt<k>/<i>`` and
   COLMAP's log to ``outputs/sfm/models/attempt<k>/colmap.log`` (always written, also
   without ``--verbose``); the largest model of all attempts (most registered images, then
   most points) is copied into ``outputs/sfm``; the others are reported. With the default
   ``num_threads=1`` the result depends only on the inputs, the conf and ``seed``: the same
   seed gives the same model run after run. When no model is built, the error (and
   ``summary.json``) gives COLMAP's reason per attempt and what to try.
5. **Summary**: registered images, 3D points, mean track length, mean reprojection
   error, unregistered images, timings, conf -> ``outputs/sfm/summary.json`` (also
   logged), a top-down picture of cameras and points ``outputs/sfm/reconstruction.png`` and
   a 3D view to open in a browser, ``outputs/sfm/model.html`` (:mod:`casp_hloc.viz_3d`).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from . import colmap, viz_3d
from .conf import merge, parse_overrides, to_json
from .sfm_pairs import pairs_for_images, retrieval_pairs
from .triangulation import import_features_and_matches, mark_running, move_model
from .utils import records, viz
from .utils.image import list_images
from .utils.parsers import check_pair_names, parse_image_list, parse_pairs, shown, write_pairs
from .utils.cli import add_image_dir, parse_args, run as run_cli_main

logger = logging.getLogger("casp_hloc")

confs = {
    "casp_sfm": {
        "matcher": "casp_sfm",  # preset name of casp_hloc.match_pairs, or a full match_pairs conf
        # pairs when none are given: all pairs up to exhaustive_max_images; beyond, the
        # sequential window + logarithmic links (name order = capture order), or with
        # "retrieval": k the top-k retrieval pairs of every image (casp_hloc.extract_global's
        # descriptors, no download; for unordered collections)
        "pairs": {"exhaustive_max_images": 50, "window": 10, "retrieval": None},
        "min_match_score": None,
        # COLMAP RANSAC (E / F / H) on the imported matches; max_error in pixels of the
        # original images (COLMAP's and hloc's 4 px, meant for ~1000-1600 px photos)
        "verification": {"max_error": 4.0, "max_num_trials": 20000, "min_inlier_ratio": 0.1,
                         "min_num_inliers": 15},
        "skip_geometric_verification": False,
        # COLMAP IncrementalPipelineOptions of the first mapping attempt (COLMAP's defaults;
        # any key can be overridden). COLMAP itself tries up to init_num_trials initial pairs
        # and relaxes init_min_num_inliers / init_min_tri_angle by half, twice, before it
        # gives up. min_model_size stays 10 even for small sets (COLMAP uses
        # min(10, 0.8 x images)): a lone smaller model is still kept, while a lower value lets
        # COLMAP stop at a small first model instead of growing it over the whole set.
        "mapper": {
            "min_model_size": 10, "min_num_matches": 15, "multiple_models": True,
            "max_num_models": 50, "init_num_trials": 200,
            "ba_refine_focal_length": True, "ba_refine_principal_point": False,
            "ba_refine_extra_params": True,
            "mapper": {"init_min_num_inliers": 100, "init_min_tri_angle": 16.0,
                       "init_max_error": 4.0, "abs_pose_min_num_inliers": 30,
                       "abs_pose_min_inlier_ratio": 0.25, "abs_pose_max_error": 12.0,
                       "filter_max_reproj_error": 4.0, "filter_min_tri_angle": 1.5},
            "triangulation": {"ignore_two_view_tracks": True, "min_angle": 1.5},
        },
        # Relaxed retries, run in order while the largest model so far registers fewer than
        # retry_below x the images: overrides of "mapper" and an offset added to the seed
        # (a different RANSAC / initial-pair draw). The largest model of all attempts is kept.
        # Two-view tracks are kept in the retries (an image pair has no others).
        "retries": [
            {"seed_offset": 1, "mapper": {
                "mapper": {"init_min_num_inliers": 50, "init_min_tri_angle": 8.0,
                           "abs_pose_min_num_inliers": 20, "abs_pose_min_inlier_ratio": 0.15},
                "triangulation": {"ignore_two_view_tracks": False}}},
            {"seed_offset": 2, "mapper": {
                "min_model_size": 3,
                "mapper": {"init_min_num_inliers": 30, "init_min_tri_angle": 4.0,
                           "abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.1},
                "triangulation": {"ignore_two_view_tracks": False}}},
        ],
        "retry_below": 0.95,
        # an image registered observing fewer 3D points of tracks over >= 3 images is taken
        # out of its model (and of the largest-model choice), e.g. a photo of another place
        # held by two-view tracks of wrong matches (0; real sacre_coeur photos: 24-287)
        "min_image_points": 10,
        # 1 thread: the same model for the same inputs and seed, run after run (tested); with
        # more threads COLMAP's parallel parts are free to schedule work differently, and
        # repeatability is not guaranteed
        "num_threads": 1,
        "seed": 0,
    },
}
# known intrinsics (e.g. calibrated cameras): keep them fixed during bundle adjustment
confs["casp_sfm_fixed_intrinsics"] = merge(confs["casp_sfm"], {"mapper": {
    "ba_refine_focal_length": False, "ba_refine_extra_params": False}})


class ReconstructionError(RuntimeError):
    """No model could be built (the reason is in the message and in summary.json)."""


# ----------------------------------------------------------------------------- picture
def draw_model(model: colmap.SfMModel, path: Path, size: int = 800) -> Path:
    """Top-down picture of ``model`` (:func:`casp_hloc.utils.viz.draw_model`) captioned with
    its statistics."""
    st = colmap.model_stats(model)
    text = (f"{st['num_reg_images']}/{st['num_images']} images, {st['num_points3D']} points, "
            f"track {st['mean_track_length']:.2f}, reproj {st['mean_reprojection_error']:.2f}px")
    return viz.draw_model(model, path, text, size)


# ----------------------------------------------------------------------------- mapping
def _map(database: Path, models_dir: Path, images: Path, conf: dict, num_images: int,
         verbose: bool) -> tuple[list[tuple[Path, dict]], list[dict]]:
    """Run the mapping attempts (``conf["mapper"]``, then each of ``conf["retries"]`` while the
    largest model so far registers fewer than ``retry_below`` x ``num_images``); attempt k
    writes into ``models_dir/attempt<k>/``. Returns every model of every attempt, largest
    first (most registered images, then most points), and one record per attempt."""
    if models_dir.exists():
        shutil.rmtree(models_dir)
    target = conf["retry_below"] * num_images
    runs = [({}, 0)] + [(r.get("mapper", {}), int(r.get("seed_offset", 0)))
                        for r in conf["retries"]]
    models: list[tuple[Path, dict]] = []
    attempts: list[dict] = []
    for k, (overrides, offset) in enumerate(runs, 1):
        if models and models[0][1]["num_reg_images"] >= target:
            break
        options = merge(conf["mapper"], overrides)
        seed = None if conf["seed"] is None else int(conf["seed"]) + offset
        out = models_dir / f"attempt{k}"
        if k > 1:
            best = models[0][1]["num_reg_images"] if models else 0
            logger.warning("The largest model after %d attempt(s) registers %d / %d images; "
                           "retrying with relaxed options %s (seed %s).", k - 1, best,
                           num_images, json.dumps(overrides), seed)
        found = colmap.incremental_mapping(database, out, image_dir=images, options=options,
                                           num_threads=conf["num_threads"], seed=seed,
                                           verbose=verbose, progress=True,
                                           min_image_points=int(conf["min_image_points"]))
        log = colmap.mapping_log_summary(out / "colmap.log")
        record = {"attempt": k, "seed": seed, "overrides": overrides,
                  "models": [[s["num_reg_images"], s["num_points3D"]] for _, s in found],
                  "log": str(out / "colmap.log"), "colmap": log}
        largest = found[0][1]["num_reg_images"] if found else 0
        if largest < target:
            record["reason"] = colmap.mapping_failure_reason(log, options)
        attempts.append(record)
        logger.info("Mapping attempt %d: %d model(s) %s (registered images, points)%s.", k,
                    len(found), record["models"],
                    f"; COLMAP: {record['reason']}" if "reason" in record else "")
        models += [(d, s) for d, s in found if s["num_reg_images"] >= 2]  # a model is >= 2 images
    models.sort(key=lambda x: (-x[1]["num_reg_images"], -x[1]["num_points3D"], str(x[0])))
    return models, attempts


def _failure_hints(db_stats: dict) -> str:
    """What to try when no model could be built."""
    hints = []
    if db_stats["num_verified_pairs"] == 0:
        hints.append("check the matches (no pair survived verification: wrong features/matches "
                     "files, or a too strict verification.min_num_inliers)")
    else:
        hints.append("more matches per pair (a lower matcher threshold, more keypoints)")
        hints.append("pairs with a wider baseline or more overlap")
        hints.append("known intrinsics (--camera_params, conf casp_sfm_fixed_intrinsics)")
        hints.append("looser initialisation, e.g. mapper.mapper.init_min_tri_angle=2 "
                     "mapper.mapper.abs_pose_min_num_inliers=10")
    return "Try: " + "; ".join(hints) + "."


# ----------------------------------------------------------------------------- steps
@dataclass
class _Job:
    """One reconstruction: what it works on and what it records in ``sfm/summary.json``."""
    conf: dict
    images: Path
    outputs: Path
    names: list[str]
    inputs: dict
    overwrite: bool
    verbose: bool
    model_dir: Path | None = None  # where the model goes (default: outputs/sfm)
    timings: dict = field(default_factory=dict)

    @property
    def sfm_dir(self) -> Path:
        return self.model_dir if self.model_dir is not None else self.outputs / "sfm"

    @property
    def summary_path(self) -> Path:
        return self.sfm_dir / "summary.json"

    @contextlib.contextmanager
    def timed(self, step: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[step] = time.perf_counter() - t0


def _image_names(images: Path, image_list, features: Path | None,
                 matches: Path | None) -> list[str]:
    """The images to reconstruct (checked to exist, at least 2) after checking the arguments;
    ``image_list``: a file of names, a list of names (hloc), or None (every image)."""
    if (features is None) != (matches is None):
        raise ValueError("Give both --features and --matches (precomputed), or neither")
    if image_list is None:
        names = list_images(images)
    elif isinstance(image_list, (list, tuple)):
        names = [str(n) for n in image_list]
    else:
        names = parse_image_list(image_list, with_intrinsics=False)
    for n in names:
        if not (images / n).is_file():
            raise FileNotFoundError(f"Image {shown(n)} does not exist in {images}")
    if len(names) < 2:
        raise ValueError(f"Reconstruction needs at least 2 images, found {len(names)} in {images}")
    check_pair_names(names)  # its pairs file could not hold them
    return names


def _already_done(job: _Job) -> bool:
    """True when ``sfm/`` holds a finished reconstruction of this conf and these inputs; raises
    when it holds one of another conf (unless ``overwrite``)."""
    old = records.check_record(job.summary_path, {"conf": job.conf, "inputs": job.inputs},
                               job.overwrite, subject=job.sfm_dir, keys=("conf", "inputs"))
    return old is not None and old.get("status") == "ok" and (job.sfm_dir / "images.bin").exists()


def _pairs(job: _Job, pairs: Path | None, precomputed: bool, listed: bool
           ) -> tuple[list, Path, bool]:
    """``(pairs, pairs file, skip pairs missing from the matches)``: the given pairs file (with
    an image list (``listed``): its pairs between listed images, written to ``pairs-sfm.txt``
    when that drops any), or pairs chosen by :func:`pairs_for_images` (``pairs-sfm.txt``)."""
    if pairs is not None:
        pair_list = parse_pairs(pairs)
        known = set(job.names)
        kept = [p for p in pair_list if p[0] in known and p[1] in known] if listed else pair_list
        if len(kept) == len(pair_list):
            return pair_list, Path(pairs), False
        logger.info("%d of the %d pairs of %s have an image outside the image list: skipped.",
                    len(pair_list) - len(kept), len(pair_list), pairs)
        return kept, write_pairs(job.outputs / "pairs-sfm.txt", kept), False
    conf = job.conf["pairs"]
    exhaustive = len(job.names) <= conf["exhaustive_max_images"]
    if not exhaustive and conf["retrieval"]:
        pair_list = retrieval_pairs(job.images, job.names, job.outputs, int(conf["retrieval"]),
                                    job.overwrite)
        how = f"top {int(conf['retrieval'])} retrieval pairs per image"
    else:
        pair_list = pairs_for_images(job.names, conf["exhaustive_max_images"], conf["window"])
        how = "exhaustive" if exhaustive else "sequential window + logarithmic links"
    pairs_path = write_pairs(job.outputs / "pairs-sfm.txt", pair_list)
    logger.info("%d pairs for %d images (%s).", len(pair_list), len(job.names), how)
    return pair_list, pairs_path, precomputed


def _match(job: _Job, pairs_path: Path, weights: str | None) -> tuple[Path, Path]:
    """CasP-match the pairs into ``outputs`` (:mod:`casp_hloc.match_pairs`)."""
    from . import match_pairs  # imported lazily: pulls in torch and the model
    matcher_conf = job.conf["matcher"]
    if isinstance(matcher_conf, str):
        if matcher_conf not in match_pairs.confs:
            raise ValueError(f"Unknown matcher preset {matcher_conf!r}; "
                             f"known: {sorted(match_pairs.confs)}")
        matcher_conf = match_pairs.confs[matcher_conf]
    return match_pairs.main(matcher_conf, pairs_path, job.images, export_dir=job.outputs,
                            overwrite=job.overwrite, weights=weights)


def _database(job: _Job, pair_list: list, pairs_path: Path, features: Path, matches: Path,
              skip_missing: bool) -> tuple[Path, dict, dict]:
    """``sfm/database.db`` with the images, keypoints and (verified) matches; returns
    ``(database, import stats, database stats)``."""
    conf, names, camera_params = job.conf, job.names, job.inputs["camera_params"]
    job.sfm_dir.mkdir(parents=True, exist_ok=True)
    database = job.sfm_dir / "database.db"
    name_to_id = colmap.import_images(database, job.images, names,
                                      camera_mode=job.inputs["camera_mode"],
                                      camera_model=job.inputs["camera_model"],
                                      camera_params=camera_params, verbose=job.verbose)
    skip_ver = conf["skip_geometric_verification"]
    cfg = ("calibrated" if camera_params else "uncalibrated") if skip_ver else None
    import_stats = import_features_and_matches(database, name_to_id, Path(features), Path(matches),
                                               pair_list, conf["min_match_score"], cfg,
                                               skip_missing_pairs=skip_missing)
    logger.info("Imported %d keypoints (%d / %d images with keypoints), %d matches over %d pairs "
                "(%d empty%s).", import_stats["num_keypoints"],
                import_stats["images_with_keypoints"], len(names), import_stats["matches"],
                import_stats["pairs"], import_stats["empty"],
                f", matches with score <= {conf['min_match_score']} dropped"
                if conf["min_match_score"] is not None else "")
    if not skip_ver:
        v = conf["verification"]
        colmap.verify_matches(database, pairs_path, max_error=v["max_error"],
                              max_num_trials=v["max_num_trials"],
                              min_inlier_ratio=v["min_inlier_ratio"],
                              min_num_inliers=v["min_num_inliers"], seed=conf["seed"],
                              verbose=job.verbose)
    db_stats = colmap.database_stats(database)
    return database, import_stats, db_stats


def _log_database(job: _Job, db_stats: dict) -> None:
    v = job.conf["verification"]
    logger.info("Database: %d images, %d keypoints; verification kept %d / %d matches (%.1f%%) "
                "and %d / %d pairs (the others had fewer than %d inliers within %g px).",
                db_stats["num_images"], db_stats["num_keypoints"], db_stats["num_inlier_matches"],
                db_stats["num_matches"],
                100.0 * db_stats["num_inlier_matches"] / max(db_stats["num_matches"], 1),
                db_stats["num_verified_pairs"], db_stats["num_matched_pairs"],
                v["min_num_inliers"], v["max_error"])


def _fail(job: _Job, summary: dict, db_stats: dict, attempts: list[dict]) -> None:
    """Record the failure in the summary and raise :class:`ReconstructionError`."""
    reasons = "; ".join(f"attempt {a['attempt']}: {a['reason']}" for a in attempts)
    summary.update({"status": "failed", "num_models": 0, "reason": (
        f"COLMAP built no model from {len(job.names)} images "
        f"({db_stats['num_verified_pairs']} verified pairs, "
        f"{db_stats['num_inlier_matches']} inlier matches). {reasons}. "
        f"{_failure_hints(db_stats)} COLMAP's log: "
        f"{attempts[-1]['log']}")})
    records.write_record(job.summary_path, summary)
    raise ReconstructionError(summary["reason"] + f" (see {job.summary_path})")


def _keep_largest(sfm_dir: Path, best_dir: Path) -> colmap.SfMModel:
    """Copy the model files of ``best_dir`` into ``sfm_dir`` (replacing an earlier model)."""
    tmp = sfm_dir / ".best.tmp"  # the new model complete here first, then moved over the old
    shutil.rmtree(tmp, ignore_errors=True)  # left by a killed run
    shutil.copytree(best_dir, tmp)
    move_model(tmp, sfm_dir)
    shutil.rmtree(tmp)
    return colmap.read_model(sfm_dir)


def _finish(job: _Job, summary: dict, models: list[tuple[Path, dict]]) -> None:
    """Keep the largest model, report the others, write the summary and the picture."""
    best_dir, best_stats = models[0]
    model = _keep_largest(job.sfm_dir, best_dir)
    registered = sorted(im.name for im in model.images.values() if im.registered)
    summary.update({
        **best_stats, "num_models": len(models), "best_model": str(best_dir),
        "other_models": [{"path": str(d), **s} for d, s in models[1:]],
        "registered": registered,
        "unregistered": sorted(set(job.names) - set(registered)),
        "left_out": {n: f"registered with {k} points of tracks over >= 3 images (< "
                        f"min_image_points {job.conf['min_image_points']}): taken out"
                     for n, k in sorted(best_stats.get("weak_images", {}).items())},
    })
    if summary["left_out"]:
        logger.warning("Left out of the model (registered without its structure): %s",
                       ", ".join(summary["left_out"]))
    if len(models) > 1:
        logger.warning("%d other model(s) were built and not kept: %s", len(models) - 1,
                       [(s["num_reg_images"], s["num_points3D"]) for _, s in models[1:]])
    draw_model(model, job.sfm_dir / "reconstruction.png")
    viz_3d.main(model, job.sfm_dir / "model.html", title=f"{job.sfm_dir}")
    records.write_record(job.summary_path, summary)
    logger.info("Reconstruction: %d / %d images registered, %d points, mean track length %.2f, "
                "mean reprojection error %.3f px -> %s", best_stats["num_reg_images"],
                len(job.names), best_stats["num_points3D"], best_stats["mean_track_length"],
                best_stats["mean_reprojection_error"], job.sfm_dir)


# ----------------------------------------------------------------------------- main
def main(image_dir: Path, outputs: Path, pairs: Path | None = None, conf: dict | None = None,
         camera_mode: str = "auto", camera_model: str = "SIMPLE_RADIAL",
         camera_params: str | None = None, image_list: Path | list[str] | None = None,
         features: Path | None = None, matches: Path | None = None, weights: str | None = None,
         overwrite: bool = False, verbose: bool = False,
         sfm_dir: Path | None = None) -> colmap.Reconstruction:
    """Images -> pairs -> CasP matches -> COLMAP model in ``sfm_dir`` (default
    ``outputs / "sfm"``), returned as a ``pycolmap.Reconstruction`` that also stands for that
    directory (:class:`casp_hloc.colmap.Reconstruction`). hloc's argument order is
    :func:`casp_hloc.reconstruction.main`.

    ``conf`` overrides ``confs["casp_sfm"]``. ``camera_mode``: one of ``CAMERA_MODES`` or hloc's
    ``pycolmap.CameraMode``. ``camera_params`` (e.g. "f,cx,cy,k", COLMAP convention) fixes the
    initial intrinsics of ``camera_model``. ``image_list``: a file or a list of names.
    ``features`` + ``matches`` (hloc h5, pixel centres at integers) skip matching. Raises
    :class:`ReconstructionError` (after writing ``summary.json``) when no model can be
    built."""
    conf = merge(confs["casp_sfm"], conf or {})
    images, outputs = Path(image_dir), Path(outputs)
    camera_mode = colmap.camera_mode_name(camera_mode)
    colmap.check_camera_params(camera_model, camera_params)  # before any matching
    names = _image_names(images, image_list, features, matches)
    outputs.mkdir(parents=True, exist_ok=True)
    inputs = {"images": str(images), "pairs": str(pairs) if pairs else None,
              "features": str(features) if features else None,
              "matches": str(matches) if matches else None, "camera_mode": camera_mode,
              "camera_model": camera_model, "camera_params": camera_params,
              "weights": weights, "num_images": len(names)}
    job = _Job(conf, images, outputs, names, inputs, overwrite, verbose,
               Path(sfm_dir) if sfm_dir is not None else None)
    if _already_done(job):
        logger.info("Reconstruction already done in %s; skipping.", job.sfm_dir)
        return colmap.Reconstruction(job.sfm_dir)
    logger.info("Reconstruct conf: %s", to_json(conf))
    colmap.check_version()
    job.sfm_dir.mkdir(parents=True, exist_ok=True)
    mark_running(job.summary_path, conf, inputs)  # a kill from here on is redone, not skipped
    with job.timed("pairs"):
        pair_list, pairs_path, skip_missing = _pairs(job, pairs, features is not None,
                                                     image_list is not None)
    with job.timed("matching"):
        if features is None:
            features, matches = _match(job, pairs_path, weights)
    with job.timed("database"):
        database, import_stats, db_stats = _database(job, pair_list, pairs_path, features,
                                                     matches, skip_missing)
    _log_database(job, db_stats)
    with job.timed("mapping"):  # the first attempt, then relaxed retries while the largest is small
        models, attempts = _map(database, job.sfm_dir / "models", images, conf, len(names), verbose)
    summary = {"status": "ok", "conf": records.jsonable(conf), "inputs": inputs,
               "features": str(features), "matches": str(matches), "pairs": str(pairs_path),
               "num_pairs": len(pair_list), "import": import_stats, "database": db_stats,
               "attempts": attempts, "timings": job.timings}
    if not models:
        _fail(job, summary, db_stats, attempts)
    _finish(job, summary, models)
    return colmap.Reconstruction(job.sfm_dir)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m casp_hloc.reconstruct",
                                     description=__doc__.split("\n")[0])
    add_image_dir(parser, "image directory")
    parser.add_argument("--outputs", type=Path, required=True, help="output directory")
    parser.add_argument("--pairs", type=Path, default=None,
                        help="pairs file, default: generated (see module docs)")
    parser.add_argument("--conf", default="casp_sfm", choices=list(confs),
                        help="preset, default: %(default)s")
    parser.add_argument("--camera_mode", default="auto", type=str.lower,
                        choices=colmap.CAMERA_MODES,
                        help="how images share cameras (hloc's SINGLE etc. too), "
                             "default: %(default)s")
    parser.add_argument("--camera_model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model, default: %(default)s")
    parser.add_argument("--camera_params", default=None,
                        help="initial intrinsics 'p1,p2,...' (COLMAP order/convention)")
    parser.add_argument("--image_list", type=Path, default=None,
                        help="only these images (one name per line), default: all")
    parser.add_argument("--features", type=Path, default=None, help="precomputed features h5")
    parser.add_argument("--matches", type=Path, default=None, help="precomputed matches h5")
    parser.add_argument("--weights", default=None, help="CasP weights (name or path)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's output")
    parser.add_argument("overrides", nargs="*", default=[],
                        help="conf overrides key.sub=value, "
                             "e.g. mapper.ba_refine_focal_length=False")
    return parser


def cli(argv=None) -> Path | None:
    args = vars(parse_args(build_parser(), argv))
    conf = merge(confs[args.pop("conf")], parse_overrides(args.pop("overrides")))
    try:
        out = main(conf=conf, **args).path
    except ReconstructionError as e:
        print(f"Reconstruction failed: {e}", file=sys.stderr)
        sys.exit(1)
    s = json.loads((out / "summary.json").read_text())
    print(f"Registered {s['num_reg_images']} / {s['inputs']['num_images']} images, "
          f"{s['num_points3D']} points, track length {s['mean_track_length']:.2f}, "
          f"reprojection error {s['mean_reprojection_error']:.3f} px -> {out}")
    return out


if __name__ == "__main__":
    run_cli_main(cli)
