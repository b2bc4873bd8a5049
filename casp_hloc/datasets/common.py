"""Shared pieces of the embedded mini-dataset generators.

* where the datasets are cached (:func:`default_root`) and how a generated dataset is
  recognised (a ``casp_hloc_mini.json`` manifest written last) and (re)built atomically
  (:func:`build_cached`: generate into a sibling temp folder, then rename it with
  :func:`casp_hloc.utils.io.replace`);
* photometric changes for query images (:func:`photometric`);
* a writer for COLMAP's legacy binary model format (``cameras.bin``, ``images.bin``,
  ``points3D.bin``, as the Aachen v1.1 reference model is distributed), pure numpy/struct, and
  one for the text format (:func:`write_colmap_text`, as hloc's Cambridge models are);
* synthetic cameras on arcs, models from exact tracks and retrieval-style pairs
  (:func:`arc_views`, :func:`track_model`, :func:`retrieval_pairs`);
* readers the layouts share: image lists (:func:`read_name_list`) and cameras rescaled to
  their images' size (:func:`scale_camera`, :func:`cameras_at_image_size`).

Pixel convention: every 2D coordinate passed in here is in the hloc convention (pixel centres
at integers); the model writer converts to COLMAP's (+0.5) with :mod:`casp_hloc.utils.pixels`.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import struct
import time
from pathlib import Path
from dataclasses import asdict
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from ..utils import image as image_io, io
from ..utils.pixels import hloc_to_colmap
from ..utils.poses import rotmat_to_qvec, write_poses

logger = logging.getLogger("casp_hloc")

MANIFEST = "casp_hloc_mini.json"
ENV_ROOT = "CASP_HLOC_DATASETS"

# COLMAP camera model ids (src/colmap/sensor/models.h) and their parameter counts
CAMERA_MODEL_IDS = {"SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4),
                    "RADIAL": (3, 5), "OPENCV": (4, 8)}


def default_root() -> Path:
    """Folder holding the embedded datasets: ``$CASP_HLOC_DATASETS`` if set, else
    ``<repo>/datasets`` for a source checkout, else ``~/.cache/casp_hloc/datasets``."""
    if os.environ.get(ENV_ROOT):
        return Path(os.environ[ENV_ROOT]).expanduser()
    repo = Path(__file__).resolve().parents[2]
    if (repo / "pyproject.toml").exists() and (repo / "casp_hloc").is_dir():
        return repo / "datasets"
    return Path.home() / ".cache" / "casp_hloc" / "datasets"


def read_manifest(dataset: Path) -> dict | None:
    """The generator manifest of ``dataset`` (None for a real dataset)."""
    path = Path(dataset) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"Corrupt dataset manifest {path}: {err}") from None


def build_cached(target: Path, identity: Mapping, generate: Callable[[Path], dict],
                 overwrite: bool = False) -> Path:
    """Return ``target`` if it holds a dataset generated with ``identity``; otherwise
    generate it into ``<target>.tmp-<pid>`` (``generate(folder) -> manifest extras``),
    write the manifest last and move it into place (an interrupted build leaves no
    half-written dataset behind). A folder at ``target`` without a manifest (not ours)
    is never deleted: that raises."""
    target = Path(target)
    identity = json.loads(json.dumps(dict(identity)))  # tuples -> lists, as read back
    manifest = read_manifest(target) if target.exists() else None
    if manifest is not None and not overwrite and all(manifest.get(k) == v
                                                      for k, v in identity.items()):
        return target
    if target.exists() and manifest is None:
        raise FileExistsError(f"{target} exists but is not a casp_hloc mini dataset (no "
                              f"{MANIFEST}); move it away or choose another --dataset_root")
    tmp = target.with_name(f"{target.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    logger.info("Generating the embedded dataset %s (first use; cached afterwards)...", target)
    try:
        extras = generate(tmp)
        info = {**dict(identity), **extras, "generation_time_s": round(time.perf_counter() - t0, 2)}
        io.write_json(tmp / MANIFEST, info, indent=2, sort_keys=True)
        if target.exists():
            old = target.with_name(f"{target.name}.old-{os.getpid()}")
            io.replace(target, old)
            io.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            io.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    logger.info("Generated %s in %.1f s.", target, time.perf_counter() - t0)
    return target


# ----------------------------------------------------------------------------- images
def photometric(image: np.ndarray, rng: np.random.Generator, gain: float = 1.0, gamma: float = 1.0,
                tint: Sequence[float] = (1.0, 1.0, 1.0), noise: float = 0.0, blur: float = 0.0
                ) -> np.ndarray:
    """Photometric change of an RGB uint8 image: ``255 * gain * tint * (I/255) ** gamma``,
    then Gaussian blur (sigma px) and additive Gaussian noise (sigma in grey levels)."""
    x = (image.astype(np.float32) / 255.0) ** float(gamma)
    x = x * float(gain) * np.asarray(tint, np.float32)[None, None] * 255.0
    if blur > 0:
        x = cv2.GaussianBlur(x, (0, 0), float(blur))
    if noise > 0:
        x = x + rng.normal(0.0, noise, x.shape).astype(np.float32)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def write_image(path: Path, image: np.ndarray, jpeg_quality: int = 92) -> Path:
    """Write an RGB uint8 image (format from the extension; JPEG at ``jpeg_quality``)."""
    return image_io.write_image(path, image, jpeg_quality, rgb=True)


# ----------------------------------------------------------------------------- COLMAP binary
def write_colmap_binary(output_dir: Path, cameras: Mapping[int, Mapping],
                        images: Sequence[Mapping], points3D: Sequence[Mapping]) -> Path:
    """Write a COLMAP model in the legacy binary format (three files, no rigs/frames), the
    way the Aachen v1.1 reference model is distributed.

    ``cameras``: {camera_id: {"model", "width", "height", "params"}} (COLMAP convention).
    ``images``: rows {"image_id", "name", "camera_id", "R", "t" (cam_from_world),
    "xys" (K,2) hloc-convention keypoints, "point3D_ids" (K,) int (-1 = none)}.
    ``points3D``: rows {"point3D_id", "xyz" (3,), "rgb" (3,) uint8, "error",
    "track" [(image_id, point2D_idx), ...]}."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    with open(output_dir / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(cameras)))
        for cid in sorted(cameras):
            cam = cameras[cid]
            model_id, nparams = CAMERA_MODEL_IDS[cam["model"]]
            params = np.asarray(cam["params"], np.float64).ravel()
            if len(params) != nparams:
                raise ValueError(f"Camera {cid}: {cam['model']} needs {nparams} params, "
                                 f"got {len(params)}")
            f.write(struct.pack("<iiQQ", int(cid), model_id, int(cam["width"]), int(cam["height"])))
            f.write(params.astype("<f8").tobytes())
    with open(output_dir / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(images)))
        for im in sorted(images, key=lambda r: r["image_id"]):
            q = rotmat_to_qvec(im["R"])
            t = np.asarray(im["t"], np.float64).reshape(3)
            f.write(struct.pack("<I", int(im["image_id"])))
            f.write(np.concatenate([q, t]).astype("<f8").tobytes())
            f.write(struct.pack("<I", int(im["camera_id"])))
            f.write(im["name"].encode("utf-8") + b"\x00")
            xys = hloc_to_colmap(np.asarray(im["xys"], np.float64).reshape(-1, 2))
            ids = np.asarray(im["point3D_ids"], np.int64).reshape(-1)
            f.write(struct.pack("<Q", len(xys)))
            rec = np.zeros(len(xys), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
            rec["x"], rec["y"], rec["id"] = xys[:, 0], xys[:, 1], ids
            f.write(rec.tobytes())  # point3D_id -1 is COLMAP's invalid id (2^64 - 1)
    with open(output_dir / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(points3D)))
        for p in points3D:
            f.write(struct.pack("<Q", int(p["point3D_id"])))
            f.write(np.asarray(p["xyz"], "<f8").tobytes())
            f.write(np.asarray(p["rgb"], np.uint8).tobytes())
            f.write(struct.pack("<d", float(p["error"])))
            track = np.asarray(p["track"], "<u4").reshape(-1, 2)
            f.write(struct.pack("<Q", len(track)))
            f.write(track.tobytes())
    return output_dir


