"""COLMAP models as plain numpy (:class:`SfMModel`): reading, writing, stats, covisibility."""
from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import pycolmap

from ..utils.pixels import colmap_to_hloc
from .cameras import camera_to_dict, make_camera, pose_from_rigid, rigid_from_pose, to_colmap

INVALID_ID = -1


@dataclass
class ImageData:
    """One image of a model. ``R, t``: cam_from_world (None if unregistered);
    ``xys`` (N,2) hloc-convention keypoints (empty unless read with ``with_xys``);
    ``point3D_ids`` (N,) int64, -1 = none."""
    image_id: int
    name: str
    camera_id: int
    R: np.ndarray | None
    t: np.ndarray | None
    xys: np.ndarray
    point3D_ids: np.ndarray

    @property
    def registered(self) -> bool:
        return self.R is not None

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass
class SfMModel:
    """A COLMAP model as plain numpy: ``cameras`` {id: camera dict}, ``images`` {id: ImageData},
    3D points as parallel arrays ``point3D_ids`` (P,), ``xyz`` (P,3), ``errors`` (P,),
    ``track_lengths`` (P,), ``colors`` (P,3) uint8 RGB."""
    path: Path | None
    cameras: dict[int, dict]
    images: dict[int, ImageData]
    point3D_ids: np.ndarray
    xyz: np.ndarray
    errors: np.ndarray
    track_lengths: np.ndarray
    colors: np.ndarray | None = None
    _order: np.ndarray | None = field(default=None, repr=False)

    def name_to_id(self) -> dict[str, int]:
        return {im.name: i for i, im in self.images.items()}

    def image_by_name(self, name: str) -> ImageData | None:
        for im in self.images.values():
            if im.name == name:
                return im
        return None

    def lookup_xyz(self, ids: np.ndarray) -> np.ndarray:
        """xyz (N,3) of 3D point ids (N,); raises KeyError on unknown ids."""
        if self._order is None:
            self._order = np.argsort(self.point3D_ids)
        ids = np.asarray(ids, np.int64)
        sorted_ids = self.point3D_ids[self._order]
        pos = np.searchsorted(sorted_ids, ids)
        pos = np.clip(pos, 0, max(0, len(sorted_ids) - 1))
        if len(ids) and (len(sorted_ids) == 0 or not np.all(sorted_ids[pos] == ids)):
            raise KeyError("Unknown 3D point ids")
        return self.xyz[self._order[pos]]


class Reconstruction(pycolmap.Reconstruction):
    """The model a step wrote, read back: a ``pycolmap.Reconstruction`` (what hloc's
    ``triangulation.main`` / ``reconstruction.main`` return, e.g. for its ``viz_3d``) that also
    stands for its directory ``path``: ``os.fspath``, ``Path(...)``, ``/``, ``str`` and ``==``
    act on the path, so code written for the path these steps returned before keeps working."""

    def __init__(self, path: str | Path):
        super().__init__(str(path))
        self.path = Path(path)

    def __fspath__(self) -> str:
        return str(self.path)

    def __truediv__(self, other) -> Path:
        return self.path / other

    def __str__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return (f"Reconstruction({str(self.path)!r}: {self.num_reg_images()} registered images, "
                f"{self.num_points3D()} points)")

    def __eq__(self, other) -> bool:
        if isinstance(other, (str, os.PathLike)):
            return self.path == Path(other)
        return self is other

    def __hash__(self) -> int:
        return hash(self.path)


def is_reconstruction(obj) -> bool:
    """Whether ``obj`` is a ``pycolmap.Reconstruction`` (e.g. one of hloc's, held in memory)."""
    return isinstance(obj, pycolmap.Reconstruction)


def read_model(path, with_points2D: bool = True, with_xys: bool = False) -> SfMModel:
    """Read a COLMAP model directory (binary or text; legacy 3-file models too), or take a
    ``pycolmap.Reconstruction`` already in memory (hloc's steps return them).

    ``with_points2D``: per-image ``point3D_ids``; ``with_xys``: also the keypoint positions
    (hloc convention), which costs a Python loop over every 2D point."""
    if is_reconstruction(path) and not isinstance(path, os.PathLike):
        return model_from_reconstruction(path, None, with_points2D, with_xys)
    path = Path(path)
    return model_from_reconstruction(open_reconstruction(path), path, with_points2D, with_xys)


