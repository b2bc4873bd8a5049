"""hloc-facing matchers. ``from casp_hloc.matchers import CasPMatcher``."""
from .casp import CasPMatcher

__all__ = ["CasPMatcher"]
