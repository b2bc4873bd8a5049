"""Aachen Day-Night v1.1 (and v1.0) with CasP: covisibility pairs, matching, triangulation, localization.

    python -m casp_hloc.pipelines.aachen          # embedded mini dataset, prints recall
    python -m casp_hloc.pipelines.aachen --dataset datasets/aachen_v1.1 \\
        --outputs outputs/aachen_v1.1 --query_pairs pairs/aachen_v1.1/pairs-query-netvlad50.txt

Aachen v1.0 (the original Aachen Day-Night, an NVM reference model) runs the same steps with
``version="1.0"``: ``python -m casp_hloc.pipelines.aachen_v1_0``.

Steps (each resumes: it is skipped, or only finishes the missing part, when its output exists
with the same conf; another conf refuses unless --overwrite):

1. ``check_dataset``: the layout (:func:`casp_hloc.datasets.aachen.check_layout`) and every image
   named by the query lists and the query pairs file, before any matching;
   (v1.0 then ``convert_nvm``: ``3D-models/aachen_cvpr2018_db.nvm`` with
   ``database_intrinsics.txt`` when present -> the COLMAP model ``sfm_sift/``, checked by
   reprojecting the NVM's own observations, :mod:`casp_hloc.colmap_from_nvm`; it is the
   reference model of the next steps);
2. ``covisibility_pairs``: top-``num_covis`` covisible database pairs of the reference model
   ``3D-models/aachen_v_1_1`` -> ``pairs-db-covis<num_covis>.txt``; a reference model without 3D
   points (poses only, e.g. from a rig or another tool) gets pairs from the poses instead
   (:mod:`casp_hloc.pairs_from_poses`: the ``num_covis`` nearest cameras whose viewing
   directions differ by at most ``pairs_max_angle`` degrees), which the dataset check
   announces;
3. ``match_database``: :mod:`casp_hloc.match_pairs` over those pairs (mapping mode, keypoints
   merged per image) -> ``feats_<output>.h5``, ``<output>_pairs-db-covis<n>.h5``;
4. ``triangulation``: :mod:`casp_hloc.triangulation` with the reference poses -> ``sfm_casp/``;
5. ``match_queries``: :mod:`casp_hloc.match_pairs` over the retrieval pairs with the database
   keypoints fixed (``features_ref``) and the query keypoints kept raw (no cap)
   -> ``feats_<output>_query.h5``, ``<output>_<query pairs stem>.h5``;
6. ``localization``: :mod:`casp_hloc.localize_sfm` for the day + night query lists -> the
   submission file ``Aachen-v1.1_casp_hloc_<...>.txt`` (``basename qw qx qy qz tx ty tz``,
   cam_from_world, as visuallocalization.net wants), one line per query: a query that
   cannot be localized gets localize_sfm's fallback pose (counted and named in the log and
   the summary; ``localization.fallback=False`` turns it off). An empty query list (e.g. a
   day-only custom dataset) is skipped, with a warning;
7. ``view``: the triangulated model, its cameras and the localized queries as one HTML page
   to open in a browser -> ``localized.html`` (:mod:`casp_hloc.viz_3d`);
8. ``evaluate`` (only when ground truth is available, i.e. on the embedded mini dataset):
   recall at (0.25 m, 2 deg) / (0.5 m, 5 deg) / (5 m, 10 deg) for each condition that has
   queries (day, night) -> ``eval.json``.

Wall times of every step go to ``<outputs>/timings.json``; the resolved conf and inputs to
``<outputs>/pipeline.json``. Keypoints in every file are hloc-convention pixels (centres at
integers); see :mod:`casp_hloc.utils.pixels`.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Mapping

from .. import (colmap_from_nvm, localize_sfm, match_pairs, pairs_from_covisibility, pairs_from_poses,
               triangulation, viz_3d)
from ..conf import merge
from ..datasets import aachen as aachen_ds, mini_aachen
from ..utils.parsers import parse_image_list, parse_pairs, shown, write_pairs
from . import common
from .common import (StepTimer, add_common_arguments, check_run_record, check_single_process, finish,
                     pipeline_cli)
from ..utils.cli import run as run_cli_main

logger = logging.getLogger("casp_hloc")

DEFAULT_OUTPUTS = Path("outputs/aachen")
DEFAULT_OUTPUTS_V1_0 = Path("outputs/aachen_v1.0")

confs: dict[str, dict] = {
    # the real dataset: match_pairs' casp_aachen preset (1024 px, 2x2-node cells, 8192 kps per
    # database image), hloc's triangulation defaults, PnP with hloc's 12 px threshold
    "casp_aachen": {
        "matcher": match_pairs.confs["casp_aachen"],
        "triangulation": triangulation.confs["default"],
        "localization": localize_sfm.confs["aachen"],
        "num_covis": 20,
        # reference models without 3D points: database pairs from the poses (pairs_from_poses),
        # the num_covis nearest cameras whose viewing directions differ by at most this (deg)
        "pairs_max_angle": 45.0,
    },
}
# the embedded mini dataset (320x240 images): one keypoint per lattice node, thresholds scaled
# to the small images, fewer covisible pairs (12 database images)
confs["casp_aachen_mini"] = merge(confs["casp_aachen"], {
    "matcher": {"output": "matches-casp_aachen_mini", "model": {"resize_max": 640},
                "merge": {"cell_size": 1, "max_error": 1.0}, "max_kps": None},
    "localization": {"ransac": {"max_error": 6.0}},
    "num_covis": 4,
})


def resolve_conf(conf: str | Mapping | None, mini: bool) -> tuple[str, dict]:
    """(preset name, resolved conf): a preset name, a full conf dict, or None (the mini preset
    on the embedded dataset, ``casp_aachen`` otherwise)."""
    return common.resolve_conf(confs, conf, mini, "casp_aachen_mini", "casp_aachen", "Aachen")


def output_paths(outputs: Path, conf: Mapping, num_covis: int, query_pairs: Path,
                 version: str = "1.1") -> dict[str, Path]:
    """Every file the pipeline writes, from the resolved conf (stable across runs)."""
    outputs = Path(outputs)
    out = conf["matcher"]["output"]
    loc_tag = Path(query_pairs).stem.replace("pairs-query-", "")
    tag = out.replace("matches-", "")
    sfm_pairs = outputs / f"pairs-db-covis{num_covis}.txt"
    return {
        "sfm_pairs": sfm_pairs,
        "features": outputs / f"feats_{out}.h5",
        "sfm_matches": outputs / f"{out}_{sfm_pairs.stem}.h5",
        "sfm": outputs / "sfm_casp",
        "query_features": outputs / f"feats_{out}_query.h5",
        "loc_matches": outputs / f"{out}_{Path(query_pairs).stem}.h5",
        "reference": outputs / "sfm_sift",  # v1.0: the NVM model converted
        "results": outputs / f"Aachen-v{version}_casp_hloc_{tag}_{loc_tag}.txt",
        "view": outputs / "localized.html",
        "eval": outputs / "eval.json",
        "timings": outputs / "timings.json",
        "record": outputs / "pipeline.json",
    }


def _resolve_dataset(dataset, dataset_root, variant, version: str, timer: StepTimer
                     ) -> tuple[Path, dict | None]:
    if variant not in mini_aachen.variants(version):
        raise ValueError(f"The mini dataset variant {variant!r} is not an Aachen v{version} one; "
                         f"choose from {mini_aachen.variants(version)}")
    dataset, manifest = common.resolve_dataset(
        dataset, lambda: mini_aachen.main(dataset_root=dataset_root, variant=variant),
        mini_aachen.GENERATOR_ID, "Aachen", timer)
    made_for = (manifest or {}).get("params", {}).get("version", "1.1")
    if manifest is not None and made_for != version:
        raise ValueError(f"{dataset} is a mini Aachen v{made_for} dataset, not a v{version} one")
    return dataset, manifest


def _convert_nvm(layout: dict, paths: dict, overwrite: bool, timer: StepTimer) -> None:
    """v1.0: the NVM reference model as a COLMAP model (``sfm_sift/``), which becomes
    ``layout["model"]`` (skipped when an earlier run converted it)."""
    reference = paths["reference"]
    if (reference / colmap_from_nvm.CONVERSION_RECORD).is_file() and not overwrite:
        timer.skip("convert_nvm")
    else:
        with timer.step("convert_nvm"):
            colmap_from_nvm.main(layout["nvm"], layout["intrinsics"], output=reference,
                                 image_dir=layout["images"])
    layout["model"] = reference


def _check_inputs(dataset: Path, query_pairs: Path, outputs: Path, version: str = "1.1"
                  ) -> tuple[dict, list, Path]:
    """Layout, the day + night query lists, and the query pairs restricted to listed queries
    (hloc's netvlad50 file names 1,040 query images, the lists 1,015: the extra ones would only
    cost matching time, or stop the run if their images are absent)."""
    layout = aachen_ds.check_layout(dataset, version)
    if not Path(query_pairs).is_file():
        raise FileNotFoundError(f"Query pairs file does not exist: {query_pairs}")
    queries = []
    for group in ("day", "night"):
        listed_group = parse_image_list(layout["queries"][group], allow_empty=True)
        if not listed_group:
            logger.warning("The %s query list %s is empty: no %s queries are localized or "
                           "evaluated.", group, layout["queries"][group], group)
        queries += listed_group
    logger.info("Queries: %s.", ", ".join(f"{n} {g}" for g, n in layout["num_queries"].items()))
    if layout["num_points3D"] == 0:
        logger.warning("The reference model %s has no 3D points (poses only): the database pairs "
                       "are chosen from the camera poses (casp_hloc.pairs_from_poses) instead of "
                       "covisibility.", layout["model"] or layout["nvm"])
    listed = {n for n, _ in queries}
    pairs = parse_pairs(query_pairs)
    kept = [p for p in pairs if p[0] in listed]
    if not kept:
        raise ValueError(f"No pair of {query_pairs} starts with a query of the day/night lists "
                         f"(expected lines 'query/... db/...')")
    if len(kept) < len(pairs):
        extra = sorted({p[0] for p in pairs} - listed)
        logger.warning("%s: %d pairs of %d queries that are not in the query lists are skipped, e.g. %s",
                       query_pairs, len(pairs) - len(kept), len(extra), ", ".join(extra[:3]))
        query_pairs = write_pairs(outputs / f"{Path(query_pairs).stem}_listed.txt", kept)
    names = sorted({n for p in kept for n in p})
    missing = [n for n in names if not (layout["images"] / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} image(s) named in {query_pairs} are missing in "
                                f"{layout['images']}, e.g. " + ", ".join(shown(n) for n in missing[:5]))
    return layout, queries, Path(query_pairs)


def main(outputs: Path = DEFAULT_OUTPUTS, dataset: Path | None = None, num_covis: int | None = None,
         query_pairs: Path | None = None, conf: str | Mapping | None = None,
         weights: str | None = None, overwrite: bool = False, dataset_root: Path | None = None,
         variant: str | None = None, version: str = "1.1") -> Path:
    """Run the Aachen v1.1 (or v1.0) pipeline and return the submission (poses) file.

    Args:
        outputs: output folder (created).
        dataset: Aachen v1.1 root (see :mod:`casp_hloc.datasets.aachen`); None = the embedded
            mini dataset, generated on first use under ``dataset_root`` (``variant``).
        num_covis: covisible database images per image (default: the conf's, 20 / mini 4).
        query_pairs: retrieval pairs ``query db`` (e.g. hloc's pairs-query-netvlad50.txt);
            required for a real dataset, the mini dataset ships its own.
        conf: preset name of :data:`confs` or a conf dict (overrides of ``casp_aachen``);
            None = ``casp_aachen_mini`` on the mini dataset, ``casp_aachen`` otherwise.
        weights: CasP weights (None = shipped default; a path, a name, or "random" for tests).
        overwrite: redo every step (outputs made with another conf are otherwise refused).
        variant: the mini dataset's variant (None: ``default`` for v1.1, ``v1_0`` for v1.0).
        version: ``"1.1"`` or ``"1.0"`` (the v1.0 layout, its NVM model converted first).
    """
    if version not in aachen_ds.VERSIONS:
        raise ValueError(f"Unknown Aachen version {version!r}; choose from {aachen_ds.VERSIONS}")
    variant = variant or ("default" if version == "1.1" else "v1_0")
    check_single_process("pipelines/aachen/README.md")
    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    timer = StepTimer(outputs / "timings.json")
    dataset, manifest = _resolve_dataset(dataset, dataset_root, variant, version, timer)
    name, conf = resolve_conf(conf, manifest is not None)
    num_covis = int(conf["num_covis"] if num_covis is None else num_covis)
    if num_covis < 1:
        raise ValueError(f"num_covis must be >= 1, got {num_covis}")
    conf["num_covis"] = num_covis
    if query_pairs is None:
        if manifest is None:
            raise ValueError("--query_pairs is required for a real Aachen dataset: pass a "
                             "retrieval pairs file such as hloc's "
                             "pairs/aachen_v1.1/pairs-query-netvlad50.txt")
        query_pairs = dataset / manifest["query_pairs"]
    query_pairs = Path(query_pairs)
    paths = output_paths(outputs, conf, num_covis, query_pairs, version)

    with timer.step("check_dataset"):
        layout, queries, loc_pairs = _check_inputs(dataset, query_pairs, outputs, version)
    record = {"conf": conf, "preset": name, "dataset": str(dataset),
              "query_pairs": str(query_pairs), "weights": weights}
    # v1.1 records keep their earlier keys, so runs made before v1.0 existed still resume
    check_run_record(paths["record"], record if version == "1.1" else {**record, "version": version},
                     overwrite)
    logger.info("Aachen v%s pipeline (conf %s) on %s -> %s", version, name, dataset, outputs)
    if version == "1.0":
        _convert_nvm(layout, paths, overwrite, timer)

    if paths["sfm_pairs"].exists() and not overwrite:
        timer.skip("covisibility_pairs")
    else:
        with timer.step("covisibility_pairs"):
            if layout["num_points3D"] > 0:
                pairs_from_covisibility.main(model=layout["model"], output=paths["sfm_pairs"],
                                             num_matched=num_covis)
            if layout["num_points3D"] == 0 or not parse_pairs(paths["sfm_pairs"],
                                                              allow_empty=True):
                if layout["num_points3D"] > 0:
                    logger.warning("Covisibility gave no pairs (no two images share a 3D point "
                                   "of %s); choosing pairs from the camera poses.",
                                   layout["model"])
                pairs_from_poses.main(model=layout["model"], output=paths["sfm_pairs"],
                                      num_matched=num_covis, max_angle=conf["pairs_max_angle"])
    with timer.step("match_database"):
        match_pairs.main(conf=conf["matcher"], pairs=paths["sfm_pairs"], image_dir=layout["images"],
                         features=paths["features"], matches=paths["sfm_matches"],
                         overwrite=overwrite, weights=weights)
    with timer.step("triangulation"):
        triangulation.main(sfm_dir=paths["sfm"], reference_model=layout["model"],
                           image_dir=layout["images"], pairs=paths["sfm_pairs"],
                           features=paths["features"], matches=paths["sfm_matches"],
                           conf=conf["triangulation"], overwrite=overwrite)
    with timer.step("match_queries"):
        match_pairs.main(conf=conf["matcher"], pairs=loc_pairs, image_dir=layout["images"],
                         features=paths["query_features"], matches=paths["loc_matches"],
                         features_ref=paths["features"], max_kps=0, overwrite=overwrite,
                         weights=weights)
    with timer.step("localization"):
        localize_sfm.main(reference_sfm=paths["sfm"], queries=queries, retrieval=loc_pairs,
                          features=paths["query_features"], matches=paths["loc_matches"],
                          results=paths["results"], conf=conf["localization"],
                          overwrite=overwrite)
    with timer.step("view"):
        viz_3d.main(paths["sfm"], paths["view"], poses=paths["results"])
    return finish(timer, paths["results"], f"Aachen Day-Night v{version}", "aachen", dataset,
                  manifest, paths["eval"])


def build_parser(version: str = "1.1") -> argparse.ArgumentParser:
    """The CLI of ``python -m casp_hloc.pipelines.aachen`` (v1.1) or ``.aachen_v1_0``."""
    v10 = version == "1.0"
    parser = argparse.ArgumentParser(
        prog="python -m casp_hloc.pipelines." + ("aachen_v1_0" if v10 else "aachen"),
        description=f"Aachen Day-Night v{version} with CasP: covisibility pairs, matching, "
                    "triangulation, localization.",
        epilog="key=value arguments (anywhere on the command line) override the conf, e.g. matcher.model.threshold=0.3 "
               "matcher.batch_size=8 localization.ransac.max_error=12. Without --dataset the "
               "embedded mini dataset is used (generated on first use) and recall is printed.")
    parser.add_argument("--dataset", type=Path, default=None,
                        help=("Aachen v1.0 root (images/images_upright/, 3D-models/"
                              "aachen_cvpr2018_db.nvm [+ database_intrinsics.txt], queries/)" if v10
                              else "Aachen v1.1 root (images_upright/, 3D-models/aachen_v_1_1/, "
                                   "queries/)") + "; default: the embedded mini dataset")
    parser.add_argument("--num_covis", type=int, default=None,
                        help="covisible database pairs per image "
                             "(default: the conf's, 20; mini: 4)")
    parser.add_argument("--query_pairs", type=Path, default=None,
                        help="retrieval pairs 'query db', e.g. hloc's pairs-query-netvlad50.txt "
                             "(required with --dataset)")
    add_common_arguments(parser, DEFAULT_OUTPUTS_V1_0 if v10 else DEFAULT_OUTPUTS, confs,
                         mini_aachen.variants(version), "casp_aachen_mini", "casp_aachen",
                         default_variant="v1_0" if v10 else "default")
    return parser


def cli(argv=None, version: str = "1.1") -> Path:
    def run(**kw) -> Path:
        return main(**kw, version=version)

    return pipeline_cli(build_parser(version), run, resolve_conf, mini_aachen.is_mini, "aachen", argv)


if __name__ == "__main__":
    run_cli_main(cli)
