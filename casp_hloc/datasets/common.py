"""Shared pieces of the embedded mini-dataset generators.

* where the datasets are cached (:func:`default_root`) and how a generated dataset is
  recognised (a ``casp_hloc_mini.json`` manifest written last) and (re)built atomically
  (:func:`build_cached`: generate into a sibling temp folder, then rename it with
  :func:`casp_hloc.utils.io.replace`);
* photometric changes for query images (:func:`photometric`);
* a writer for COLMAP's legacy binary model format (``cameras.bin``, ``images.bin``,
  ``points3D.bin``, as the Aachen v1.1 reference model is distributed), pure numpy/struct.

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
