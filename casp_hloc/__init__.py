"""casp_hloc: the CasP semi-dense matcher for hloc-style localization and SfM.

Conventions used everywhere in this package (and in every h5 file it writes):
pixel centres are at integer coordinates (hloc / OpenCV). COLMAP's convention
(+0.5) is used only inside :mod:`casp_hloc.colmap` (see :mod:`casp_hloc.utils.pixels`).
"""
import logging

__version__ = "0.1.0"

logger = logging.getLogger("casp_hloc")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(
        logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S")
    )
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
