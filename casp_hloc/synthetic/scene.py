"""A textured synthetic 3D scene with exact ground truth (pure numpy + OpenCV).

API
---
``scene = make_scene(seed=0)``
    A ground plane, three walls and a few boxes (axis-free yaw), each face a planar
    quad with its own photo-like procedural texture (multi-scale noise, colour
    gradients, blobs, lines, brick/window patterns) and flat Lambertian shading.
``K = intrinsics(width, height, fov_deg=60)``
    A pinhole calibration matrix in the **COLMAP pixel convention** (the top-left
    pixel's centre is (0.5, 0.5)), i.e. exactly what ``PINHOLE fx fy cx cy`` in a
    ``cameras.bin`` means.
``R, t = look_at(center, target)``
    ``cam_from_world`` (x right, y down, z forward; world z is up).
``views = orbit_views(n, ...)`` / ``random_views(n, seed)``
    ``View(name, K, width, height, R, t)`` cameras on an arc (or at random, for training
    pairs) looking at the scene; ``View.camera`` is a COLMAP camera dict
    ``{"model": "PINHOLE", "width", "height", "params"}``.
``image, depth = scene.render(K, width, height, R, t)``
    ``image``: (H, W, 3) uint8 RGB (anti-aliased by supersampling), ``depth``: (H, W)
    float32 z-depth in the camera frame at the exact pixel centre, **0 where the ray
    hits nothing** (sky).
``xy, z = project(X, K, R, t)`` / ``X = backproject(xy, z, K, R, t)``
    Keypoints are in the **hloc convention** (pixel centres at integer coordinates),
    converted with :mod:`casp_hloc.utils.pixels`.
``scene.visible(X, view)``
    Exact visibility (in front, inside the image, not occluded: ray cast).
``kp0, kp1 = scene.correspondences(view0, depth0, view1)``
    Exact dense ground-truth matches (hloc convention) through depth.
``tracks = scene.make_tracks(views, num_points)``
    Random surface points, their exact projections in every view that sees them:
    per-view keypoints + point ids, pairwise matches (see :class:`Tracks`).
``write_images(scene, views, image_dir)``
    Renders and writes the views to disk (PNG by default, lossless).

Everything is deterministic given the seeds; a 320x240 render takes well under a second.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..utils.image import write_image
from ..utils.pixels import hloc_to_colmap
from .cameras import (View, backproject, intrinsics, look_at, orbit_views, project,  # noqa: F401
                      random_views)
from .textures import make_texture, photo_texture, sample_texture  # noqa: F401

__all__ = [
    "Quad", "Scene", "View", "Tracks", "make_scene", "intrinsics", "look_at",
    "orbit_views", "random_views", "project", "backproject", "write_images",
]


# ----------------------------------------------------------------------------- geometry
@dataclass
class Quad:
    """A planar rectangle ``origin + u * edge_u + v * edge_v`` for u, v in [0, 1]."""
    origin: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    texture: np.ndarray  # (Ht, Wt, 3) uint8; u along the texture's x axis, v along y
    name: str = ""

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.edge_u, self.edge_v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.edge_u, self.edge_v)))


@dataclass
class Tracks:
    """Ground-truth tracks: ``points3D`` (P,3) world points; per view ``keypoints[i]``
    (K_i,2) float32 hloc-convention pixels and ``point_ids[i]`` (K_i,) int64 row of
    ``points3D`` they observe (each point at most once per view)."""
    points3D: np.ndarray
    names: list[str]
    keypoints: list[np.ndarray] = field(default_factory=list)
    point_ids: list[np.ndarray] = field(default_factory=list)

    def matches(self, i: int, j: int) -> np.ndarray:
        """(M,2) int64 indices [idx into keypoints[i], idx into keypoints[j]] of common points."""
        common, a, b = np.intersect1d(self.point_ids[i], self.point_ids[j], return_indices=True)
        return np.stack([a, b], 1).astype(np.int64)


class Scene:
    """A set of textured quads with flat shading and a sky gradient (see module docstring)."""

    def __init__(self, quads: list[Quad], light=(0.3, -0.5, 0.8), ambient: float = 0.45,
                 sky=((150, 190, 235), (225, 235, 250))):
        if not quads:
            raise ValueError("A scene needs at least one quad")
        self.quads = quads
        light = np.asarray(light, np.float64)
        self.light = light / np.linalg.norm(light)
        self.ambient = ambient
        self.sky = np.asarray(sky, np.float32)
        self._o = np.stack([q.origin for q in quads])
        self._u = np.stack([q.edge_u for q in quads])
        self._v = np.stack([q.edge_v for q in quads])
        self._n = np.stack([q.normal for q in quads])
        self._shade = ambient + (1 - ambient) * np.abs(self._n @ self.light)

    # ---------------------------------------------------------------- ray casting
    def raycast(self, origins: np.ndarray, dirs: np.ndarray, subsets: list | None = None):
        """Nearest hit along rays ``origins + s * dirs`` (s > 0).

        ``subsets`` (optional, one index array or None per quad) restricts the rays tested
        against each quad (a pure speed-up for image grids). Returns ``s`` (N,) (inf = no
        hit), ``quad`` (N,) int (-1 = none), ``uv`` (N,2)."""
        dirs = np.asarray(dirs, np.float64)
        origins = np.asarray(origins, np.float64)
        single_origin = origins.ndim == 1
        n = len(dirs)
        best = np.full(n, np.inf)
        quad = np.full(n, -1, np.int64)
        uv = np.zeros((n, 2))
        for q in range(len(self.quads)):
            nq, oq, eu, ev = self._n[q], self._o[q], self._u[q], self._v[q]
            sub = None if subsets is None else subsets[q]
            d = dirs if sub is None else dirs[sub]
            if len(d) == 0:
                continue
            org = origins if single_origin else (origins if sub is None else origins[sub])
            denom = d @ nq
            with np.errstate(divide="ignore", invalid="ignore"):
                s = ((oq - org) @ nq) / denom
            cur = best if sub is None else best[sub]
            cand = (np.abs(denom) > 1e-12) & (s > 1e-9) & (s < cur)
            if not cand.any():
                continue
            idx = np.nonzero(cand)[0]
            o_c = org if single_origin else org[idx]
            p = o_c + s[idx, None] * d[idx] - oq
            u = p @ eu / (eu @ eu)
            v = p @ ev / (ev @ ev)
            inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
            idx = idx[inside]
            glob = idx if sub is None else sub[idx]
            best[glob] = s[idx]
            quad[glob] = q
            uv[glob, 0], uv[glob, 1] = u[inside], v[inside]
        return best, quad, uv

    def _grid_subsets(self, K, width, height, R, t, pad: int = 2) -> list:
        """Per quad, the pixel indices of its projected bounding box (None = all pixels,
        when a corner is behind the camera)."""
        out = []
        for q in self.quads:
            corners = np.stack([q.origin, q.origin + q.edge_u, q.origin + q.edge_v,
                                q.origin + q.edge_u + q.edge_v])
            xy, z = project(corners, K, R, t)
            if np.any(z <= 1e-6):
                out.append(None)
                continue
            x0, y0 = np.floor(xy.min(0)).astype(int) - pad
            x1, y1 = np.ceil(xy.max(0)).astype(int) + pad
            x0, x1 = max(x0, 0), min(x1, width - 1)
            y0, y1 = max(y0, 0), min(y1, height - 1)
            if x1 < x0 or y1 < y0:
                out.append(np.zeros(0, np.int64))
                continue
            ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
            out.append((ys * width + xs).ravel())
        return out

    def _shade_hits(self, quad: np.ndarray, uv: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        colour = np.empty((len(quad), 3), np.float32)
        sky_t = np.clip(0.5 - dirs[:, 2] / np.linalg.norm(dirs, axis=1), 0, 1)[:, None]
        colour[:] = self.sky[0] * (1 - sky_t) + self.sky[1] * sky_t
        for q in np.unique(quad[quad >= 0]):
            idx = np.nonzero(quad == q)[0]
            tex = self.quads[q].texture
            th, tw = tex.shape[:2]
            samples = sample_texture(tex, uv[idx, 0] * tw - 0.5, uv[idx, 1] * th - 0.5)
            colour[idx] = samples * self._shade[q]
        return colour

    def _pixel_rays(self, K, width, height, R, offsets):
        """World-frame rays through hloc pixel centres (+ sub-pixel offsets), (N,3)."""
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        xy = np.stack([xs.ravel() + offsets[0], ys.ravel() + offsets[1]], 1)
        uv = hloc_to_colmap(xy)
        Kinv = np.linalg.inv(K)
        rays_cam = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ Kinv.T  # z = 1
        return rays_cam @ R  # R^T applied to each row: world directions with cam z = 1

    def render(self, K: np.ndarray, width: int, height: int, R: np.ndarray, t: np.ndarray,
               supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """Render a pinhole view (K in COLMAP convention, cam_from_world R, t).

        Returns (image (H,W,3) uint8 RGB, depth (H,W) float32 camera z-depth at the exact
        pixel centres in the hloc convention, 0 where nothing is hit)."""
        width, height = int(width), int(height)
        K, R, t = (np.asarray(a, np.float64) for a in (K, R, t))
        center = -R.T @ t
        dirs = self._pixel_rays(K, width, height, R, (0.0, 0.0))
        subsets = self._grid_subsets(K, width, height, R, t)
        s, quad, uv = self.raycast(center, dirs, subsets)
        depth = np.where(np.isfinite(s), s, 0.0).astype(np.float32)  # cam z of dirs is 1 => s = z
        if supersample <= 1:
            colour = self._shade_hits(quad, uv, dirs)
        else:
            colour = np.zeros((width * height, 3), np.float32)
            offs = (np.arange(supersample) + 0.5) / supersample - 0.5
            for oy in offs:
                for ox in offs:
                    d = self._pixel_rays(K, width, height, R, (ox, oy))
                    _, q2, uv2 = self.raycast(center, d, subsets)
                    colour += self._shade_hits(q2, uv2, d)
            colour /= supersample ** 2
        image = np.clip(colour + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)
        return image, depth.reshape(height, width)

    def render_view(self, view: View, supersample: int = 2):
        return self.render(view.K, view.width, view.height, view.R, view.t, supersample)

    # ---------------------------------------------------------------- ground truth
    def visible(self, X: np.ndarray, view: View, rel_tol: float = 1e-6) -> np.ndarray:
        """(N,) bool: in front of ``view``, projecting inside the image (hloc bounds
        [-0.5, W-0.5] x [-0.5, H-0.5]) and not occluded by any quad (exact ray cast)."""
        X = np.asarray(X, np.float64)
        xy, z = project(X, view.K, view.R, view.t)
        ok = (z > 1e-6) & np.all(np.isfinite(xy), 1)
        ok &= (xy[:, 0] >= -0.5) & (xy[:, 0] <= view.width - 0.5)
        ok &= (xy[:, 1] >= -0.5) & (xy[:, 1] <= view.height - 0.5)
        idx = np.nonzero(ok)[0]
        if len(idx):
            c = view.center
            d = X[idx] - c
            s, _, _ = self.raycast(c, d)  # the point itself is at s == 1
            ok[idx] = s >= 1 - 1e-4 - rel_tol
        return ok

    def correspondences(self, view0: View, depth0: np.ndarray, view1: View, step: int = 4,
                        offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Exact matches from ``view0`` to ``view1``: pixel centres of view0 on a grid of
        ``step`` px (hloc convention) with a valid depth, back-projected with ``depth0``
        (from :meth:`render`) and kept where visible in view1. Returns (kp0, kp1) (M,2) float32."""
        ys, xs = np.mgrid[offset:view0.height:step, offset:view0.width:step]
        xy0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        z0 = depth0[ys.ravel(), xs.ravel()].astype(np.float64)
        keep = z0 > 0
        xy0, z0 = xy0[keep], z0[keep]
        # recompute depth in float64 from the ray cast (depth0 is float32)
        X = backproject(xy0, z0, view0.K, view0.R, view0.t)
        dirs = X - view0.center
        s, _, _ = self.raycast(view0.center, dirs)
        X = view0.center + s[:, None] * dirs
        ok = np.isfinite(s)
        ok[ok] = self.visible(X[ok], view1)
        xy1, _ = project(X[ok], view1.K, view1.R, view1.t)
        return xy0[ok].astype(np.float32), xy1.astype(np.float32)

    def sample_surface(self, num: int, seed: int = 0, margin: float = 0.02) -> np.ndarray:
        """``num`` random points on the quads, uniform by area, (num,3)."""
        rng = np.random.default_rng(seed)
        areas = np.array([q.area for q in self.quads])
        which = rng.choice(len(self.quads), size=num, p=areas / areas.sum())
        uv = rng.uniform(margin, 1 - margin, (num, 2))
        return self._o[which] + uv[:, :1] * self._u[which] + uv[:, 1:] * self._v[which]

    def make_tracks(self, views: list[View], num_points: int = 2000, seed: int = 0,
                    min_views: int = 2, noise_px: float = 0.0) -> Tracks:
        """Random surface points seen by at least ``min_views`` views and their exact
        (or ``noise_px``-perturbed) projections, see :class:`Tracks`."""
        rng = np.random.default_rng(seed + 1)
        X = self.sample_surface(num_points, seed=seed)
        vis = (np.stack([self.visible(X, v) for v in views]) if views
               else np.zeros((0, len(X)), bool))
        keep = vis.sum(0) >= min_views
        X, vis = X[keep], vis[:, keep]
        tracks = Tracks(points3D=X, names=[v.name for v in views])
        for v, m in zip(views, vis):
            ids = np.nonzero(m)[0]
            xy, _ = project(X[ids], v.K, v.R, v.t)
            if noise_px > 0:
                xy = xy + rng.normal(0, noise_px, xy.shape)
            tracks.keypoints.append(xy.astype(np.float32))
            tracks.point_ids.append(ids.astype(np.int64))
        return tracks


