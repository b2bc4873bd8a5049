"""CasP matcher (full and lite). ``from casp_hloc.models.casp import CasP``."""
from .casp import CONFIGS, CasP, casp_config

__all__ = ["CasP", "CONFIGS", "casp_config"]
