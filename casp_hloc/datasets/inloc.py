"""InLoc: the expected layout, readers for its scan files, its checker, and a mini dataset.

    python -m casp_hloc.datasets.inloc [--dataset_root DIR] [--variant default|small] [--overwrite]

Layout (hloc's ``datasets/inloc``; the mini dataset writes exactly this)::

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
  text. The real files' header lines were not available to us: the mini files write six
  comment lines and a title line before the matrix (documented choice, same reader).
* Query intrinsics (InLoc convention, as in hloc): ``SIMPLE_PINHOLE``, focal length
  ``28/36 * max(W, H)`` px (the iPhone 7's 28 mm-equivalent lens; 3136 px for the 4032x3024
  queries), principal point (W/2, H/2) in COLMAP's convention.

The mini dataset adds ``pairs/pairs-query-gt<k>.txt`` (per query the cutouts of its floor
ranked by ground-truth overlap, top-1 first, plus one cutout of the other floor as a
distractor), ``ground_truth/poses_<floor>.txt`` (cam_from_floor-frame poses of the queries
of that floor, submission format) and ``casp_hloc_mini.json``. Each floor is its own
synthetic room (world unit 1 m) with its own frame, like InLoc's DUC1 and DUC2.
"""
from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .common import (build_cached, default_root, generated_by, generator_parser, overlap_scores,
                     photometric, pose_lines, write_image, write_text)
from ..utils.cli import parse_args, run as run_cli_main

GENERATOR_VERSION = 1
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


# ----------------------------------------------------------------------------- generator
@dataclass(frozen=True)
class Variant:
    cutout_size: tuple[int, int]
    query_size: tuple[int, int]
    scans: tuple[tuple[str, ...], tuple[str, ...]]  # scan ids of DUC1, DUC2
    yaws: tuple[int, ...]
    queries_per_floor: int
    num_retrieved: int
    seed: int = 0


VARIANTS = {
    "default": Variant((320, 240), (400, 300), (("024", "025"), ("110", "111")), (0, 30, 60), 3, 4),
    "small": Variant((160, 120), (160, 120), (("024", "025"), ("110", "111")), (15, 45), 1, 3),
}
FLOORS = ("DUC1", "DUC2")


def dataset_dir(root: Path | None = None, variant: str = "default") -> Path:
    root = default_root() if root is None else Path(root)
    return root / ("mini_inloc" if variant == "default" else f"mini_inloc_{variant}")


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _alignment_lines(P: np.ndarray, floor: str, scan: str) -> list[str]:
    head = [
        "# casp_hloc mini InLoc scan alignment (synthetic).",
        f"# floor {floor}, scan {scan}",
        "# Lines 8-11 hold P_after_GICP, the 4x4 rigid transform from the scan frame",
        "# (the frame of XYZcut in the cutouts' .mat files) to the floor frame,",
        "# applied to column vectors [x y z 1]^T. Lines 1-7 are free text.",
        "#",
        "P_after_GICP:",
    ]
    return head + [" ".join(f"{v:.12f}" for v in row) for row in P]


def build_floors(variant: Variant) -> dict:
    """The mini dataset's geometry per floor: ``{floor: {"scene", "scans": {scan: P (4,4)
    scan -> floor}, "cutouts": [View], "queries": [View]}}`` (exact cam_from_floor poses,
    COLMAP-convention K); deterministic, so tests can rebuild exact ground truth."""
    from ..synthetic import View, intrinsics, look_at, make_scene

    rng = np.random.default_rng(variant.seed)
    floors = {}
    qid = 731
    for fi, floor in enumerate(FLOORS):
        scene = make_scene(seed=variant.seed + 11 + fi, num_boxes=4, room=6.0, wall_height=3.0)
        scans, cutouts = {}, []
        for si, scan in enumerate(variant.scans[fi]):
            centre = np.array([(-1.6 if si == 0 else 1.6) + rng.normal(0, 0.2),
                               -4.6 + rng.normal(0, 0.2), 1.5 + rng.normal(0, 0.05)])
            mid = np.mean(variant.yaws)
            # scan frame: yaw so that the middle cutout faces the room (+y), tiny tilt
            R_scan = (_rot_z(np.deg2rad(90.0 - mid + rng.normal(0, 5.0)))
                      @ _rot_x(np.deg2rad(rng.normal(0, 1.0))))
            P = np.eye(4)
            P[:3, :3], P[:3, 3] = R_scan, centre
            scans[scan] = P
            for yaw in variant.yaws:
                pitch = 0
                d_scan = np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw)), -0.12])
                R, t = look_at(centre, centre + R_scan @ d_scan)
                w, h = variant.cutout_size
                name = f"{CUTOUT_DIR}/{floor}/{scan}/DUC_cutout_{scan}_{yaw}_{pitch}.jpg"
                cutouts.append(View(name, intrinsics(w, h, 60.0), w, h, R, t))
        queries = []
        for _ in range(variant.queries_per_floor):
            c = np.array([rng.uniform(-2.2, 2.2), rng.uniform(-4.3, -3.0), rng.uniform(1.2, 1.8)])
            target = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.0, 2.5),
                               rng.uniform(0.6, 1.4)])
            R, t = look_at(c, target)
            w, h = variant.query_size
            f, cx, cy = query_camera(w, h)["params"]
            K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
            queries.append(View(f"{QUERY_DIR}/IMG_{qid:04d}.JPG", K, w, h, R, t))
            qid += 1
        floors[floor] = {"scene": scene, "scans": scans, "cutouts": cutouts, "queries": queries}
    return floors


