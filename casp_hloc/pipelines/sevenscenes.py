"""7-Scenes with CasP: covisibility pairs, matching, triangulation, localization, median pose
errors.

    python -m casp_hloc.pipelines.sevenscenes     # embedded mini dataset, prints the errors
    python -m casp_hloc.pipelines.sevenscenes --dataset datasets/7scenes \\
        --outputs outputs/7scenes [--scenes chess fire]

hloc's ``pipelines/7Scenes`` recipe without ``--use_dense_depth`` (the sparse variant; the steps
are :mod:`casp_hloc.pipelines.scene_loc`'s), per scene of ``--scenes`` (default: every one of
chess, fire, heads, office, pumpkin, redkitchen, stairs the dataset holds), in
``<outputs>/<scene>/``:

1. ``check_dataset``: the layout (:func:`casp_hloc.datasets.sevenscenes.check_layout`: frames,
   ``7scenes_sfm_triangulated/<scene>/triangulated/`` + ``list_test.txt``, the DenseVLAD pairs
   ``7scenes_densevlad_retrieval_top_10/<scene>_top10.txt``) and the pairs, before any work;
2. ``reference``: the query list with the SfM model's intrinsics and the model without its
   test images (hloc's ``create_reference_sfm``, poses only: triangulation re-creates points);
3. ``retrieval`` only for a scene without pairs (no DenseVLAD file, no ``--query_pairs``);
4. ``covisibility_pairs`` (the SfM model without its test images, top ``num_covis``, hloc's
   30), 5. ``match_database``, 6. ``triangulation``, 7. ``match_queries`` (database keypoints
   fixed), 8. ``localization`` (no covisibility clustering) -> ``<outputs>/<scene>/results.txt``
   (``seq-03/frame-000000.color.png qw qx qy qz tx ty tz``, hloc's format);
9. ``evaluate``: median translation / rotation errors over ``list_test.txt`` against the SfM
   model's test poses (a missing query counts as failed) and the percentage within (1 cm,
   1 deg) ... (5 m, 10 deg) -> ``<outputs>/eval.json``.

Wall times: ``<outputs>/timings.json``; resolved conf and inputs per scene:
``<outputs>/<scene>/pipeline.json``. Keypoints are hloc-convention pixels (centres at integers).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Mapping

from ..conf import merge
from ..datasets import mini_sevenscenes, sevenscenes as sevenscenes_ds
from . import common, scene_loc
from .common import StepTimer, add_common_arguments, check_single_process, pipeline_cli
from ..utils.cli import run as run_cli_main

logger = logging.getLogger("casp_hloc")

DEFAULT_OUTPUTS = Path("outputs/7scenes")
README = "pipelines/7scenes/README.md"
BENCHMARK = scene_loc.Benchmark("7-Scenes", "7scenes", README, sevenscenes_ds.check_layout)

confs: dict[str, dict] = {
    # the real dataset (640x480 frames, never resized): casp_aachen's matcher settings, hloc's
    # triangulation, PnP at hloc's 12 px, 30 covisible pairs (hloc's 7-Scenes default)
    "casp_7scenes": scene_loc.scene_conf("matches-casp_7scenes", num_covis=30),
}
# the embedded mini dataset (320x240 frames): one keypoint per lattice node, 6 px PnP, 4 pairs
confs["casp_7scenes_mini"] = merge(confs["casp_7scenes"],
                                   scene_loc.mini_overrides("matches-casp_7scenes_mini"))


def resolve_conf(conf: str | Mapping | None, mini: bool) -> tuple[str, dict]:
    """(preset name, resolved conf): a preset name, a conf dict (overrides of
    ``casp_7scenes``), or None (``casp_7scenes_mini`` on the embedded dataset, else
    ``casp_7scenes``)."""
    return common.resolve_conf(confs, conf, mini, "casp_7scenes_mini", "casp_7scenes",
                               "7-Scenes")


def output_paths(outputs: Path, scene: str, conf: Mapping, query_pairs: Path | None
                 ) -> dict[str, Path]:
    """Every file written for ``scene`` (:func:`casp_hloc.pipelines.scene_loc.output_paths`)."""
    return scene_loc.output_paths(outputs, scene, conf, query_pairs)


def main(outputs: Path = DEFAULT_OUTPUTS, dataset: Path | None = None,
         scenes: list[str] | None = None, query_pairs: Path | None = None,
         num_covis: int | None = None, num_loc: int | None = None,
         conf: str | Mapping | None = None, weights: str | None = None, overwrite: bool = False,
         dataset_root: Path | None = None, variant: str = "default") -> dict[str, Path]:
    """Run the 7-Scenes pipeline; returns ``{scene: results file}``.

    Args:
        outputs: output folder (created; one subfolder per scene).
        dataset: the 7-Scenes root (see :mod:`casp_hloc.datasets.sevenscenes`); None = the
            embedded mini dataset, generated on first use under ``dataset_root`` (``variant``).
        scenes: scene names (default: every scene the dataset holds).
        query_pairs: retrieval pairs replacing the DenseVLAD ones: a file (one scene), a folder
            holding ``<scene>_*.txt`` / ``<scene>/pairs-query*.txt``, or a pattern with
            ``{scene}``. None: ``7scenes_densevlad_retrieval_top_10/<scene>_top10.txt``
            (computed with CasP global descriptors for a scene without it).
        num_covis: covisible database images per image (default: the conf's, 30 / mini 4).
        num_loc: retrieved images per query of the retrieval step (default: the conf's, 10).
        conf: preset name of :data:`confs` or a conf dict (overrides of ``casp_7scenes``).
        weights: CasP weights (None = shipped default; a path, a name, or "random" for tests).
        overwrite: redo every step (outputs made with another conf are otherwise refused).
    """
    check_single_process(README)
    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    timer = StepTimer(scene_loc.root_paths(outputs)["timings"])
    dataset, manifest = common.resolve_dataset(
        dataset, lambda: mini_sevenscenes.main(dataset_root=dataset_root, variant=variant),
        mini_sevenscenes.GENERATOR_ID, "7-Scenes", timer)
    name, conf = resolve_conf(conf, manifest is not None)
    return scene_loc.run(BENCHMARK, outputs, dataset, manifest, scenes, query_pairs, num_covis,
                         num_loc, name, conf, weights, overwrite, timer)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m casp_hloc.pipelines.sevenscenes", description=__doc__.split("\n")[0],
        epilog="key=value arguments (anywhere on the command line) override the conf, e.g. "
               "matcher.model.threshold=0.3 localization.ransac.max_error=12. Without --dataset "
               "the embedded mini dataset is used (generated on first use). hloc's "
               "--use_dense_depth is not implemented.")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="7-Scenes root (<scene>/seq-XX/, 7scenes_sfm_triangulated/, "
                             "7scenes_densevlad_retrieval_top_10/); default: the embedded mini "
                             "dataset")
    parser.add_argument("--scenes", nargs="+", default=None, choices=sevenscenes_ds.SCENES,
                        help="scenes to run (default: every scene the dataset holds)")
    parser.add_argument("--query_pairs", type=Path, default=None,
                        help="retrieval pairs replacing the DenseVLAD ones: a file (one scene), "
                             "a folder with <scene>_*.txt, or a pattern with {scene}")
    parser.add_argument("--num_covis", type=int, default=None,
                        help="covisible database pairs per image (default: the conf's, 30; "
                             "mini: 4)")
    parser.add_argument("--num_loc", type=int, default=None,
                        help="retrieved database images per query when pairs are computed "
                             "(default: the conf's, 10)")
    add_common_arguments(parser, DEFAULT_OUTPUTS, confs, mini_sevenscenes.VARIANTS,
                         "casp_7scenes_mini", "casp_7scenes")
    return parser


def cli(argv=None) -> dict[str, Path]:
    return pipeline_cli(build_parser(), main, resolve_conf, mini_sevenscenes.is_mini, "7scenes",
                        argv, report=lambda results, args: scene_loc.print_summary(
                            results, Path(args["outputs"])))


if __name__ == "__main__":
    run_cli_main(cli)
