"""Cambridge Landmarks with CasP: covisibility pairs, matching, triangulation, localization,
median pose errors.

    python -m casp_hloc.pipelines.cambridge       # embedded mini dataset, prints the errors
    python -m casp_hloc.pipelines.cambridge --dataset datasets/cambridge \\
        --outputs outputs/cambridge [--scenes ShopFacade KingsCollege] \\
        [--query_pairs 'pairs/cambridge/{scene}/pairs-query-netvlad10.txt']

hloc's ``pipelines/Cambridge`` recipe (the steps are :mod:`casp_hloc.pipelines.scene_loc`'s),
per scene of ``--scenes`` (default: every one of KingsCollege, OldHospital, ShopFacade,
StMarysChurch, GreatCourt the dataset holds), in ``<outputs>/<Scene>/``:

1. ``check_dataset``: the layout (:func:`casp_hloc.datasets.cambridge.check_layout`: images,
   ``empty_all``, ``model_train``, ``list_query.txt``) and the query pairs, before any work;
2. ``reference``: the query list with the intrinsics of ``empty_all`` and a copy of
   ``model_train``'s database poses, cameras rescaled from 1024 px to the image size;
3. ``retrieval`` (only without ``--query_pairs`` on a real dataset): CasP global descriptors,
   top ``num_loc`` (hloc's 10) training images per test image;
4. ``covisibility_pairs`` (``model_train``, top ``num_covis``, hloc's 20), 5. ``match_database``,
   6. ``triangulation``, 7. ``match_queries`` (database keypoints fixed), 8. ``localization``
   (no covisibility clustering) -> ``<outputs>/<Scene>/results.txt``
   (``seq2/frame00001.png qw qx qy qz tx ty tz``, hloc's format);
9. ``evaluate``: median translation / rotation errors over ``list_query.txt`` against
   ``empty_all`` (a missing query counts as failed) and the percentage within (1 cm, 1 deg) /
   (2 cm, 2 deg) / (3 cm, 3 deg) / (5 cm, 5 deg) / (25 cm, 2 deg) / (50 cm, 5 deg) /
   (5 m, 10 deg) -> ``<outputs>/eval.json``.

Wall times: ``<outputs>/timings.json``; resolved conf and inputs per scene:
``<outputs>/<Scene>/pipeline.json``. Keypoints are hloc-convention pixels (centres at integers).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Mapping

from ..conf import merge
from ..datasets import cambridge as cambridge_ds, mini_cambridge
from . import common, scene_loc
from .common import StepTimer, add_common_arguments, check_single_process, pipeline_cli
from ..utils.cli import run as run_cli_main

logger = logging.getLogger("casp_hloc")

DEFAULT_OUTPUTS = Path("outputs/cambridge")
README = "pipelines/cambridge/README.md"
BENCHMARK = scene_loc.Benchmark("Cambridge Landmarks", "cambridge", README,
                                cambridge_ds.check_layout)

confs: dict[str, dict] = {
    # the real dataset (1920x1080 frames): casp_aachen's matcher settings at 1024 px, hloc's
    # triangulation, PnP at hloc's 12 px, 20 covisible pairs, retrieval top 10 when needed
    "casp_cambridge": scene_loc.scene_conf("matches-casp_cambridge", num_covis=20),
}
# the embedded mini dataset (320x180 frames): one keypoint per lattice node, 6 px PnP, 4 pairs
confs["casp_cambridge_mini"] = merge(confs["casp_cambridge"],
                                     scene_loc.mini_overrides("matches-casp_cambridge_mini"))


def resolve_conf(conf: str | Mapping | None, mini: bool) -> tuple[str, dict]:
    """(preset name, resolved conf): a preset name, a conf dict (overrides of
    ``casp_cambridge``), or None (``casp_cambridge_mini`` on the embedded dataset, else
    ``casp_cambridge``)."""
    return common.resolve_conf(confs, conf, mini, "casp_cambridge_mini", "casp_cambridge",
                               "Cambridge")


def output_paths(outputs: Path, scene: str, conf: Mapping, query_pairs: Path | None
                 ) -> dict[str, Path]:
    """Every file written for ``scene`` (:func:`casp_hloc.pipelines.scene_loc.output_paths`)."""
    return scene_loc.output_paths(outputs, scene, conf, query_pairs)


def main(outputs: Path = DEFAULT_OUTPUTS, dataset: Path | None = None,
         scenes: list[str] | None = None, query_pairs: Path | None = None,
         num_covis: int | None = None, num_loc: int | None = None,
         conf: str | Mapping | None = None, weights: str | None = None, overwrite: bool = False,
         dataset_root: Path | None = None, variant: str = "default") -> dict[str, Path]:
    """Run the Cambridge Landmarks pipeline; returns ``{scene: results file}``.

    Args:
        outputs: output folder (created; one subfolder per scene).
        dataset: the Cambridge root (see :mod:`casp_hloc.datasets.cambridge`); None = the
            embedded mini dataset, generated on first use under ``dataset_root`` (``variant``).
        scenes: scene names (default: every scene the dataset holds).
        query_pairs: retrieval pairs ``query db`` (e.g. hloc's NetVLAD top-10 pairs): a file
            (one scene), a folder holding ``<Scene>_*.txt`` / ``<Scene>/pairs-query*.txt``, or a
            pattern with ``{scene}``. None: the mini dataset's own; on a real dataset they are
            computed with CasP global descriptors (step ``retrieval``).
        num_covis: covisible database images per image (default: the conf's, 20 / mini 4).
        num_loc: retrieved images per query of the retrieval step (default: the conf's, 10).
        conf: preset name of :data:`confs` or a conf dict (overrides of ``casp_cambridge``).
        weights: CasP weights (None = shipped default; a path, a name, or "random" for tests).
        overwrite: redo every step (outputs made with another conf are otherwise refused).
    """
    check_single_process(README)
    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    timer = StepTimer(scene_loc.root_paths(outputs)["timings"])
    dataset, manifest = common.resolve_dataset(
        dataset, lambda: mini_cambridge.main(dataset_root=dataset_root, variant=variant),
        mini_cambridge.GENERATOR_ID, "Cambridge", timer)
    name, conf = resolve_conf(conf, manifest is not None)
    return scene_loc.run(BENCHMARK, outputs, dataset, manifest, scenes, query_pairs, num_covis,
                         num_loc, name, conf, weights, overwrite, timer)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m casp_hloc.pipelines.cambridge", description=__doc__.split("\n")[0],
        epilog="key=value arguments (anywhere on the command line) override the conf, e.g. "
               "matcher.model.threshold=0.3 localization.ransac.max_error=12. Without --dataset "
               "the embedded mini dataset is used (generated on first use).")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="Cambridge root (<Scene>/seq*/, CambridgeLandmarks_Colmap_"
                             "Retriangulated_1024px/<Scene>/); default: the embedded mini dataset")
    parser.add_argument("--scenes", nargs="+", default=None, choices=cambridge_ds.SCENES,
                        help="scenes to run (default: every scene the dataset holds)")
    parser.add_argument("--query_pairs", type=Path, default=None,
                        help="retrieval pairs 'query db': a file (one scene), a folder with "
                             "<Scene>_*.txt or <Scene>/pairs-query*.txt, or a pattern with "
                             "{scene}; default: computed with CasP global descriptors")
    parser.add_argument("--num_covis", type=int, default=None,
                        help="covisible database pairs per image (default: the conf's, 20; "
                             "mini: 4)")
    parser.add_argument("--num_loc", type=int, default=None,
                        help="retrieved database images per query when the pairs are computed "
                             "(default: the conf's, 10)")
    add_common_arguments(parser, DEFAULT_OUTPUTS, confs, mini_cambridge.VARIANTS,
                         "casp_cambridge_mini", "casp_cambridge")
    return parser


def cli(argv=None) -> dict[str, Path]:
    return pipeline_cli(build_parser(), main, resolve_conf, mini_cambridge.is_mini, "cambridge",
                        argv, report=lambda results, args: scene_loc.print_summary(
                            results, Path(args["outputs"])))


if __name__ == "__main__":
    run_cli_main(cli)
