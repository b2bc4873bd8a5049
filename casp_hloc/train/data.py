"""Training datasets: image pairs with dense ground truth behind one interface.

Every dataset returns samples with ``image0``/``image1`` ((1, H, W) float32 in [0, 1], both the same
size, sides multiples of 32) and a ground-truth *warp* that maps image-0 pixels to image-1 pixels
(:func:`warp_points`). All coordinates are network-input pixels with pixel centres at integers
(OpenCV / hloc convention, see :mod:`casp_hloc.utils.pixels`).

Datasets: :class:`HomographyPairs` (synthetic warps of any photo folder), :class:`MegaDepthPairs`
(LoFTR-style preprocessed MegaDepth), :class:`SyntheticScenePairs` (rendered 3D scenes). Two warp
kinds exist:

- ``"homography"``: ``H_0to1`` (3, 3), p1 ~ H_0to1 @ [p0, 1], with optional ``mask0``/``mask1``
  (H, W) bool marking pixels with content (correspondences elsewhere are invalid);
- ``"depth"``: ``depth0``/``depth1`` (H, W) (0 = unknown), ``K0``/``K1`` (3, 3) and ``T_0to1`` (4, 4)
  (X1 = R X0 + t), checked for depth consistency in image 1.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from ..utils.image import IMAGE_EXTENSIONS, read_image, to_gray_float
from ..utils.pixels import colmap_to_hloc_matrix, scaling_matrix

logger = logging.getLogger("casp_hloc")

homography_defaults = {
    "size": (256, 256),  # (W, H) of both network inputs, multiples of 32
    "scale_range": (0.5, 2.0),  # relative scale of image 1 w.r.t. image 0 (log-uniform)
    "rotation_deg": 45.0,  # uniform in [-r, r] for image 1 (relative to image 0)
    "rotation_wide_prob": 0.1,  # with this probability rotation is drawn in [-180, 180]
    "perspective": 0.35,  # max corner displacement of image 1 (fraction of the crop size)
    "perspective0": 0.1,  # same for image 0 (mild)
    "photo_min_side": (0.6, 1.0),  # crop of image 0 covers this fraction of the photo's short side
    "photometric": True,
    "dark_prob": 0.15,  # strong darkening (day-night) per image
    "antialias": True,  # Gaussian pre-filter of the photo by each crop's minification (no aliasing)
    "seed": 0,
}


def minification(a: np.ndarray, size: tuple[int, int]) -> float:
    """Photo pixels per canvas pixel (sqrt of the Jacobian determinant) of the canvas-to-photo
    homography ``a`` at the canvas centre."""
    w, h = size
    c = np.array([[w / 2 - 0.5, h / 2 - 0.5], [w / 2 + 0.5, h / 2 - 0.5], [w / 2 - 0.5, h / 2 + 0.5]])
    q = cv2.perspectiveTransform(c[None], a)[0]
    jac = np.stack([q[1] - q[0], q[2] - q[0]], 1)
    return float(np.sqrt(abs(np.linalg.det(jac))))


def antialiased(photo: np.ndarray, m: float) -> np.ndarray:
    """``photo`` low-passed for a minification by ``m`` (sigma = 0.5 sqrt(m^2 - 1) photo pixels,
    none when m <= 1)."""
    if m <= 1.0:
        return photo
    return cv2.GaussianBlur(photo, (0, 0), 0.5 * math.sqrt(m * m - 1.0))


def _list_images(root: Path) -> list[Path]:
    files = sorted(p for p in Path(root).rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise ValueError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found under {root}")
    return files


def _check_size(size: Sequence[int]) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    if w % 32 or h % 32 or w <= 0 or h <= 0:
        raise ValueError(f"Training size must be positive multiples of 32, got {w}x{h}")
    return w, h


def photometric(image: np.ndarray, rng: np.random.Generator, dark_prob: float = 0.15) -> np.ndarray:
    """Random brightness/contrast/gamma/blur/noise and (sometimes) strong darkening of a float32
    [0, 1] gray image; geometry (and so the pixel convention) is unchanged."""
    img = image.astype(np.float32)
    if rng.random() < 0.5:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), float(rng.uniform(0.3, 1.5)))
    if rng.random() < 0.3:  # motion blur
        k = int(rng.choice([3, 5, 7]))
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2, :] = 1.0 / k
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        kernel /= max(kernel.sum(), 1e-6)
        img = cv2.filter2D(img, -1, kernel)
    contrast = float(rng.uniform(0.6, 1.4))
    brightness = float(rng.uniform(-0.2, 0.2))
    img = (img - 0.5) * contrast + 0.5 + brightness
    img = np.clip(img, 0.0, 1.0)
    gamma = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    img = img ** gamma
    if rng.random() < dark_prob:  # day-night: strong darkening, then sensor noise
        img = img * float(rng.uniform(0.05, 0.3))
        img = img + rng.normal(0.0, float(rng.uniform(0.005, 0.03)), img.shape).astype(np.float32)
    if rng.random() < 0.5:
        img = img + rng.normal(0.0, float(rng.uniform(0.0, 0.04)), img.shape).astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def sample_canvas_to_photo(size: tuple[int, int], centre: np.ndarray, side: float, scale: float,
                           theta: float, perspective: float, rng: np.random.Generator) -> np.ndarray:
    """Homography A (3, 3) mapping canvas pixels (centres at integers) to photo pixels: the canvas
    of ``size`` covers a square-ish photo region of ``side`` px (divided by ``scale``), rotated by
    ``theta`` and perspective-distorted by random corner shifts (fraction ``perspective``)."""
    w, h = size
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    cc = np.array([(w - 1) / 2, (h - 1) / 2])
    px_per_canvas = side / max(w, h) / scale
    shift = rng.uniform(-perspective, perspective, (4, 2)) * np.array([w, h])
    local = (corners - cc + shift) * px_per_canvas
    dst = local @ _rotation(theta).T + centre
    return cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


class PairDataset(torch.utils.data.Dataset):
    """Common interface: ``__getitem__`` -> dict with ``image0``, ``image1`` (1, H, W) float32,
    ``kind`` and the warp parameters read by :func:`warp_points`, plus ``name``."""

    size: tuple[int, int]


class HomographyPairs(PairDataset):
    """Synthetic homography pairs from a folder of photos.

    Both images are perspective crops of the same photo (image 0 mildly, image 1 strongly: scale,
    rotation, perspective), with independent photometric changes. Ground truth is
    ``H_0to1 = inv(A1) @ A0`` where ``A_k`` maps canvas k to the photo (pixel centres at integers).
    Sampling is a deterministic function of ``(seed, epoch, index)``.
    """

    def __init__(self, root: str | Path, conf: dict | None = None, length: int | None = None,
                 images: Sequence[str | Path] | None = None):
        from ..conf import merge

        self.conf = merge(homography_defaults, conf or {})
        self.size = _check_size(self.conf["size"])
        self.files = [Path(p) for p in images] if images is not None else _list_images(Path(root))
        self.length = int(length) if length is not None else len(self.files)
        self.epoch = 0
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.length

    def _photo(self, k: int) -> np.ndarray:
        if k not in self._cache:
            img = to_gray_float(read_image(self.files[k], grayscale=True))
            s = 1024 / max(img.shape)
            if s < 1:  # keep memory and resampling cost bounded
                img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                                 interpolation=cv2.INTER_AREA)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[k] = img
        return self._cache[k]

    def __getitem__(self, index: int) -> dict:
        c = self.conf
        rng = np.random.default_rng([int(c["seed"]), self.epoch, int(index)])
        k = int(index) % len(self.files)
        photo = self._photo(k)
        ph, pw = photo.shape
        w, h = self.size
        short = min(ph, pw)
        side = short * rng.uniform(*c["photo_min_side"])
        # image 0: a random crop region; image 1: same centre, other scale / rotation / perspective
        margin = side / 2
        centre = np.array([rng.uniform(min(margin, pw / 2), max(pw - margin, pw / 2)),
                           rng.uniform(min(margin, ph / 2), max(ph - margin, ph / 2))])
        theta0 = rng.uniform(-0.2, 0.2)
        a0 = sample_canvas_to_photo(self.size, centre, side, 1.0, theta0, c["perspective0"], rng)
        lo, hi = np.log(c["scale_range"][0]), np.log(c["scale_range"][1])
        scale = float(np.exp(rng.uniform(lo, hi)))
        r = math.radians(180.0 if rng.random() < c["rotation_wide_prob"] else c["rotation_deg"])
        theta1 = theta0 + rng.uniform(-r, r)
        # the shared centre moves a little so that the overlap is not always centred
        centre1 = centre + rng.uniform(-0.15, 0.15, 2) * side
        a1 = sample_canvas_to_photo(self.size, centre1, side, scale, theta1, c["perspective"], rng)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        src0 = antialiased(photo, minification(a0, self.size)) if c["antialias"] else photo
        src1 = antialiased(photo, minification(a1, self.size)) if c["antialias"] else photo
        img0 = cv2.warpPerspective(src0, a0, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        img1 = cv2.warpPerspective(src1, a1, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        ones = np.ones_like(photo)
        m0 = cv2.warpPerspective(ones, a0, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT) > 0.999
        m1 = cv2.warpPerspective(ones, a1, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT) > 0.999
        if c["photometric"]:
            img0 = photometric(img0, rng, c["dark_prob"])
            img1 = photometric(img1, rng, c["dark_prob"])
        if rng.random() < 0.5:  # swap roles so that either image may be the strongly warped one
            img0, img1, a0, a1, m0, m1 = img1, img0, a1, a0, m1, m0
        H = np.linalg.inv(a1) @ a0
        H = H / H[2, 2]
        return {
            "image0": torch.from_numpy(np.ascontiguousarray(img0))[None].float(),
            "image1": torch.from_numpy(np.ascontiguousarray(img1))[None].float(),
            "kind": "homography",
            "H_0to1": torch.from_numpy(H).double(),
            "mask0": torch.from_numpy(m0), "mask1": torch.from_numpy(m1),  # pixels that show the photo
            "name": f"{self.files[k].name}#{index}",
        }


class MegaDepthPairs(PairDataset):
    """MegaDepth in the LoFTR-style preprocessed layout.

    ``scene_info_dir/*.npz`` each hold ``image_paths``, ``depth_paths``, ``intrinsics`` (3, 3) per
    image, ``poses`` (4, 4) world-to-camera per image and ``pair_infos`` (a list/array of
    ``((idx0, idx1), overlap, ...)``); paths are relative to ``root``. Depth files are h5 with a
    ``"depth"`` dataset (0 = unknown). Images are resized (long side ``size`` max, aspect kept) and
    zero-padded/cropped to the fixed training size; K is scaled with the pixel-centre-correct rule
    (``x' = (x + 0.5) * s - 0.5``), so all ground truth is in network-input pixels.
    """

    def __init__(self, root: str | Path, scene_info_dir: str | Path, size: Sequence[int] = (320, 256),
                 min_overlap: float = 0.1, max_overlap: float = 1.0, max_pairs_per_scene: int | None = None,
                 seed: int = 0, photometric_aug: bool = False):
        self.root = Path(root)
        self.size = _check_size(size)
        self.seed = seed
        self.photometric_aug = photometric_aug
        self.scenes: list[dict] = []
        self.pairs: list[tuple[int, int, int]] = []
        files = sorted(Path(scene_info_dir).glob("*.npz"))
        if not files:
            raise ValueError(f"No scene-info .npz files in {scene_info_dir}")
        rng = np.random.default_rng(seed)
        for f in files:
            info = dict(np.load(f, allow_pickle=True))
            for key in ("image_paths", "depth_paths", "intrinsics", "poses", "pair_infos"):
                if key not in info:
                    raise ValueError(f"Scene info {f} lacks '{key}' (keys: {sorted(info)})")
            s = len(self.scenes)
            self.scenes.append(info | {"file": str(f)})
            pairs = []
            for entry in info["pair_infos"]:
                (i0, i1), overlap = entry[0], float(entry[1])
                if min_overlap <= overlap <= max_overlap:
                    pairs.append((s, int(i0), int(i1)))
            if max_pairs_per_scene is not None and len(pairs) > max_pairs_per_scene:
                pick = rng.choice(len(pairs), max_pairs_per_scene, replace=False)
                pairs = [pairs[p] for p in sorted(pick)]
            self.pairs.extend(pairs)
        if not self.pairs:
            raise ValueError(f"No pairs with overlap in [{min_overlap}, {max_overlap}] in {scene_info_dir}")

    def __len__(self) -> int:
        return len(self.pairs)

    def _load(self, scene: dict, idx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        import h5py

        img_path = self.root / str(scene["image_paths"][idx])
        dep_path = self.root / str(scene["depth_paths"][idx])
        img = to_gray_float(read_image(img_path, grayscale=True))
        if not dep_path.exists():
            raise FileNotFoundError(f"Depth file does not exist: {dep_path} (scene {scene['file']})")
        with h5py.File(dep_path, "r") as fd:
            if "depth" not in fd:
                raise ValueError(f"Depth file {dep_path} has no 'depth' dataset")
            depth = np.asarray(fd["depth"], np.float32)
        if depth.shape != img.shape:
            raise ValueError(f"Depth {dep_path} is {depth.shape[::-1]} but image {img_path} is {img.shape[::-1]}")
        K = np.asarray(scene["intrinsics"][idx], np.float64).reshape(3, 3)
        W, H = self.size
        s = min(W / img.shape[1], H / img.shape[0])
        nw, nh = max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))
        sx, sy = nw / img.shape[1], nh / img.shape[0]
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
        K = scaling_matrix(sx, sy) @ K
        out_img = np.zeros((H, W), np.float32)
        out_dep = np.zeros((H, W), np.float32)
        out_img[:nh, :nw] = img[:H, :W]
        out_dep[:nh, :nw] = depth[:H, :W]
        pose = np.asarray(scene["poses"][idx], np.float64).reshape(4, 4)
        return out_img, out_dep, K, pose

    def __getitem__(self, index: int) -> dict:
        s, i0, i1 = self.pairs[index]
        scene = self.scenes[s]
        img0, dep0, K0, P0 = self._load(scene, i0)
        img1, dep1, K1, P1 = self._load(scene, i1)
        if self.photometric_aug:
            rng = np.random.default_rng([self.seed, int(index)])
            img0, img1 = photometric(img0, rng, 0.0), photometric(img1, rng, 0.0)
        T = P1 @ np.linalg.inv(P0)
        return {
            "image0": torch.from_numpy(img0)[None],
            "image1": torch.from_numpy(img1)[None],
            "kind": "depth",
            "depth0": torch.from_numpy(dep0), "depth1": torch.from_numpy(dep1),
            "K0": torch.from_numpy(K0), "K1": torch.from_numpy(K1),
            "T_0to1": torch.from_numpy(T),
            "name": f"{Path(scene['file']).stem}:{i0}-{i1}",
        }


class SyntheticScenePairs(PairDataset):
    """Pairs of rendered views of procedural 3D scenes (:mod:`casp_hloc.synthetic`) with exact
    depth: real parallax and occlusions, ground truth of kind ``"depth"``.

    ``num_scenes`` scenes x ``views_per_scene`` random views (seeded), rendered lazily at the
    training size and cached; pair ``index`` picks two views of one scene. K is converted from the
    generator's COLMAP convention to pixel centres at integers (``cx - 0.5, cy - 0.5``).
    """

    def __init__(self, size: Sequence[int] = (256, 192), num_scenes: int = 4, views_per_scene: int = 12,
                 seed: int = 0, photometric_aug: bool = True, supersample: int = 1, length: int | None = None,
                 photo_dir: str | Path | None = None, max_photos: int = 64):
        from ..synthetic import make_scene, random_views

        self.size = _check_size(size)
        self.seed, self.photometric_aug, self.supersample = seed, photometric_aug, supersample
        w, h = self.size
        photos = None
        if photo_dir is not None:  # textures cut from real photos, a light direction per scene
            files = _list_images(Path(photo_dir))
            pick = np.random.default_rng(seed).permutation(len(files))[:max_photos]
            photos = [_bounded(read_image(files[i], grayscale=True), 768) for i in sorted(pick)]
        self.scenes = []
        for k in range(num_scenes):
            light = None
            if photos is not None:
                light = np.random.default_rng([seed, k, 7]).normal(0, 1, 3) * [1, 1, 0.5] + [0, 0, 0.8]
            self.scenes.append(make_scene(seed=seed + k, photos=photos, light=light))
        self.views = [random_views(views_per_scene, seed=seed + 1000 + k, width=w, height_px=h)
                      for k in range(num_scenes)]
        self.pairs = [(k, a, b) for k in range(num_scenes) for a in range(views_per_scene)
                      for b in range(views_per_scene) if a != b]
        self.length = len(self.pairs) if length is None else int(length)
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.length

    def _render(self, k: int, v: int) -> tuple[np.ndarray, np.ndarray]:
        if (k, v) not in self._cache:
            img, depth = self.scenes[k].render_view(self.views[k][v], self.supersample)
            self._cache[(k, v)] = (to_gray_float(img), depth.astype(np.float32))
        return self._cache[(k, v)]

    def __getitem__(self, index: int) -> dict:
        k, a, b = self.pairs[int(index) % len(self.pairs)]
        (img0, dep0), (img1, dep1) = self._render(k, a), self._render(k, b)
        va, vb = self.views[k][a], self.views[k][b]
        if self.photometric_aug:
            rng = np.random.default_rng([self.seed, int(index)])
            img0, img1 = photometric(img0, rng, 0.1), photometric(img1, rng, 0.1)
        to_hloc = colmap_to_hloc_matrix()
        T = np.eye(4)
        T[:3, :3] = vb.R @ va.R.T
        T[:3, 3] = vb.t - T[:3, :3] @ va.t
        return {
            "image0": torch.from_numpy(np.ascontiguousarray(img0))[None].float(),
            "image1": torch.from_numpy(np.ascontiguousarray(img1))[None].float(),
            "kind": "depth",
            "depth0": torch.from_numpy(dep0), "depth1": torch.from_numpy(dep1),
            "K0": torch.from_numpy(to_hloc @ va.K), "K1": torch.from_numpy(to_hloc @ vb.K),
            "T_0to1": torch.from_numpy(T),
            "name": f"synthetic{k}:{va.name}-{vb.name}",
        }


def _bounded(img: np.ndarray, max_side: int) -> np.ndarray:
    s = max_side / max(img.shape[:2])
    if s >= 1:
        return img
    return cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)


class MixedPairs(PairDataset):
    """Homography pairs with a fraction ``p`` of the items replaced by 3D scene pairs: item
    ``index`` comes from ``other`` when a hash of ``(seed, index)`` falls below ``p`` (a pure
    function of the index, so resumed and multi-worker runs see the same items)."""

    def __init__(self, base: PairDataset, other: PairDataset, p: float, seed: int = 0):
        if tuple(base.size) != tuple(other.size):
            raise ValueError(f"mixed datasets need one training size, got {base.size} and {other.size}")
        self.base, self.other, self.p, self.seed = base, other, float(p), int(seed)
        self.size = base.size

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        u = np.random.default_rng([self.seed, int(index), 99]).random()
        return self.other[int(index)] if u < self.p else self.base[int(index)]


def _sample_depth(depth: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear depth at sub-pixel points (pixel centres at integers); 0 where any of the 4
    neighbours is unknown (0) or outside the map."""
    h, w = depth.shape
    x, y = pts[:, 0], pts[:, 1]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    out = np.zeros(len(pts), np.float64)
    if not ok.any():
        return out
    xa, ya, fxa, fya = x0[ok], y0[ok], fx[ok], fy[ok]
    d00, d01 = depth[ya, xa], depth[ya, xa + 1]
    d10, d11 = depth[ya + 1, xa], depth[ya + 1, xa + 1]
    val = (d00 * (1 - fxa) * (1 - fya) + d01 * fxa * (1 - fya) + d10 * (1 - fxa) * fya + d11 * fxa * fya)
    valid = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    out[ok] = np.where(valid, val, 0.0)
    return out


def _mask_at(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    x = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, w - 1)
    y = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, h - 1)
    return mask[y, x]


def warp_points(sample: dict, pts0: np.ndarray, depth_tol: float = 0.2,
                inverse: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Map (N, 2) image-0 pixels to image-1 pixels (pixel centres at integers) with the sample's
    ground truth; returns ``(pts1 (N, 2) float64, valid (N,) bool)``. ``valid`` requires the point
    to land inside image 1 and, for depth, known depth at both ends that agrees within
    ``depth_tol`` (relative). ``inverse=True`` maps image 1 to image 0 instead."""
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    H_img, W_img = sample["image1" if not inverse else "image0"].shape[-2:]
    if sample["kind"] == "homography":
        H = np.asarray(sample["H_0to1"], np.float64)
        if inverse:
            H = np.linalg.inv(H)
        p = np.concatenate([pts0, np.ones((len(pts0), 1))], 1) @ H.T
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pts1 = p[:, :2] / z[:, None]
        valid = z > 1e-8
    elif sample["kind"] == "depth":
        d0, d1 = np.asarray(sample["depth0"]), np.asarray(sample["depth1"])
        K0, K1 = np.asarray(sample["K0"], np.float64), np.asarray(sample["K1"], np.float64)
        T = np.asarray(sample["T_0to1"], np.float64)
        if inverse:
            d0, d1, K0, K1, T = d1, d0, K1, K0, np.linalg.inv(T)
        z0 = _sample_depth(d0, pts0)
        rays = np.concatenate([pts0, np.ones((len(pts0), 1))], 1) @ np.linalg.inv(K0).T
        X1 = (rays * z0[:, None]) @ T[:3, :3].T + T[:3, 3]
        z = X1[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            p = X1 @ K1.T
            pts1 = p[:, :2] / p[:, 2:3]
        valid = (z0 > 0) & (z > 1e-6)
        zs = _sample_depth(d1, np.where(valid[:, None], pts1, -10.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            valid &= (zs > 0) & (np.abs(zs - z) < depth_tol * np.maximum(z, 1e-6))
    else:
        raise ValueError(f"Unknown ground-truth kind '{sample['kind']}' in sample {sample.get('name')}")
    valid &= np.isfinite(pts1).all(1)
    valid &= (pts1[:, 0] > -0.5) & (pts1[:, 1] > -0.5) & (pts1[:, 0] < W_img - 0.5) & (pts1[:, 1] < H_img - 0.5)
    if "mask0" in sample:  # optional (H, W) bool masks of pixels with content (e.g. inside the photo)
        m0, m1 = np.asarray(sample["mask0"]), np.asarray(sample["mask1"])
        if inverse:
            m0, m1 = m1, m0
        valid &= _mask_at(m0, pts0)
        valid &= _mask_at(m1, np.where(valid[:, None], pts1, 0.0))
    pts1 = np.where(valid[:, None], pts1, 0.0)
    return pts1, valid


def collate(samples: list[dict]) -> dict:
    """Stack images; keep the per-sample ground truth as a list under ``"samples"``."""
    return {
        "image0": torch.stack([s["image0"] for s in samples]),
        "image1": torch.stack([s["image1"] for s in samples]),
        "samples": samples,
    }
