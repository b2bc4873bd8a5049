"""Aachen Day-Night v1.0 (the original Aachen Day-Night, hloc's ``pipelines/Aachen``) with CasP.

    python -m casp_hloc.pipelines.aachen_v1_0          # embedded mini dataset, prints recall
    python -m casp_hloc.pipelines.aachen_v1_0 --dataset datasets/aachen \\
        --outputs outputs/aachen_v1.0 --query_pairs pairs/aachen/pairs-query-netvlad50.txt

The steps of :mod:`casp_hloc.pipelines.aachen` with ``version="1.0"``: the reference model is
the VisualSfM file ``3D-models/aachen_cvpr2018_db.nvm`` (with ``database_intrinsics.txt`` when
present), converted to the COLMAP model ``<outputs>/sfm_sift`` first
(:mod:`casp_hloc.colmap_from_nvm`, checked by reprojecting the NVM's own observations); the
submission file is ``Aachen-v1.0_casp_hloc_<...>.txt`` (``basename qw qx qy qz tx ty tz``,
cam_from_world). The layout is :mod:`casp_hloc.datasets.aachen` (v1.0).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..utils.cli import run as run_cli_main
from . import aachen

DEFAULT_OUTPUTS = aachen.DEFAULT_OUTPUTS_V1_0
confs = aachen.confs


def main(outputs: Path = DEFAULT_OUTPUTS, dataset: Path | None = None, num_covis: int | None = None,
         query_pairs: Path | None = None, conf: str | Mapping | None = None,
         weights: str | None = None, overwrite: bool = False, dataset_root: Path | None = None,
         variant: str = "v1_0") -> Path:
    """Run the Aachen v1.0 pipeline and return the submission file (the keywords of
    :func:`casp_hloc.pipelines.aachen.main`; ``variant``: a v1.0 mini dataset)."""
    return aachen.main(outputs=outputs, dataset=dataset, num_covis=num_covis,
                       query_pairs=query_pairs, conf=conf, weights=weights, overwrite=overwrite,
                       dataset_root=dataset_root, variant=variant, version="1.0")


def build_parser():
    return aachen.build_parser("1.0")


def cli(argv=None) -> Path:
    return aachen.cli(argv, version="1.0")


if __name__ == "__main__":
    run_cli_main(cli)
