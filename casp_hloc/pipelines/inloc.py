"""InLoc with CasP: dense matching of queries against cutouts, then PnP from the cutouts' scans.

    python -m casp_hloc.pipelines.inloc           # embedded mini dataset, prints recall
    python -m casp_hloc.pipelines.inloc --dataset datasets/inloc --outputs outputs/inloc \\
        --pairs pairs/inloc/pairs-query-netvlad40.txt

Steps (each resumes; another conf refuses unless --overwrite):

1. ``check_dataset``: the layout (:func:`casp_hloc.datasets.inloc.check_layout`) and every query,
   cutout, ``.mat`` scan and alignment file the pairs need, before any matching;
2. ``match``: :mod:`casp_hloc.match_pairs` (``casp_inloc`` preset: keypoints of queries and
   cutouts both new, full-length ``matches0``) -> ``feats_<output>.h5``, ``<output>_<pairs>.h5``;
3. ``localization``: :mod:`casp_hloc.localize_inloc` (database keypoints lifted with
   ``XYZcut`` and ``P_after_GICP``, PnP with InLoc's query intrinsics) -> the submission file
   ``InLoc_casp_hloc_<...>.txt`` (``IMG_0731.JPG qw qx qy qz tx ty tz``);
4. ``evaluate`` (embedded mini dataset only): recall at (0.25 / 0.5 / 1 m, 10 deg) per floor
   (DUC1, DUC2) -> ``eval.json``.

Wall times per step: ``<outputs>/timings.json``; resolved conf and inputs:
``<outputs>/pipeline.json``. Keypoints are hloc-convention pixels (centres at integers).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Mapping

from .. import localize_inloc, match_pairs
from ..conf import merge
from ..datasets import inloc as inloc_ds, mini_inloc
from ..utils.parsers import parse_pairs
from . import common
from .common import (StepTimer, add_common_arguments, check_run_record, check_single_process, finish,
                     pipeline_cli)
from ..utils.cli import run as run_cli_main

logger = logging.getLogger("casp_hloc")

DEFAULT_OUTPUTS = Path("outputs/inloc")

confs: dict[str, dict] = {
    # the real dataset: match_pairs' casp_inloc preset (1024 px, both sides new, no cap) and
    # hloc's InLoc localization (48 px RANSAC at 4032x3024, skip cutouts with < 20 matches)
    "casp_inloc": {
        "matcher": match_pairs.confs["casp_inloc"],
        "localization": localize_inloc.confs["default"],
    },
}
# the embedded mini dataset (400x300 queries, 320x240 cutouts): thresholds scaled to the images
confs["casp_inloc_mini"] = merge(confs["casp_inloc"], {
    "matcher": {"output": "matches-casp_inloc_mini", "model": {"resize_max": 640}},
    "localization": localize_inloc.confs["small_images"],
})


def resolve_conf(conf: str | Mapping | None, mini: bool) -> tuple[str, dict]:
    """(preset name, resolved conf) from a preset name, a conf dict (overrides of
    ``casp_inloc``) or None (``casp_inloc_mini`` on the embedded dataset, else ``casp_inloc``)."""
    return common.resolve_conf(confs, conf, mini, "casp_inloc_mini", "casp_inloc", "InLoc")


def output_paths(outputs: Path, conf: Mapping, pairs: Path) -> dict[str, Path]:
    """Every file the pipeline writes, from the resolved conf."""
    outputs = Path(outputs)
    out = conf["matcher"]["output"]
    tag = out.replace("matches-", "")
    pairs_tag = Path(pairs).stem.replace("pairs-query-", "")
    return {
        "features": outputs / f"feats_{out}.h5",
        "matches": outputs / f"{out}_{Path(pairs).stem}.h5",
        "results": outputs / f"InLoc_casp_hloc_{tag}_{pairs_tag}.txt",
        "eval": outputs / "eval.json",
        "timings": outputs / "timings.json",
        "record": outputs / "pipeline.json",
    }


def main(outputs: Path = DEFAULT_OUTPUTS, dataset: Path | None = None, pairs: Path | None = None,
         conf: str | Mapping | None = None, weights: str | None = None,
         skip_matches: int | None = None, overwrite: bool = False,
         dataset_root: Path | None = None, variant: str = "default") -> Path:
    """Run the InLoc pipeline and return the submission (poses) file.

    Args:
        outputs: output folder (created).
        dataset: InLoc root (see :mod:`casp_hloc.datasets.inloc`); None = the embedded mini
            dataset, generated on first use under ``dataset_root`` (``variant``).
        pairs: ``query cutout`` pairs (e.g. hloc's pairs/inloc/pairs-query-netvlad40.txt);
            required for a real dataset, the mini dataset ships its own.
        conf: preset name of :data:`confs` or a conf dict (overrides of ``casp_inloc``);
            None = ``casp_inloc_mini`` on the mini dataset, ``casp_inloc`` otherwise.
        weights: CasP weights (None = shipped default; a path, a name, or "random" for tests).
        skip_matches: ignore cutouts with fewer matches (default: the conf's, 20).
        overwrite: redo every step.
    """
    check_single_process("pipelines/inloc/README.md")
    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    timer = StepTimer(outputs / "timings.json")
    dataset, manifest = common.resolve_dataset(
        dataset, lambda: mini_inloc.main(dataset_root=dataset_root, variant=variant),
        mini_inloc.GENERATOR_ID, "InLoc", timer)
    name, conf = resolve_conf(conf, manifest is not None)
    if skip_matches is not None:
        conf["localization"]["skip_matches"] = int(skip_matches)
    if pairs is None:
        if manifest is None:
            raise ValueError("--pairs is required for a real InLoc dataset: pass a pairs file such "
                             "as hloc's pairs/inloc/pairs-query-netvlad40.txt")
        pairs = dataset / manifest["pairs"]
    pairs = Path(pairs)
    paths = output_paths(outputs, conf, pairs)

    with timer.step("check_dataset"):
        inloc_ds.check_layout(dataset)  # folders first (clear message for a wrong --dataset)
        if not pairs.is_file():
            raise FileNotFoundError(f"Pairs file does not exist: {pairs}")
        inloc_ds.check_layout(dataset, parse_pairs(pairs))
    check_run_record(paths["record"], {"conf": conf, "preset": name, "dataset": str(dataset),
                                       "pairs": str(pairs), "weights": weights}, overwrite)
    logger.info("InLoc pipeline (conf %s) on %s -> %s", name, dataset, outputs)
    with timer.step("match"):
        match_pairs.main(conf=conf["matcher"], pairs=pairs, image_dir=dataset,
                         features=paths["features"], matches=paths["matches"],
                         overwrite=overwrite, weights=weights)
    with timer.step("localization"):
        localize_inloc.main(dataset_dir=dataset, retrieval=pairs, features=paths["features"],
                            matches=paths["matches"], results=paths["results"],
                            conf=conf["localization"], overwrite=overwrite)
    return finish(timer, paths["results"], "InLoc", "inloc", dataset, manifest, paths["eval"])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m casp_hloc.pipelines.inloc", description=__doc__.split("\n")[0],
        epilog="key=value arguments (anywhere on the command line) override the conf, e.g. matcher.model.resize_max=1280 "
               "localization.ransac.max_error=48. Without --dataset the embedded mini dataset is "
               "used (generated on first use) and recall is printed.")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="InLoc root (query/iphone7/, database/cutouts/, "
                             "database/alignments/); default: the embedded mini dataset")
    parser.add_argument("--pairs", type=Path, default=None,
                        help="pairs 'query cutout', e.g. hloc's pairs-query-netvlad40.txt "
                             "(required with --dataset)")
    parser.add_argument("--skip_matches", type=int, default=None,
                        help="ignore cutouts with fewer matches (default: the conf's, 20)")
    add_common_arguments(parser, DEFAULT_OUTPUTS, confs, mini_inloc.VARIANTS, "casp_inloc_mini", "casp_inloc")
    return parser


def cli(argv=None) -> Path:
    return pipeline_cli(build_parser(), main, resolve_conf, mini_inloc.is_mini, "inloc", argv)


if __name__ == "__main__":
    run_cli_main(cli)
