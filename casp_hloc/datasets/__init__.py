"""Dataset layouts, their checkers, and the embedded mini datasets (generated on first use).

* :mod:`casp_hloc.datasets.aachen`: Aachen Day-Night v1.1 layout and its checker;
  :mod:`casp_hloc.datasets.mini_aachen` generates the mini Aachen-like dataset
  (``mini_aachen.main()``, under ``<repo>/datasets/mini_aachen``).
* :mod:`casp_hloc.datasets.inloc`: InLoc layout (cutouts + ``.mat`` XYZ scans, alignments), its
  readers and checker; :mod:`casp_hloc.datasets.mini_inloc` generates ``<repo>/datasets/mini_inloc``.
* :mod:`casp_hloc.datasets.cambridge`: Cambridge Landmarks (PoseNet files, hloc's 1024-px
  reference models) and :mod:`casp_hloc.datasets.sevenscenes`: 7-Scenes (pose files, depth
  maps, hloc's SfM models and DenseVLAD pairs), their readers and checkers;
  :mod:`casp_hloc.datasets.mini_cambridge` / :mod:`casp_hloc.datasets.mini_sevenscenes`
  generate ``<repo>/datasets/mini_cambridge`` / ``mini_7scenes``.
* :mod:`casp_hloc.datasets.common`: the cache, manifest, image and COLMAP-model writers the
  generators share.

Generated datasets carry a ``casp_hloc_mini.json`` manifest (variant, retrieval pairs file,
ground-truth files); real datasets never do. Nothing is ever downloaded.
"""
from .common import MANIFEST, default_root, read_manifest

__all__ = ["MANIFEST", "default_root", "read_manifest"]