# ----------------------------------------------------------------------------- scene builder
def _quad(rng, origin, eu, ev, density, name, max_tex=1024, photos=None):
    eu, ev = np.asarray(eu, np.float64), np.asarray(ev, np.float64)
    tw = int(np.clip(np.linalg.norm(eu) * density, 32, max_tex))
    th = int(np.clip(np.linalg.norm(ev) * density, 32, max_tex))
    tex = make_texture(rng, tw, th) if not photos else photo_texture(rng, photos, tw, th)
    return Quad(np.asarray(origin, np.float64), eu, ev, tex, name)


def _box(rng, center_xy, size, yaw, density, name, z0=0.0, photos=None):
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ax = np.array([c, s, 0.0]) * sx
    ay = np.array([-s, c, 0.0]) * sy
    az = np.array([0.0, 0.0, sz])
    base = np.array([center_xy[0], center_xy[1], z0]) - ax / 2 - ay / 2
    faces = [
        (base, ax, az),                 # front (-y side)
        (base + ay, az, ax),            # back
        (base, az, ay),                 # left
        (base + ax, ay, az),            # right
        (base + az, ax, ay),            # top
    ]
    return [_quad(rng, o, u, v, density, f"{name}_f{i}", photos=photos) for i, (o, u, v) in enumerate(faces)]


