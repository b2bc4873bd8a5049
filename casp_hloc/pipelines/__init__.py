"""Benchmark pipelines (one module each, run with ``python -m``):

* :mod:`casp_hloc.pipelines.aachen`: Aachen Day-Night v1.1 (covisibility pairs, matching,
  triangulation, localization, submission file);
* :mod:`casp_hloc.pipelines.inloc`: InLoc (matching, localization from the cutouts' scans,
  submission file);
* :mod:`casp_hloc.pipelines.cambridge`: Cambridge Landmarks and
  :mod:`casp_hloc.pipelines.sevenscenes`: 7-Scenes (per scene: reference model, covisibility
  pairs, matching, triangulation, localization, median pose errors), both the flow of
  :mod:`casp_hloc.pipelines.scene_loc`.

Without ``--dataset`` each runs on an embedded mini dataset (:mod:`casp_hloc.datasets`) and
prints its metrics. Dataset-specific instructions: ``pipelines/<name>/README.md``.
"""
