"""InLoc: the expected layout, readers for its scan and alignment files, and its checker.

The embedded mini dataset that writes this layout is :mod:`casp_hloc.datasets.mini_inloc`.

Layout (hloc's ``datasets/inloc``)::

    <dataset>/
      query/iphone7/IMG_*.JPG                                          queries
      database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg      RGB cutouts
      database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg.mat  XYZcut
      database/alignments/<floor>/transformations/<bldg>_trans_<scan>.txt         scan alignment

* ``XYZcut`` (the only field read from the ``.mat``): (H, W, 3) 3D point of every cutout pixel
  in the **scan** frame, NaN where the scanner saw nothing; pixel (row y, column x) is the
  point seen through the centre of that pixel, i.e. hloc-convention pixel (x, y) (pixel
  centres at integers).
* Alignment file: the 4x4 ``P_after_GICP`` (scan frame -> floor frame, applied to
  ``[x y z 1]``) is read from lines 8-11 (1-based), as hloc does; the other lines are free
  text (the mini dataset writes six comment lines and a title line before the matrix).
* Query intrinsics (InLoc convention, as in hloc): ``SIMPLE_PINHOLE``, focal length
  ``28/36 * max(W, H)`` px (the iPhone 7's 28 mm-equivalent lens; 3136 px for the 4032x3024
  queries), principal point (W/2, H/2) in COLMAP's convention.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

logger = logging.getLogger("casp_hloc")

QUERY_DIR = "query/iphone7"
CUTOUT_DIR = "database/cutouts"
ALIGNMENT_DIR = "database/alignments"
FOCAL_RATIO = 28.0 / 36.0
ALIGNMENT_LINES = (8, 11)  # 1-based, inclusive
_CUTOUT_RE = re.compile(
    r"^(?P<bldg>[A-Za-z0-9]+)_cutout_(?P<scan>[^_/]+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.\w+$")


# ----------------------------------------------------------------------------- readers
def query_camera(width: int, height: int) -> dict:
    """InLoc's query intrinsics (see the module docstring) as a COLMAP camera dict."""
    f = FOCAL_RATIO * max(int(width), int(height))
    return {"model": "SIMPLE_PINHOLE", "width": int(width), "height": int(height),
            "params": np.array([f, width / 2.0, height / 2.0])}


def parse_cutout_name(name: str) -> dict:
    """``database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg`` ->
    {"floor", "scan", "building", "yaw", "pitch"}; ValueError naming it otherwise."""
    parts = Path(name).parts
    m = _CUTOUT_RE.match(parts[-1]) if parts else None
    if len(parts) < 3 or m is None or m["scan"] != parts[-2]:
        raise ValueError(f"Not an InLoc cutout name (expected database/cutouts/<floor>/<scan>/"
                         f"<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg): {name}")
    return {"floor": parts[-3], "scan": m["scan"], "building": m["bldg"],
            "yaw": int(m["yaw"]), "pitch": int(m["pitch"])}


def scan_file(dataset: Path, cutout: str) -> Path:
    """The ``.mat`` beside a cutout (``<cutout>.mat``)."""
    return Path(dataset) / f"{cutout}.mat"


def alignment_file(dataset: Path, cutout: str) -> Path:
    info = parse_cutout_name(cutout)
    return (Path(dataset) / ALIGNMENT_DIR / info["floor"] / "transformations"
            / f"{info['building']}_trans_{info['scan']}.txt")


def read_alignment(path: Path) -> np.ndarray:
    """The 4x4 ``P_after_GICP`` (scan -> floor frame) of an alignment file (lines 8-11)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Scan alignment file does not exist: {path}")
    lines = path.read_text().splitlines()
    first, last = ALIGNMENT_LINES
    if len(lines) < last:
        raise ValueError(f"{path}: expected the 4x4 P_after_GICP on lines {first}-{last}, but the "
                         f"file has only {len(lines)} lines")
    rows = []
    for k in range(first, last + 1):
        try:
            row = [float(v) for v in lines[k - 1].replace(",", " ").split()]
        except ValueError:
            row = []
        if len(row) != 4:
            raise ValueError(f"{path}:{k}: expected 4 numbers of P_after_GICP, "
                             f"got {lines[k - 1]!r}")
        rows.append(row)
    P = np.array(rows)
    if not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6) or not np.all(np.isfinite(P)):
        raise ValueError(f"{path}: P_after_GICP must be a finite rigid 4x4 with last row 0 0 0 1, "
                         f"got {P[3].tolist()}")
    return P


def read_xyzcut(path: Path) -> np.ndarray:
    """(H, W, 3) float64 ``XYZcut`` of a cutout's ``.mat`` (scan frame, NaN = no depth)."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Cutout scan file does not exist: {path}")
    try:
        data = loadmat(str(path), variable_names=["XYZcut"])
    except Exception as err:  # scipy raises several types for corrupt files
        raise ValueError(f"Cannot read {path} as a MATLAB file: {err}") from None
    if "XYZcut" not in data:
        raise ValueError(f"{path} has no XYZcut field")
    xyz = np.asarray(data["XYZcut"], np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"{path}: XYZcut must be (H, W, 3), got {xyz.shape}")
    return xyz


# ----------------------------------------------------------------------------- layout check
def check_layout(dataset: Path, pairs: list[tuple[str, str]] | None = None) -> dict:
    """Check an InLoc folder (and, given the pairs, every query, cutout, ``.mat`` and
    alignment file they need) before any work. Returns {"queries", "cutouts", "alignments"}
    folders; raises FileNotFoundError / ValueError naming what is missing or malformed."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise FileNotFoundError(f"InLoc dataset folder does not exist: {dataset}")
    folders = {"queries": dataset / QUERY_DIR, "cutouts": dataset / CUTOUT_DIR,
               "alignments": dataset / ALIGNMENT_DIR}
    problems = [f"missing folder {p}" for p in folders.values() if not p.is_dir()]
    if problems:
        raise FileNotFoundError(f"InLoc dataset {dataset} is incomplete:\n  "
                                + "\n  ".join(problems))
    if pairs is not None:
        needed: dict[Path, None] = {}  # ordered set
        for q, r in pairs:
            parse_cutout_name(r)  # raises naming a database name that is not a cutout
            for p in (dataset / q, dataset / r, scan_file(dataset, r), alignment_file(dataset, r)):
                needed.setdefault(p)
        missing = [str(p) for p in needed if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} file(s) needed by the pairs are missing in "
                                    f"{dataset}:\n  " + "\n  ".join(missing[:20])
                                    + ("\n  ..." if len(missing) > 20 else ""))
    return folders


if __name__ == "__main__":  # the generator's former command, its module found by name (a
    import importlib          # reader never imports a generator: no import circle)

    from ..utils.cli import run as run_cli_main

    logger.warning("python -m casp_hloc.datasets.inloc is deprecated; use "
                   "python -m casp_hloc.datasets.mini_inloc")
    run_cli_main(importlib.import_module("casp_hloc.datasets.mini_inloc").cli)
