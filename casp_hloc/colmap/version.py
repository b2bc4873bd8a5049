"""pycolmap version check, COLMAP (glog) output control, and the random seed."""
from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path
from typing import Iterator

import pycolmap

logger = logging.getLogger("casp_hloc")

TESTED_PYCOLMAP = ("4.0", "5.0")  # [min, max) range tested; 4.2.1 pinned in CI


def check_version() -> None:
    """Log a warning (on every call) if the installed pycolmap is outside the tested range."""
    v = tuple(int(x) for x in pycolmap.__version__.split(".")[:2])
    lo = tuple(int(x) for x in TESTED_PYCOLMAP[0].split("."))
    hi = tuple(int(x) for x in TESTED_PYCOLMAP[1].split("."))
    if not (lo <= v < hi):
        logger.warning("pycolmap %s is outside the tested range [%s, %s)",
                       pycolmap.__version__, *TESTED_PYCOLMAP)


@contextlib.contextmanager
def colmap_logging(verbose: bool = False) -> Iterator[None]:
    """Silence COLMAP (glog) output unless ``verbose``. Restores the previous verbosity on
    exit, but leaves ``logtostderr`` on: with it off, glog writes log files into the system
    temp dir (one set per process), which nobody wants from a library."""
    lg = pycolmap.logging
    old = (lg.minloglevel, lg.stderrthreshold)
    lg.logtostderr = True
    lg.minloglevel = 0 if verbose else 2
    lg.stderrthreshold = 0 if verbose else 2
    try:
        yield
    finally:
        lg.minloglevel, lg.stderrthreshold = old


@contextlib.contextmanager
def captured_log(path: str | Path, verbose: bool = False) -> Iterator[int]:
    """Write everything COLMAP (glog, INFO and up) prints during the block into ``path``, by
    pointing the process' stderr (fd 2) at the file; ``verbose`` also copies the file to the
    real stderr afterwards. Yields a duplicate of the real stderr's file descriptor (valid
    inside the block) for output that must still reach the terminal (progress bars).
    Anything else the process writes to fd 2 meanwhile lands in the file too."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with colmap_logging(verbose=True):  # INFO and up, to fd 2
        sys.stderr.flush()
        saved = os.dup(2)
        with open(path, "wb") as fh:
            os.dup2(fh.fileno(), 2)
            try:
                yield saved
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
                os.close(saved)
    if verbose:
        sys.stderr.write(path.read_text(errors="replace"))
        sys.stderr.flush()


def set_seed(value: int | None) -> None:
    """Seed COLMAP's random generators (nothing with ``None``)."""
    if value is not None:
        pycolmap.set_random_seed(int(value))
