"""Time of reading an NVM model and converting it to a COLMAP model, at Aachen v1.0's size.

    python benchmarks/bench_nvm.py [--cameras 4328] [--points 1652687] [--track 4] [--scale 0.25]

A synthetic NVM with Aachen's camera and point counts (times ``--scale``): cameras on a circle
looking at a cloud of points, each point measured exactly in ``--track`` random cameras, with
a ``database_intrinsics.txt`` (the real dataset has one). Prints the time and peak RSS of
``datasets.nvm.read_nvm`` and of ``colmap_from_nvm.main`` (read + conversion + write + the
reprojection check) and the median reprojection error (0 up to rounding: the measurements are
exact).
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from casp_hloc import colmap_from_nvm
from casp_hloc.datasets import nvm
from casp_hloc.synthetic import look_at
from casp_hloc.utils.cpu import describe


def synthetic(folder: Path, n_cam: int, n_pts: int, track: int, seed: int = 0) -> tuple[Path, Path]:
    rng = np.random.default_rng(seed)
    w, h, f = 1600, 1200, 1200.0
    cams = []
    for i in range(n_cam):
        a = 2 * np.pi * i / n_cam
        R, t = look_at(np.array([50 * np.cos(a), 50 * np.sin(a), 2.0]), np.zeros(3))
        cams.append(nvm.NVMCamera(f"db/{i}.jpg", f, R, -R.T @ t, 0.0))
    xyz = rng.uniform(-5, 5, (n_pts, 3))
    obs_point = np.repeat(np.arange(n_pts), track)
    start = rng.integers(0, n_cam, n_pts)
    obs_image = ((start[:, None] + np.arange(track)[None]) % n_cam).ravel()  # distinct cameras
    Rs = np.stack([c.R for c in cams])[obs_image]
    ts = np.stack([c.t for c in cams])[obs_image]
    Xc = np.einsum("nij,nj->ni", Rs, xyz[obs_point]) + ts
    xy = f * Xc[:, :2] / Xc[:, 2:]
    feature = np.arange(len(obs_point))  # unique per image
    model = nvm.NVMModel(cams, xyz, rng.integers(0, 256, (n_pts, 3)).astype(np.uint8), obs_point,
                         obs_image, feature, xy)
    path = nvm.write_nvm(folder / "db.nvm", model)
    intr = folder / "database_intrinsics.txt"
    intr.write_text("".join(f"{c.name} SIMPLE_RADIAL {w} {h} {f} {w / 2} {h / 2} 0\n" for c in cams))
    return path, intr


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cameras", type=int, default=4328)
    p.add_argument("--points", type=int, default=1652687)
    p.add_argument("--track", type=int, default=4, help="observations per point")
    p.add_argument("--scale", type=float, default=0.25, help="fraction of the counts to build")
    args = p.parse_args()
    n_cam, n_pts = max(2, int(args.cameras * args.scale)), max(1, int(args.points * args.scale))
    print(describe())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        path, intr = synthetic(tmp, n_cam, n_pts, args.track)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        nvm.read_nvm(path)
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = colmap_from_nvm.main(path, intr, output=tmp / "sfm")
        t_conv = time.perf_counter() - t0
        import json
        stats = json.loads((out / colmap_from_nvm.CONVERSION_RECORD).read_text())
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("| cameras | points | observations | write NVM (s) | read_nvm (s) | colmap_from_nvm (s) "
          "| peak RSS (MB) | median reprojection (px) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {n_cam} | {n_pts} | {stats['num_observations']} | {t_write:.1f} | {t_read:.1f} | "
          f"{t_conv:.1f} | {rss:.0f} | {stats['reprojection_median_px']:.2g} |")
    if args.scale != 1:
        print(f"(scale {args.scale:g}: at full size expect about {1 / args.scale:g}x these times)")


if __name__ == "__main__":
    main()
