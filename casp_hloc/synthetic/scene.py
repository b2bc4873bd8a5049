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

import cv2
import numpy as np

from ..utils.image import write_image
from ..utils.pixels import colmap_to_hloc, hloc_to_colmap

__all__ = [
    "Quad", "Scene", "View", "Tracks", "make_scene", "intrinsics", "look_at",
    "orbit_views", "random_views", "project", "backproject", "write_images",
]


# ----------------------------------------------------------------------------- cameras
def intrinsics(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """(3, 3) pinhole K with horizontal field of view ``fov_deg``; principal point at the
    image centre in the COLMAP convention (W/2, H/2)."""
    f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float64)


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R (3,3), t (3,)) of a camera at ``center`` looking at ``target``."""
    center = np.asarray(center, np.float64)
    forward = np.asarray(target, np.float64) - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, np.float64))
    if np.linalg.norm(right) < 1e-8:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=0)  # rows = camera axes in world coordinates
    return R, -R @ center


@dataclass
class View:
    """A pinhole view: K in the COLMAP convention, pose cam_from_world (x_cam = R x_world + t)."""
    name: str
    K: np.ndarray
    width: int
    height: int
    R: np.ndarray
    t: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def camera(self) -> dict:
        K = self.K
        return {"model": "PINHOLE", "width": int(self.width), "height": int(self.height),
                "params": np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64)}

    @property
    def qvec(self) -> np.ndarray:
        from ..utils.poses import rotmat_to_qvec
        return rotmat_to_qvec(self.R)


def orbit_views(n: int, radius: float = 6.0, height: float = 1.8, arc_deg: float = 90.0,
                target=(0.0, 0.0, 0.8), width: int = 320, height_px: int = 240,
                fov_deg: float = 60.0, jitter: float = 0.0, seed: int = 0,
                prefix: str = "view", ext: str = ".png") -> list[View]:
    """``n`` views on a horizontal arc of ``arc_deg`` degrees (centred on the -y axis) at
    ``radius`` from the origin and ``height`` above ground, all looking at ``target``.
    ``jitter`` (metres) perturbs centres and targets (seeded) for less regular layouts."""
    rng = np.random.default_rng(seed)
    K = intrinsics(width, height_px, fov_deg)
    angles = np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, n)) if n > 1 else np.zeros(1)
    views = []
    for i, a in enumerate(angles):
        c = np.array([radius * np.sin(a), -radius * np.cos(a), height])
        tg = np.asarray(target, np.float64).copy()
        if jitter > 0:
            c += rng.normal(0, jitter, 3)
            tg += rng.normal(0, jitter, 3)
        R, t = look_at(c, tg)
        views.append(View(f"{prefix}{i:03d}{ext}", K.copy(), width, height_px, R, t))
    return views


def random_views(n: int, seed: int = 0, width: int = 320, height_px: int = 240,
                 radius=(4.0, 6.5), height=(0.8, 3.0), fov_deg=(45.0, 75.0),
                 max_roll_deg: float = 15.0, arc_deg: float = 150.0, target_spread: float = 1.0,
                 prefix: str = "rand", ext: str = ".png") -> list[View]:
    """``n`` random views (seeded) for training-style pair sampling: centres at a random
    ``radius`` / ``height`` within an arc of ``arc_deg`` around -y, looking at random targets
    near the scene centre, random field of view and in-plane roll up to ``max_roll_deg``."""
    rng = np.random.default_rng(seed)
    views = []
    for i in range(n):
        a = np.deg2rad(rng.uniform(-arc_deg / 2, arc_deg / 2))
        r = rng.uniform(*radius)
        c = np.array([r * np.sin(a), -r * np.cos(a), rng.uniform(*height)])
        target = np.array([0.0, 0.0, 0.8]) + rng.normal(0, target_spread, 3) * [1, 1, 0.4]
        R, t = look_at(c, target)
        roll = np.deg2rad(rng.uniform(-max_roll_deg, max_roll_deg))
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0],
                       [0, 0, 1]])
        K = intrinsics(width, height_px, rng.uniform(*fov_deg))
        views.append(View(f"{prefix}{i:03d}{ext}", K, width, height_px, Rz @ R, Rz @ t))
    return views


def project(X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """World points (N,3) -> (xy (N,2) hloc-convention pixels, z (N,) camera depth)."""
    Xc = np.asarray(X, np.float64) @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[:, :2] / z[:, None]
    return colmap_to_hloc(uv), z


def backproject(xy: np.ndarray, z: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """hloc-convention pixels (N,2) with camera z-depth (N,) -> world points (N,3)."""
    uv = hloc_to_colmap(xy)
    rays = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T
    Xc = rays * np.asarray(z, np.float64)[:, None]
    return (Xc - t) @ R  # R^T (Xc - t)


# ----------------------------------------------------------------------------- textures
def _noise(rng, h, w, channels=3, octaves=(2, 4, 8, 16, 32, 64, 128), decay=0.75):
    """Multi-scale value noise (pink-ish), float32 in roughly [-1, 1]."""
    out = np.zeros((h, w, channels), np.float32)
    total = 0.0
    for i, cells in enumerate(octaves):
        gh = max(2, int(round(cells * h / max(h, w))))
        gw = max(2, int(round(cells * w / max(h, w))))
        grid = rng.uniform(-1, 1, (gh, gw, channels)).astype(np.float32)
        up = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        if up.ndim == 2:
            up = up[:, :, None]
        amp = decay ** i
        out += amp * up
        total += amp
    return out / total


def make_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A photo-like procedural texture: (height, width, 3) uint8 RGB."""
    h, w = int(height), int(width)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # colour gradient between two random colours along a random direction
    c0, c1 = rng.uniform(40, 215, 3), rng.uniform(40, 215, 3)
    ang = rng.uniform(0, 2 * np.pi)
    s = (np.cos(ang) * xx / w + np.sin(ang) * yy / h)
    s = (s - s.min()) / max(1e-6, s.max() - s.min())
    tex = (c0[None, None] * (1 - s[..., None]) + c1[None, None] * s[..., None]).astype(np.float32)
    # multi-scale coloured + luminance noise
    tex += 45 * _noise(rng, h, w, 3)
    tex += 35 * _noise(rng, h, w, 1, octaves=(16, 48, 128, 256), decay=0.9)
    # optional structured layer: bricks / windows / stripes
    kind = rng.integers(0, 3)
    if kind == 0:  # bricks with mortar joints
        bh = int(rng.integers(12, 28))
        bw = int(bh * rng.uniform(1.8, 3.0))
        mask = np.zeros((h, w), np.uint8)
        for r in range(0, h, bh):
            off = (r // bh) % 2 * bw // 2
            cv2.line(mask, (0, r), (w - 1, r), 255, 2)
            for cx in range(-off, w, bw):
                cv2.line(mask, (cx, r), (cx, min(h - 1, r + bh)), 255, 2)
        tex[mask > 0] = rng.uniform(120, 220) + 10 * rng.standard_normal((int((mask > 0).sum()), 1))
    elif kind == 1:  # windows / panels
        for _ in range(int(rng.integers(4, 12))):
            x0, y0 = int(rng.integers(0, w - 20)), int(rng.integers(0, h - 20))
            x1 = min(w - 1, x0 + int(rng.integers(15, max(16, w // 4))))
            y1 = min(h - 1, y0 + int(rng.integers(15, max(16, h // 4))))
            col = tuple(float(v) for v in rng.uniform(0, 255, 3))
            cv2.rectangle(tex, (x0, y0), (x1, y1), col, -1)
            cv2.rectangle(tex, (x0, y0), (x1, y1), (20.0, 20.0, 20.0), int(rng.integers(1, 4)))
    # blobs
    for _ in range(int(rng.integers(15, 40))):
        center = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, max(4, w // 10))), int(rng.integers(3, max(4, h // 10))))
        col = tuple(float(v) for v in rng.uniform(0, 255, 3))
        cv2.ellipse(tex, center, axes, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
    # lines and strokes
    for _ in range(int(rng.integers(10, 30))):
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(p0[0] + rng.normal(0, w / 4)), int(p0[1] + rng.normal(0, h / 4)))
        col = tuple(float(v) for v in rng.uniform(0, 255, 3))
        cv2.line(tex, p0, p1, col, int(rng.integers(1, 4)), cv2.LINE_AA)
    # fine grain so that every texel region has some gradient
    tex += 12 * rng.standard_normal((h, w, 1)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.7)
    return np.clip(tex, 0, 255).astype(np.uint8)


def _sample(tex: np.ndarray, x: np.ndarray, y: np.ndarray, cols: int = 1024) -> np.ndarray:
    """Bilinear samples (N,3) float32 of ``tex`` at texel coordinates (centres at integers);
    the maps are laid out as (ceil(N/cols), cols) because cv2.remap caps map sizes."""
    n = len(x)
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1, 3)[:n].astype(np.float32)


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
            samples = _sample(tex, uv[idx, 0] * tw - 0.5, uv[idx, 1] * th - 0.5)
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
def photo_texture(rng: np.random.Generator, photos: Sequence[np.ndarray], width: int, height: int) -> np.ndarray:
    """A (height, width, 3) uint8 texture cut from a random photo: a random crop of the texture's
    aspect ratio (at least a quarter of the photo's short side), area-resized, random flip."""
    photo = photos[int(rng.integers(len(photos)))]
    if photo.ndim == 2:
        photo = np.repeat(photo[:, :, None], 3, axis=2)
    ph, pw = photo.shape[:2]
    aspect = width / height
    ch = rng.uniform(0.25, 1.0) * min(ph, pw / aspect)
    cw = ch * aspect
    x0, y0 = rng.uniform(0, pw - cw), rng.uniform(0, ph - ch)
    crop = photo[int(y0): int(y0 + ch), int(x0): int(x0 + cw)]
    interp = cv2.INTER_AREA if crop.shape[1] > width else cv2.INTER_LINEAR
    tex = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=interp)
    if rng.random() < 0.5:
        tex = tex[:, ::-1]
    return np.ascontiguousarray(tex.astype(np.uint8))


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
