"""Which positional rule (``train_size``) and network size to run a weights file with, measured.

    python benchmarks/bench_train_size.py [--weights casp_hloc_lite] [--train_sizes 192 256 320 384 832]
        [--sizes 640 832 1024 1280] [--outputs outputs/train_size] [--threads 1]

Real 3D pairs with known geometry (from ``../shared``, never used for training):

| scene | pairs | geometry |
|---|---|---|
| Strecha fountain-P11, Herz-Jesus-P8 | consecutive views | the LIDAR-registered ground truth (``poses_halfres.txt``) |
| sacre_coeur (10 internet photos) | the ``--sacre_pairs`` most covisible pairs | a COLMAP SIFT reconstruction of the photos (``colmap_sift.sift_reconstruct``, made once into ``--outputs``) |

For every (train_size, long side) the matches of each pair are scored against the epipolar
geometry: a match is *correct* when both points lie within ``--px`` pixels (original images) of
the other's epipolar line (points undistorted through the camera model first). The table gives
the precision (correct / matches, over all pairs of a scene) and the correct count. ``--cmp`` adds
the homography_cmp AUC@3/5/10 at 640 px for every train_size. Results go to
``<outputs>/train_size.json``; the matcher runs in the exact (official) mode.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
logger = logging.getLogger("casp_hloc")


# ---------------------------------------------------------------------------- geometry
class View:
    """One image's camera: world-to-camera (R, t) and a pixel -> normalised-plane map."""

    def __init__(self, R: np.ndarray, t: np.ndarray, to_plane, focal: float):
        self.R, self.t, self.to_plane, self.focal = R, t, to_plane, float(focal)


def pinhole_to_plane(fx: float, fy: float, cx: float, cy: float):
    def f(p: np.ndarray) -> np.ndarray:
        return np.stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy], 1)
    return f


