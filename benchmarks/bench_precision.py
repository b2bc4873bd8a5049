"""Match precision on exact synthetic warps of one real photo (printed table).

Image 1 is image 0 warped by a known homography (OpenCV, pixel centres at integers, the
package's convention), so every match has an exact answer: the table gives the matches, the
fraction within 3 / 8 px, the median error, and the mean error vector of the matches within
8 px (a convention or resize bug shows as a bias of ~0.5 px or more on every warp).

    python benchmarks/bench_precision.py --weights casp_hloc_lite --resize_max 640 \
        --image ../shared/datasets/sacre_coeur/mapping/02928139_3448003521.jpg
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def warps(w: int, h: int) -> dict[str, np.ndarray]:
    c = (w / 2 - 0.5, h / 2 - 0.5)
    rot = np.vstack([cv2.getRotationMatrix2D(c, 12.0, 0.9), [0, 0, 1]])
    persp = cv2.getPerspectiveTransform(
        np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]),
        np.float32([[0.05 * w, 0.03 * h], [0.97 * w, 0], [w - 1, h - 1], [0.02 * w, 0.92 * h]]))
    return {
        "shift (5.3, -3.7)": np.array([[1, 0, 5.3], [0, 1, -3.7], [0, 0, 1.0]]),
        "shift (2.5, 1.5)": np.array([[1, 0, 2.5], [0, 1, 1.5], [0, 0, 1.0]]),
        "scale 0.8": np.array([[0.8, 0, 0.1 * w], [0, 0.8, 0.1 * h], [0, 0, 1.0]]),
        "rotation 12 deg, scale 0.9": rot,
        "perspective": persp,
    }


def run(weights: str | None, resize_max: int, image: Path, size: tuple[int, int], threshold: float | None) -> list[dict]:
    from casp_hloc.matchers.casp import CasPMatcher
    from casp_hloc.utils.image import read_image

    img = read_image(image, grayscale=True)
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    matcher = CasPMatcher(weights=weights, resize_max=resize_max, threshold=threshold)
    rows = []
    for name, H in warps(*size).items():
        im1 = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR)
        out = matcher.match(img, im1)
        k0, k1 = out["keypoints0"].astype(np.float64), out["keypoints1"].astype(np.float64)
        row = {"warp": name, "matches": len(k0)}
        if len(k0):
            p = np.c_[k0, np.ones(len(k0))] @ H.T
            e = k1 - p[:, :2] / p[:, 2:]
            d = np.linalg.norm(e, axis=1)
            ok = d < 8
            row.update({"within_3px": float((d < 3).mean()), "within_8px": float(ok.mean()),
                        "median_px": float(np.median(d)),
                        "bias_px": e[ok].mean(0).round(3).tolist() if ok.any() else None})
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=None, help="weights name or path (default: shipped)")
    p.add_argument("--resize_max", type=int, default=640)
    p.add_argument("--image", type=Path, required=True)
    p.add_argument("--size", type=int, nargs=2, default=(800, 600), help="image 0 size W H")
    p.add_argument("--threshold", type=float, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    rows = run(args.weights, args.resize_max, args.image, tuple(args.size), args.threshold)
    print(f"weights {args.weights or 'shipped'}, resize_max {args.resize_max}, image {args.image.name} at "
          f"{args.size[0]}x{args.size[1]}")
    print("| warp | matches | <3 px | <8 px | median px | bias (x, y) px |")
    print("|---|---:|---:|---:|---:|---|")
    for r in rows:
        if r["matches"] == 0:
            print(f"| {r['warp']} | 0 | - | - | - | - |")
            continue
        print(f"| {r['warp']} | {r['matches']} | {100 * r['within_3px']:.0f} % | {100 * r['within_8px']:.0f} % | "
              f"{r['median_px']:.2f} | {r['bias_px']} |")
    if args.json:
        from casp_hloc.utils import io

        io.write_json(args.json, rows, indent=2)


if __name__ == "__main__":
    main()
