"""Evaluation tools: homography (``python -m casp_hloc.eval.homography``) and relative pose
(``python -m casp_hloc.eval.relpose``), each with an OpenCV SIFT baseline computed in the same run."""