def open_reconstruction(path: str | Path) -> "pycolmap.Reconstruction":
    """``pycolmap.Reconstruction`` of a model directory, with an error naming the folder."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"COLMAP model directory does not exist: {path}")
    try:
        return pycolmap.Reconstruction(str(path))
    except ValueError as e:
        raise ValueError(f"Cannot read a COLMAP model from {path}: {e}") from None


def model_from_reconstruction(rec: "pycolmap.Reconstruction", path: str | Path | None,
                              with_points2D: bool = True, with_xys: bool = False) -> SfMModel:
    """pycolmap.Reconstruction -> :class:`SfMModel` (see :func:`read_model`)."""
    cameras = {cid: camera_to_dict(c) for cid, c in rec.cameras.items()}
    images = {iid: _image_data(iid, im, with_points2D, with_xys)
              for iid, im in rec.images.items()}
    n = rec.num_points3D()
    pids = np.empty(n, np.int64)
    xyz = np.empty((n, 3))
    err = np.empty(n)
    tl = np.empty(n, np.int64)
    col = np.empty((n, 3), np.uint8)
    for k, (pid, p) in enumerate(rec.points3D.items()):
        pids[k], xyz[k], err[k], tl[k], col[k] = pid, p.xyz, p.error, p.track.length(), p.color
    return SfMModel(Path(path) if path else None, cameras, images, pids, xyz, err, tl, col)


def _image_data(iid: int, im: "pycolmap.Image", with_points2D: bool, with_xys: bool
                ) -> ImageData:
    R = t = None
    if im.has_pose:
        R, t = pose_from_rigid(im.cam_from_world())
    xys, ids = np.zeros((0, 2)), np.zeros((0,), np.int64)
    if with_points2D and im.num_points2D():
        ids = np.full(im.num_points2D(), INVALID_ID, np.int64)
        obs_idx = np.asarray(im.get_observation_point2D_idxs(), np.int64)
        if len(obs_idx):  # only observed points are visited in Python (fast for big models)
            ids[obs_idx] = [p.point3D_id for p in im.get_observation_points2D()]
        if with_xys:
            xys = colmap_to_hloc(np.array([p.xy for p in im.points2D], np.float64))
    return ImageData(iid, im.name, im.camera_id, R, t, xys, ids)


def write_model(output_dir: str | Path, cameras: Mapping[int, Mapping],
                images: Iterable[tuple[int, str, int, np.ndarray, np.ndarray]],
                text: bool = False) -> Path:
    """Write a model without 3D points from known poses (e.g. a reference for
    triangulation): ``cameras`` {camera_id: camera dict}; ``images`` rows
    ``(image_id, name, camera_id, R, t)`` with cam_from_world R (3,3), t (3,)."""
    rec = pycolmap.Reconstruction()
    for cid, cam in cameras.items():
        rec.add_camera_with_trivial_rig(make_camera(cam, cid))
    seen = set()
    for image_id, name, camera_id, R, t in images:
        if camera_id not in cameras:
            raise ValueError(f"Image '{name}' refers to unknown camera {camera_id}")
        if name in seen:
            raise ValueError(f"Duplicate image name '{name}'")
        seen.add(name)
        image = pycolmap.Image(name=str(name), camera_id=int(camera_id), image_id=int(image_id))
        rec.add_image_with_trivial_frame(image, rigid_from_pose(R, t))
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write)(str(output_dir))
    return output_dir


def write_model_with_points(output_dir: str | Path, cameras: Mapping[int, Mapping],
                            images: Iterable[ImageData], xyz: np.ndarray,
                            colors: np.ndarray | None = None, text: bool = False
                            ) -> tuple[Path, np.ndarray]:
    """Write a full model: ``cameras`` {camera_id: camera dict}; ``images`` with poses,
    keypoints ``xys`` (hloc convention) and ``point3D_ids`` (index into ``xyz`` (P,3), -1 =
    none); 3D point ``k`` gets id ``k + 1`` and the track of every keypoint naming it (its
    stored error is its mean reprojection error). Returns ``(output_dir, errors)``: the
    reprojection error (px) of every observation, image by image."""
    rec = pycolmap.Reconstruction()
    pycams = {}
    for cid, cam in cameras.items():
        pycams[cid] = make_camera(cam, cid)
        rec.add_camera_with_trivial_rig(pycams[cid])
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    colors = np.zeros((len(xyz), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(xyz))]
    seen, errors = set(), []
    for im in images:
        if im.camera_id not in cameras:
            raise ValueError(f"Image '{im.name}' refers to unknown camera {im.camera_id}")
        if im.name in seen:
            raise ValueError(f"Duplicate image name '{im.name}'")
        seen.add(im.name)
        xys = to_colmap(np.asarray(im.xys, np.float64).reshape(-1, 2))
        pids = np.asarray(im.point3D_ids, np.int64).reshape(-1)
        image = pycolmap.Image(name=str(im.name), camera_id=int(im.camera_id),
                               image_id=int(im.image_id),
                               points2D=pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in xys]))
        rec.add_image_with_trivial_frame(image, rigid_from_pose(im.R, im.t))
        observed = np.flatnonzero(pids != INVALID_ID)
        for idx in observed:
            tracks[pids[idx]].append((int(im.image_id), int(idx)))
        if len(observed):
            Xc = xyz[pids[observed]] @ np.asarray(im.R).T + np.asarray(im.t).reshape(1, 3)
            proj = np.asarray(pycams[im.camera_id].img_from_cam(Xc))
            errors.append(np.linalg.norm(proj - xys[observed], axis=1))
    for k, track in enumerate(tracks):
        if track:
            tr = pycolmap.Track()
            tr.add_elements([pycolmap.TrackElement(i, j) for i, j in track])
            rec.add_point3D_with_id(k + 1, pycolmap.Point3D(xyz=xyz[k], track=tr, color=colors[k]))
    rec.update_point_3d_errors()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write)(str(output_dir))
    return output_dir, (np.concatenate(errors) if errors else np.zeros(0))


def reprojection_errors(model) -> np.ndarray:
    """The reprojection error (px) of every observation of a model (a directory or a
    ``pycolmap.Reconstruction``), in no particular order."""
    rec = model if is_reconstruction(model) else open_reconstruction(Path(model))
    out = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        obs = im.get_observation_points2D()
        if not obs:
            continue
        xy = np.array([p.xy for p in obs], np.float64)
        X = np.array([rec.points3D[p.point3D_id].xyz for p in obs], np.float64)
        proj = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * X)
        out.append(np.linalg.norm(np.asarray(proj) - xy, axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def model_stats(model) -> dict:
    """Summary numbers of a model: images, registered images, points, observations,
    mean track length, mean reprojection error (px). ``model``: a directory, a
    ``pycolmap.Reconstruction`` or an :class:`SfMModel`."""
    m = read_model(model, with_points2D=False) if not isinstance(model, SfMModel) else model
    n_obs = int(m.track_lengths.sum())
    return {
        "num_images": len(m.images),
        "num_reg_images": sum(im.registered for im in m.images.values()),
        "num_cameras": len(m.cameras),
        "num_points3D": int(len(m.point3D_ids)),
        "num_observations": n_obs,
        "mean_track_length": float(m.track_lengths.mean()) if len(m.track_lengths) else 0.0,
        "mean_reprojection_error": float(m.errors.mean()) if len(m.errors) else 0.0,
    }


def covisibility(model: SfMModel, image_ids: Iterable[int] | None = None
                 ) -> dict[int, dict[int, int]]:
    """For each image (or those in ``image_ids``): {other_image_id: number of shared 3D points}."""
    obs: dict[int, set] = {}
    for iid, im in model.images.items():
        ids = im.point3D_ids
        obs[iid] = set(ids[ids != INVALID_ID].tolist())
    point_to_images: dict[int, list[int]] = defaultdict(list)
    for iid, pts in obs.items():
        for p in pts:
            point_to_images[p].append(iid)
    wanted = list(model.images) if image_ids is None else list(image_ids)
    out = {}
    for iid in wanted:
        counts: dict[int, int] = defaultdict(int)
        for p in obs.get(iid, ()):
            for j in point_to_images[p]:
                if j != iid:
                    counts[j] += 1
        out[iid] = dict(counts)
    return out