def make_scene(seed: int = 0, num_boxes: int = 5, texture_density: float = 96.0,
               room: float = 7.0, wall_height: float = 4.0, photos: Sequence[np.ndarray] | None = None,
               light=None) -> Scene:
    """A deterministic textured scene: ground (2*room square), three walls (back, left,
    right, ``wall_height`` high) and ``num_boxes`` random boxes near the origin, one of
    them raised on another for depth variety. ``texture_density`` = texels per metre.
    ``photos`` (uint8 gray or RGB arrays): textures are crops of these instead of procedural;
    ``light``: the light direction (default: the Scene's)."""
    rng = np.random.default_rng(seed)
    r, hgt, d = room, wall_height, texture_density
    quads = [
        _quad(rng, (-r, -r, 0), (2 * r, 0, 0), (0, 2 * r, 0), d / 2, "ground", photos=photos),
        _quad(rng, (-r, r, hgt), (2 * r, 0, 0), (0, 0, -hgt), d, "wall_back", photos=photos),
        _quad(rng, (-r, -r, hgt), (0, 2 * r, 0), (0, 0, -hgt), d, "wall_left", photos=photos),
        _quad(rng, (r, r, hgt), (0, -2 * r, 0), (0, 0, -hgt), d, "wall_right", photos=photos),
    ]
    placed = []
    for b in range(num_boxes):
        for _ in range(50):
            cxy = rng.uniform(-3.0, 3.0, 2)
            size = rng.uniform([0.6, 0.6, 0.5], [1.6, 1.6, 1.8])
            if all(np.linalg.norm(cxy - p) > 1.4 for p, _ in placed):
                break
        yaw = rng.uniform(0, np.pi / 2)
        quads += _box(rng, cxy, size, yaw, d, f"box{b}", photos=photos)
        placed.append((cxy, size))
    if placed:  # a smaller box on top of the first one
        (cxy, size) = placed[0]
        top = rng.uniform([0.3, 0.3, 0.3], [0.6, 0.6, 0.7])
        quads += _box(rng, cxy, top, rng.uniform(0, np.pi / 2), d, "box_top", z0=size[2], photos=photos)
    return Scene(quads) if light is None else Scene(quads, light=light)


def write_images(scene: Scene, views: list[View], image_dir: Path, supersample: int = 2,
                 jpeg_quality: int = 95) -> list[Path]:
    """Render every view and write it under ``image_dir / view.name`` (the extension of the
    name picks the format; .jpg uses ``jpeg_quality``). Returns the written paths."""
    image_dir = Path(image_dir)
    paths = []
    for v in views:
        img, _ = scene.render_view(v, supersample)
        paths.append(write_image(image_dir / v.name, img, jpeg_quality, rgb=True))
    return paths
