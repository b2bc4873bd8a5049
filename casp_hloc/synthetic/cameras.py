"""Pinhole cameras of the synthetic scenes: intrinsics in COLMAP's pixel convention, look-at
poses, orbits and random viewpoints, exact projection and back-projection (hloc convention)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..utils.pixels import colmap_to_hloc, hloc_to_colmap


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