def generate(out: Path, variant: Variant) -> dict:
    """Write the mini InLoc dataset into ``out`` (see the module docstring)."""
    from scipy.io import savemat

    from ..synthetic import backproject

    floors = build_floors(variant)
    rng = np.random.default_rng(variant.seed + 1)  # scan holes, photometric changes
    for floor, fl in floors.items():
        scene = fl["scene"]
        for scan, P in fl["scans"].items():
            write_text(out / ALIGNMENT_DIR / floor / "transformations" / f"DUC_trans_{scan}.txt",
                       _alignment_lines(P, floor, scan))
        for view in fl["cutouts"]:
            P = fl["scans"][parse_cutout_name(view.name)["scan"]]
            img, depth = scene.render_view(view)
            write_image(out / view.name, img, jpeg_quality=95)
            w, h = view.width, view.height
            ys, xs = np.mgrid[0:h, 0:w]
            xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
            X = backproject(xy, depth.ravel(), view.K, view.R, view.t)
            X_scan = (X - P[:3, 3]) @ P[:3, :3]  # R_scan^T (X - c)
            X_scan[depth.ravel() <= 0] = np.nan
            xyz = X_scan.reshape(h, w, 3)
            for _ in range(2):  # scanner holes (missing returns)
                cx, cy = rng.integers(0, w), rng.integers(0, h)
                r = max(3, int(min(w, h) * rng.uniform(0.04, 0.08)))
                xyz[(xs - cx) ** 2 + (ys - cy) ** 2 < r * r] = np.nan
            savemat(str(out / f"{view.name}.mat"), {"XYZcut": xyz.astype(np.float32)},
                    do_compression=True)

    pairs, gt, groups = [], {}, {}
    for fi, floor in enumerate(FLOORS):
        scene, cutouts, queries = (floors[floor][k] for k in ("scene", "cutouts", "queries"))
        other = floors[FLOORS[1 - fi]]["cutouts"]
        for v in queries:
            img, depth = scene.render_view(v)
            img = photometric(img, rng, gain=rng.uniform(0.8, 1.2), gamma=rng.uniform(0.85, 1.15),
                              tint=rng.uniform(0.92, 1.08, 3), noise=2.0, blur=0.5)
            write_image(out / v.name, img, jpeg_quality=92)
            scores = overlap_scores(scene, v, depth, cutouts)
            order = [int(j) for j in np.argsort(-scores, kind="stable")]
            picked = [cutouts[j].name for j in order[:variant.num_retrieved - 1]]
            picked.append(other[int(rng.integers(0, len(other)))].name)
            pairs += [f"{v.name} {r}" for r in picked]
        write_text(out / "ground_truth" / f"poses_{floor}.txt",
                   pose_lines({v.name: (v.R, v.t) for v in queries}))
        gt[floor] = f"ground_truth/poses_{floor}.txt"
        groups[floor] = [v.name for v in queries]
    pairs_file = f"pairs/pairs-query-gt{variant.num_retrieved}.txt"
    write_text(out / pairs_file, pairs)
    return {"pairs": pairs_file, "ground_truth": gt, "groups": groups,
            "num_cutouts": sum(len(f["cutouts"]) for f in floors.values())}


def main(dataset_root: Path | None = None, variant: str = "default",
         overwrite: bool = False) -> Path:
    """Generate (or reuse) the embedded mini InLoc dataset; returns its folder."""
    if variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r}; choose from {list(VARIANTS)}")
    identity = {"generator": "casp_hloc.datasets.inloc", "version": GENERATOR_VERSION,
                "variant": variant, "params": asdict(VARIANTS[variant])}
    return build_cached(dataset_dir(dataset_root, variant), identity,
                        lambda out: generate(out, VARIANTS[variant]), overwrite=overwrite)


def is_mini(dataset: Path) -> bool:
    return generated_by(dataset, "casp_hloc.datasets.inloc")


def build_parser():
    return generator_parser("python -m casp_hloc.datasets.inloc", "Generate the embedded mini InLoc-like dataset.", VARIANTS)


def cli(argv=None):
    out = main(**vars(parse_args(build_parser(), argv)))
    print(out)
    return out


if __name__ == "__main__":
    run_cli_main(cli)