def strecha_views(scene: Path) -> dict[str, View]:
    views = {}
    for line in (scene / "poses_halfres.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        v = line.split()
        fx, fy, cx, cy = map(float, v[1:5])
        vals = np.array(v[7:], float)
        views[v[0]] = View(vals[:9].reshape(3, 3), vals[9:12], pinhole_to_plane(fx, fy, cx, cy),
                           (fx + fy) / 2)
    return views


def colmap_views(model_dir: Path) -> tuple[dict[str, View], dict[tuple[str, str], int]]:
    """Views of a COLMAP model and the number of 3D points each image pair shares."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    views, seen = {}, {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        m = pose.matrix()

        def to_plane(p, cam=cam):
            return np.asarray(cam.cam_from_img(np.asarray(p, np.float64) + 0.5))[:, :2]

        views[image.name] = View(m[:, :3], m[:, 3], to_plane, cam.mean_focal_length())
        seen[image.name] = {p.point3D_id for p in image.points2D if p.has_point3D()}
    names = sorted(views)
    covis = {(a, b): len(seen[a] & seen[b]) for i, a in enumerate(names) for b in names[i + 1:]}
    return views, covis


def epipolar_errors(k0: np.ndarray, k1: np.ndarray, v0: View, v1: View) -> np.ndarray:
    """(N,) max of the two point-to-epipolar-line distances, in pixels (normalised distance
    times the mean focal length of the image the point lies in)."""
    R = v1.R @ v0.R.T
    t = v1.t - R @ v0.t
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    x0 = np.concatenate([v0.to_plane(k0), np.ones((len(k0), 1))], 1)
    x1 = np.concatenate([v1.to_plane(k1), np.ones((len(k1), 1))], 1)
    l1, l0 = x0 @ E.T, x1 @ E  # lines in image 1 and image 0
    r = np.abs(np.sum(x1 * l1, 1))
    d1 = r / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12) * v1.focal
    d0 = r / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12) * v0.focal
    return np.maximum(d0, d1)


# ---------------------------------------------------------------------------- scenes
def scenes(outputs: Path, sacre_pairs: int, strecha_step: int = 1) -> list[dict]:
    out = []
    for name in ("fountain-P11", "Herz-Jesus-P8"):
        d = SHARED / "data" / "multiview_strecha" / name
        views = strecha_views(d)
        names = sorted(views)
        out.append({"name": name, "images": d / "images", "views": views,
                    "pairs": list(zip(names[:-1], names[1:]))[::strecha_step]})
    images = SHARED / "datasets" / "sacre_coeur" / "mapping"
    model = sacre_coeur_sift_model(images, outputs / "sacre_coeur_sift")
    views, covis = colmap_views(model)
    best = sorted(covis, key=lambda p: -covis[p])[:sacre_pairs]
    out.append({"name": "sacre_coeur", "images": images, "views": views, "pairs": sorted(best),
                "reference": str(model), "covisible": {f"{a} {b}": covis[(a, b)] for a, b in best}})
    return out


def sacre_coeur_sift_model(images: Path, out: Path) -> Path:
    """The largest model of COLMAP's SIFT pipeline on the photos, made once into ``out`` and then
    reused. It is built in a folder of its own and renamed into place, so runs started side by side
    never share a half-written database (each builds its own; the first rename wins)."""
    done = out / "largest.txt"
    if not done.exists():
        from colmap_sift import sift_reconstruct

        tmp = out.parent / f".{out.name}.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        res = sift_reconstruct(images, tmp, num_threads=1)
        model_dir, stats = max(res["models"], key=lambda m: m[1]["num_reg_images"])
        logger.info("SIFT reference of sacre_coeur: %s", stats)
        (tmp / "largest.txt").write_text(str(Path(model_dir).relative_to(tmp)))
        if out.exists() and not done.exists():
            shutil.rmtree(out)  # an interrupted build of the old layout
        try:
            tmp.rename(out)
        except OSError:  # another run renamed its reference first: use that one
            shutil.rmtree(tmp, ignore_errors=True)
    return out / done.read_text().strip()  # an absolute path (older runs) stays as it is


# ---------------------------------------------------------------------------- sweep
def score_scene(matcher, scene: dict, px: float) -> dict:
    from casp_hloc.utils.image import read_image

    n_all = n_ok = 0
    for a, b in scene["pairs"]:
        im0 = read_image(scene["images"] / a, grayscale=True)
        im1 = read_image(scene["images"] / b, grayscale=True)
        m = matcher.match(im0, im1)
        err = epipolar_errors(m["keypoints0"], m["keypoints1"], scene["views"][a], scene["views"][b])
        n_all += len(err)
        n_ok += int((err <= px).sum())
    return {"matches": n_all, "correct": n_ok, "precision": n_ok / max(n_all, 1)}


def sweep(weights, train_sizes, sizes, scene_list, px: float) -> list[dict]:
    from casp_hloc.matchers import CasPMatcher

    rows = []
    for ts in train_sizes:
        for size in sizes:
            matcher = CasPMatcher(weights, resize_max=size, train_size=ts)
            t0 = time.perf_counter()
            row = {"train_size": ts, "size": size}
            for sc in scene_list:
                row[sc["name"]] = score_scene(matcher, sc, px)
            row["all"] = {k: sum(row[sc["name"]][k] for sc in scene_list) for k in ("matches", "correct")}
            row["all"]["precision"] = row["all"]["correct"] / max(row["all"]["matches"], 1)
            row["time_s"] = round(time.perf_counter() - t0, 1)
            logger.info("train_size %d, %d px: %s (%.0f s)", ts, size,
                        {k: round(row[k]["precision"], 3) for k in row if isinstance(row[k], dict)},
                        row["time_s"])
            rows.append(row)
    return rows


def cmp_aucs(weights, train_sizes, out: Path) -> dict:
    from casp_hloc.eval import homography

    res = {}
    for ts in train_sizes:
        r = homography.main(SHARED / "data" / "homography_cmp_homogr", weights=weights,
                            resize_max=640, json_path=out / f"cmp_ts{ts}.json", sift=False,
                            train_size=ts)
        res[ts] = r["methods"]["casp"]
    return res


def print_table(rows: list[dict], names: list[str]) -> None:
    head = "| train_size | long side | " + " | ".join(f"{n} precision (correct / matches)" for n in names + ["all"]) + " |"
    print(head)
    print("|" + "---|" * (2 + len(names) + 1))
    for r in rows:
        cells = [f"{r[n]['precision']:.3f} ({r[n]['correct']} / {r[n]['matches']})" for n in names + ["all"]]
        print(f"| {r['train_size']} | {r['size']} | " + " | ".join(cells) + " |")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=None, help="weights name or file (default: the shipped ones)")
    p.add_argument("--train_sizes", type=int, nargs="+", default=[192, 256, 320, 384, 832])
    p.add_argument("--sizes", type=int, nargs="+", default=[640, 832, 1024, 1280])
    p.add_argument("--sacre_pairs", type=int, default=10)
    p.add_argument("--strecha_step", type=int, default=1,
                   help="every n-th consecutive Strecha pair (1: all)")
    p.add_argument("--px", type=float, default=4.0, help="epipolar distance of a correct match (px)")
    p.add_argument("--cmp", action="store_true", help="also homography_cmp AUC at 640 px per train_size")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--outputs", type=Path, default=ROOT / "outputs" / "train_size")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(levelname)s] %(message)s")
    import torch

    torch.set_num_threads(args.threads)
    args.outputs.mkdir(parents=True, exist_ok=True)
    scene_list = scenes(args.outputs, args.sacre_pairs, args.strecha_step)
    rows = sweep(args.weights, args.train_sizes, args.sizes, scene_list, args.px)
    result = {"weights": args.weights, "px": args.px, "rows": rows,
              "scenes": {s["name"]: {"pairs": [" ".join(x) for x in s["pairs"]],
                                     **({"reference": s["reference"]} if "reference" in s else {})}
                         for s in scene_list}}
    if args.cmp:
        result["cmp"] = cmp_aucs(args.weights, args.train_sizes, args.outputs)
    from casp_hloc.utils import io

    io.write_text(args.outputs / "train_size.json", json.dumps(result, indent=1, default=str))
    print_table(rows, [s["name"] for s in scene_list])
    for ts, m in result.get("cmp", {}).items():
        print(f"cmp 640 px, train_size {ts}: AUC@3/5/10 {m['auc@3']:.1f} / {m['auc@5']:.1f} / {m['auc@10']:.1f}")
    return result


if __name__ == "__main__":
    main()
