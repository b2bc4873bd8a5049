"""Models. ``casp`` is the CasP matcher (re-implementation of the official inference path)."""
