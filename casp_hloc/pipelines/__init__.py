"""Benchmark pipelines (one module each, run with ``python -m``):

* :mod:`casp_hloc.pipelines.aachen`: Aachen Day-Night v1.1 (covisibility pairs, matching,
  triangulation, localization, submission file);
* :mod:`casp_hloc.pipelines.inloc`: InLoc (matching, localization from the cutouts' scans,
  submission file).

Without ``--dataset`` both run on an embedded mini dataset (:mod:`casp_hloc.datasets`) and
print recall. Dataset-specific instructions: ``pipelines/<name>/README.md``.
"""