def write_colmap_text(output_dir: Path, cameras: Mapping[int, Mapping],
                      images: Sequence[Mapping], points3D: Sequence[Mapping]) -> Path:
    """The same model as :func:`write_colmap_binary` (same arguments) in COLMAP's legacy text
    format (``cameras.txt``, ``images.txt``, ``points3D.txt``; values written in full), the way
    hloc's Cambridge Landmarks reference models are distributed."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    num = repr
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(cameras)}"]
    for cid in sorted(cameras):
        cam = cameras[cid]
        params = np.asarray(cam["params"], np.float64).ravel()
        if len(params) != CAMERA_MODEL_IDS[cam["model"]][1]:
            raise ValueError(f"Camera {cid}: {cam['model']} needs "
                             f"{CAMERA_MODEL_IDS[cam['model']][1]} params, got {len(params)}")
        lines.append(" ".join([str(int(cid)), cam["model"], str(int(cam["width"])),
                               str(int(cam["height"]))] + [num(float(v)) for v in params]))
    write_lines(output_dir / "cameras.txt", lines)
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(images)}"]
    for im in sorted(images, key=lambda r: r["image_id"]):
        pose = np.concatenate([rotmat_to_qvec(im["R"]), np.asarray(im["t"], np.float64).reshape(3)])
        lines.append(" ".join([str(int(im["image_id"]))] + [num(float(v)) for v in pose]
                              + [str(int(im["camera_id"])), im["name"]]))
        xys = hloc_to_colmap(np.asarray(im["xys"], np.float64).reshape(-1, 2))
        ids = np.asarray(im["point3D_ids"], np.int64).reshape(-1)
        lines.append(" ".join(f"{num(float(x))} {num(float(y))} {int(i)}"
                              for (x, y), i in zip(xys, ids)))
    write_lines(output_dir / "images.txt", lines)
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points3D)}"]
    for p in points3D:
        track = np.asarray(p["track"], np.int64).reshape(-1, 2)
        lines.append(" ".join([str(int(p["point3D_id"]))]
                              + [num(float(v)) for v in np.asarray(p["xyz"], np.float64)]
                              + [str(int(v)) for v in np.asarray(p["rgb"], np.uint8)]
                              + [num(float(p["error"]))] + [str(int(v)) for v in track.ravel()]))
    write_lines(output_dir / "points3D.txt", lines)
    return output_dir


def colmap_binary_counts(model_dir: Path) -> dict[str, int]:
    """Number of records announced in the headers of a binary model's three files
    (cheap sanity check; raises ValueError naming a truncated file)."""
    counts = {}
    for name in ("cameras", "images", "points3D"):
        path = Path(model_dir) / f"{name}.bin"
        with open(path, "rb") as f:
            head = f.read(8)
        if len(head) != 8:
            raise ValueError(f"{path} is truncated (no record count)")
        counts[name] = struct.unpack("<Q", head)[0]
    return counts


# ----------------------------------------------------------------------------- readers
def read_name_list(path: Path, what: str = "image list", numbered: bool = False) -> list:
    """The image names of a list with one name per line (hloc's ``list_query.txt``,
    ``list_test.txt``; blank and ``#`` lines skipped), normalised like every image name
    (:func:`casp_hloc.utils.parsers.image_name`); ``numbered``: ``(line number, name)`` pairs.
    Raises naming the file and the line of a line with several fields or a repeated name, and
    for an empty list."""
    from ..utils.parsers import image_name

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Missing {what} {path}")
    names: dict[str, int] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        if len(text.split()) != 1:
            raise ValueError(f"{path}:{lineno}: expected one image name per line, got {text!r}")
        name = image_name(text, path, lineno)
        if name in names:
            raise ValueError(f"{path}:{lineno}: image {name} is listed twice (also on line "
                             f"{names[name]})")
        names[name] = lineno
    if not names:
        raise ValueError(f"The {what} {path} names no image")
    return [(n, name) for name, n in names.items()] if numbered else list(names)


# focal (f), x (cx) and y (cy) parameters of the COLMAP camera models that scale with the
# image size; the others (distortion, on normalised coordinates) do not
_SCALED = {"SIMPLE_PINHOLE": "fxy", "PINHOLE": "fyxy", "SIMPLE_RADIAL": "fxy", "RADIAL": "fxy",
           "OPENCV": "fyxy", "FULL_OPENCV": "fyxy", "OPENCV_FISHEYE": "fyxy",
           "SIMPLE_RADIAL_FISHEYE": "fxy", "RADIAL_FISHEYE": "fxy"}


def scale_camera(camera: Mapping, width: int, height: int, what: str = "camera") -> dict:
    """``camera`` (a COLMAP camera dict) of an image resized to ``width`` x ``height``: focal
    lengths and principal point scale with the size (about the pixel corner: COLMAP's
    convention), distortion is unchanged. A non-uniform resize (the two scale factors differ
    beyond float rounding) is refused, naming ``what`` (hloc's Cambridge reference models are
    given at 1024 px; their images are larger)."""
    model = str(camera["model"])
    if model not in _SCALED:
        raise ValueError(f"{what}: cannot rescale a {model} camera (known: {sorted(_SCALED)})")
    w0, h0 = int(camera["width"]), int(camera["height"])
    sx, sy = int(width) / w0, int(height) / h0
    if abs(sx - sy) > 1e-9 * max(sx, sy):
        raise ValueError(f"{what}: the camera is {w0}x{h0} but the image {width}x{height}: the "
                         f"scale factors {sx:.6g} (x) and {sy:.6g} (y) differ (only a uniform "
                         "resize of the images can be undone)")
    params = np.asarray(camera["params"], np.float64).copy()
    factors = {"f": sx, "x": sx, "y": sy}
    for k, kind in enumerate(_SCALED[model]):
        params[k] *= factors[kind]
    return {"model": model, "width": int(width), "height": int(height), "params": params}


def cameras_at_image_size(model, image_root: Path, names: Sequence[str]) -> dict[int, dict]:
    """``{camera_id: camera}`` of the cameras of the images ``names`` of ``model`` (a
    :class:`casp_hloc.colmap.SfMModel`), each rescaled to the size of its image file below
    ``image_root`` (:func:`scale_camera`; unchanged where the sizes agree, e.g. 7-Scenes).
    Images sharing a camera must share a size; errors name the image."""
    from ..utils.image import read_size

    by_name = model.name_to_id()
    out: dict[int, dict] = {}
    size_of: dict[int, tuple[str, tuple[int, int]]] = {}
    for name in names:
        im = model.images[by_name[name]]
        size = read_size(Path(image_root) / name)
        cid = im.camera_id
        if cid in size_of:
            if size_of[cid][1] != size:
                raise ValueError(f"Images {size_of[cid][0]} ({size_of[cid][1][0]}x"
                                 f"{size_of[cid][1][1]}) and {name} ({size[0]}x{size[1]}) share "
                                 f"camera {cid} of {model.path} but differ in size")
            continue
        size_of[cid] = (name, size)
        out[cid] = scale_camera(model.cameras[cid], *size,
                                what=f"camera {cid} of image {name} in {model.path}")
    return out


def write_lines(path: Path, lines: Sequence[str]) -> Path:
    """Write ``lines`` (each ended by a newline) atomically and durably."""
    return io.write_text(path, "".join(line + "\n" for line in lines))


def write_pose_file(path: Path, poses: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Ground-truth poses ``basename qw qx qy qz tx ty tz`` (cam_from_world R, t; 10 decimals),
    sorted by name (:func:`casp_hloc.utils.poses.write_poses`)."""
    return write_poses(path, {name: (rotmat_to_qvec(R), t) for name, (R, t) in poses.items()},
                       decimals=10)


def overlap_scores(scene, query_view, query_depth: np.ndarray, views: Sequence,
                   step: int = 12) -> np.ndarray:
    """Ground-truth 'retrieval' score of each view for a query: the fraction of the query's
    surface points (a pixel grid with depth) that are visible in that view."""
    from ..synthetic import backproject

    h, w = query_depth.shape
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    z = query_depth[ys.ravel(), xs.ravel()].astype(np.float64)
    keep = z > 0
    xy = np.stack([xs.ravel(), ys.ravel()], 1)[keep].astype(np.float64)
    if not keep.any():
        return np.zeros(len(views))
    X = backproject(xy, z[keep], query_view.K, query_view.R, query_view.t)
    return np.array([scene.visible(X, v).mean() for v in views])


def arc_views(rng: np.random.Generator, names: Sequence[str], angles_deg: Sequence[float],
              radius: tuple[float, float], height: tuple[float, float], size: tuple[int, int],
              fov: tuple[float, float], jitter: float = 0.15) -> list:
    """Views (:class:`casp_hloc.synthetic.View`) named ``names`` around the synthetic scene: at
    ``angles_deg`` on an arc about the -y axis, a random radius / height / horizontal field of
    view in the given ranges, looking at a random point near the scene centre (seeded by
    ``rng``)."""
    from ..synthetic import View, intrinsics, look_at

    views = []
    for name, angle in zip(names, angles_deg):
        a = np.deg2rad(angle)
        r = radius[0] + (radius[1] - radius[0]) * rng.random()
        h = height[0] + (height[1] - height[0]) * rng.random()
        c = np.array([r * np.sin(a), -r * np.cos(a), h]) + rng.normal(0, jitter, 3) * [1, 1, 0.3]
        target = np.array([0.0, 0.0, 0.8]) + rng.normal(0, 0.6, 3) * [1, 1, 0.3]
        R, t = look_at(c, target)
        f_deg = fov[0] + (fov[1] - fov[0]) * rng.random()
        views.append(View(name, intrinsics(size[0], size[1], f_deg), size[0], size[1], R, t))
    return views


def track_model(views: Sequence, tracks, images: Sequence[np.ndarray],
                camera_ids: Sequence[int], scale: float = 1.0) -> tuple[list, list]:
    """The image and point rows of :func:`write_colmap_binary` / :func:`write_colmap_text` for
    ``views`` (image ids 1, 2, ... in that order) observing ``tracks``
    (:meth:`casp_hloc.synthetic.Scene.make_tracks` of these views, row ``k`` of its points =
    3D point id ``k + 1``); colours from the rendered ``images``. ``scale``: the model's
    cameras are that many times the image size (its 2D points are scaled alike)."""
    from ..synthetic import project
    from ..utils.pixels import resized_to_original

    rows, obs = [], {}
    for i, (v, kp, ids) in enumerate(zip(views, tracks.keypoints, tracks.point_ids)):
        xys = resized_to_original(np.asarray(kp, np.float64), scale)
        rows.append({"image_id": i + 1, "name": v.name, "camera_id": int(camera_ids[i]),
                     "R": v.R, "t": v.t, "xys": xys, "point3D_ids": ids + 1})
        for k, pid in enumerate(ids):
            obs.setdefault(int(pid), []).append((i, k))
    points = []
    for pid in sorted(obs):
        errs, rgb = [], []
        for i, k in obs[pid]:
            xy = tracks.keypoints[i][k]
            exact, _ = project(tracks.points3D[pid:pid + 1], views[i].K, views[i].R, views[i].t)
            errs.append(float(np.linalg.norm(exact[0] - xy)) * scale)
            x, y = np.clip(np.round(xy).astype(int), 0, [views[i].width - 1, views[i].height - 1])
            rgb.append(images[i][y, x])
        points.append({"point3D_id": pid + 1, "xyz": tracks.points3D[pid],
                       "rgb": np.mean(rgb, 0).astype(np.uint8), "error": float(np.mean(errs)),
                       "track": [(i + 1, k) for i, k in obs[pid]]})
    return rows, points


def retrieval_pairs(scene, queries: Sequence, depths: Sequence[np.ndarray], db: Sequence,
                    num: int) -> list[tuple[str, str]]:
    """Retrieval-style ``(query, db)`` pairs: for each query its ``num - 1`` database views of
    largest ground-truth overlap (:func:`overlap_scores`, best first), then the least
    overlapping one as a distractor."""
    pairs = []
    for v, depth in zip(queries, depths):
        order = [int(j) for j in np.argsort(-overlap_scores(scene, v, depth, db), kind="stable")]
        picks = order[:num - 1] + ([order[-1]] if order[-1] not in order[:num - 1] else [])
        pairs += [(v.name, db[j].name) for j in picks]
    return pairs


def build_variant(generator: str, version: int, variants: Mapping, variant: str, target: Path,
                  generate: Callable[[Path, Any], dict], overwrite: bool = False) -> Path:
    """:func:`build_cached` of ``variants[variant]`` (``generate(folder, params)``) into
    ``target``, identified by generator id, version, variant name and its parameters."""
    if variant not in variants:
        raise ValueError(f"Unknown variant {variant!r}; choose from {list(variants)}")
    params = variants[variant]
    identity = {"generator": generator, "version": version, "variant": variant,
                "params": asdict(params)}
    return build_cached(target, identity, lambda out: generate(out, params), overwrite=overwrite)


def generated_by(dataset: Path, generator: str) -> bool:
    """True if ``dataset`` is an embedded mini dataset written by ``generator`` (its manifest)."""
    m = read_manifest(dataset)
    return m is not None and m.get("generator") == generator


def generator_parser(prog: str, description: str, variants: Sequence[str]):
    """The CLI shared by the dataset generators (flags = their ``main`` keywords)."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--dataset_root", "--dataset-root", type=Path, default=None,
                        help="parent folder (default: <repo>/datasets or $CASP_HLOC_DATASETS)")
    parser.add_argument("--variant", default="default", choices=list(variants),
                        help="size of the dataset, default: %(default)s")
    parser.add_argument("--overwrite", action="store_true", help="regenerate even if cached")
    return parser


# ----------------------------------------------------------------------------- scene datasets
MODEL_FILES = ("cameras", "images", "points3D")  # a COLMAP model's legacy three files


def missing_model_files(model: Path, first: str = ".bin") -> list[str]:
    """One problem line per file of :data:`MODEL_FILES` that ``model`` holds in neither the
    binary nor the text format (named with the ``first`` extension, the dataset's own)."""
    other = ".txt" if first == ".bin" else ".bin"
    return [f"missing model file {Path(model) / (f + first)} (or {other})" for f in MODEL_FILES
            if not ((Path(model) / f"{f}.bin").is_file() or (Path(model) / f"{f}.txt").is_file())]


def require_images(image_dir: Path, names: Sequence[str], what: str) -> None:
    """Raise FileNotFoundError naming up to five of ``names`` missing in ``image_dir``."""
    missing = [n for n in names if not (Path(image_dir) / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} image(s) of {what} are missing in {image_dir}, "
                                "e.g. " + ", ".join(str(Path(image_dir) / n) for n in missing[:5]))


def check_scenes(dataset: Path, scenes: Sequence[str] | None, known: Sequence[str],
                 available: Callable[[Path], list[str]], check_scene: Callable[[Path, str], dict],
                 what: str, layout: str) -> dict[str, dict]:
    """``{scene: check_scene(dataset, scene)}`` of a per-scene dataset (Cambridge, 7-Scenes):
    ``scenes`` (None: ``available(dataset)``, which must name one) must be ``known``; the
    missing files of all scenes are reported together. ``layout`` describes the scene folders
    in the error of a dataset holding none."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise FileNotFoundError(f"{what} dataset folder does not exist: {dataset}")
    if scenes is None:
        scenes = available(dataset)
        if not scenes:
            raise FileNotFoundError(f"{what} dataset {dataset} holds none of the scenes "
                                    f"{', '.join(known)} ({layout})")
    unknown = [s for s in scenes if s not in known]
    if unknown:
        raise ValueError(f"Unknown {what} scene(s) {unknown}; choose from {list(known)}")
    out, problems = {}, []
    for scene in scenes:
        try:
            out[scene] = check_scene(dataset, scene)
        except FileNotFoundError as err:
            problems.append(str(err))
    if problems:
        raise FileNotFoundError("\n".join(problems))
    return out


def posed_test_names(test_list: Path, model_dir: Path, what: str):
    """The names of a test list (hloc's ``list_query.txt`` / ``list_test.txt``), each of which
    must have a pose in the COLMAP model ``model_dir`` (else ValueError naming list and line),
    and that model (:class:`casp_hloc.colmap.SfMModel`, without 2D points)."""
    from .. import colmap

    model = colmap.read_model(model_dir, with_points2D=False)
    posed = {im.name for im in model.images.values() if im.registered}
    numbered = read_name_list(test_list, "test image list", numbered=True)
    for lineno, name in numbered:
        if name not in posed:
            raise ValueError(f"{test_list}:{lineno}: test image {name} has no pose in the "
                             f"{what} {model_dir}")
    return [name for _, name in numbered], model

