"""Training of CasP (paper Sec. 3.5): datasets with dense ground truth, supervision, losses, loop.

Entry point: ``python -m casp_hloc.train`` (see :func:`casp_hloc.train.trainer.main`).
"""
