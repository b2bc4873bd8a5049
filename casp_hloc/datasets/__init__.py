"""Dataset layouts, their checkers, and the embedded mini datasets (generated on first use).

* :mod:`casp_hloc.datasets.aachen`: Aachen Day-Night v1.1 layout; ``aachen.main()`` builds the
  mini Aachen-like dataset under ``<repo>/datasets/mini_aachen``.
* :mod:`casp_hloc.datasets.inloc`: InLoc layout (cutouts + ``.mat`` XYZ scans, alignments);
  ``inloc.main()`` builds ``<repo>/datasets/mini_inloc``.

Generated datasets carry a ``casp_hloc_mini.json`` manifest (variant, retrieval pairs file,
ground-truth files); real datasets never do. Nothing is ever downloaded.
"""
from .common import MANIFEST, default_root, read_manifest

__all__ = ["MANIFEST", "default_root", "read_manifest"]
