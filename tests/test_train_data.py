"""Ground truth of the training datasets and the supervision built from it."""
from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest
import torch

from casp_hloc.train import supervision
from casp_hloc.train.data import HomographyPairs, MegaDepthPairs, warp_points


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Procedural multi-scale texture, uint8 (H, W)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (4, 16, 64):
        n = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC) / s ** 0.5
    img = (img - img.min()) / (img.max() - img.min())
    return np.round(img * 255).astype(np.uint8)


@pytest.fixture
def photo_dir(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    # smooth textures: resampling at different scales then agrees to ~1 grey level
    cv2.imwrite(str(d / "a.png"), cv2.GaussianBlur(texture(313, 471, 1), (0, 0), 3))
    cv2.imwrite(str(d / "b.png"), cv2.GaussianBlur(texture(400, 300, 2), (0, 0), 3))
    return d


def homography_sample(H, size=(128, 96)):
    w, h = size
    return {"image0": torch.zeros(1, h, w), "image1": torch.zeros(1, h, w), "kind": "homography",
            "H_0to1": torch.tensor(H, dtype=torch.float64), "name": "synthetic"}


def test_homography_pairs_ground_truth(photo_dir):
    ds = HomographyPairs(photo_dir, {"size": (128, 96), "photometric": False}, length=6)
    assert len(ds) == 6
    checked = 0
    for k in range(len(ds)):
        s = ds[k]
        assert s["image0"].shape == (1, 96, 128) and s["image1"].shape == (1, 96, 128)
        im0, im1 = s["image0"][0].numpy(), s["image1"][0].numpy()
        H = s["H_0to1"].numpy()
        # every image-1 pixel of the photo region is the H-warp of image 0 (pixel centres at integers)
        warped = cv2.warpPerspective(im0, H, (128, 96), flags=cv2.INTER_LINEAR)
        cover = cv2.warpPerspective(s["mask0"].numpy().astype(np.float32), H, (128, 96)) > 0.999
        region = cover & s["mask1"].numpy()
        region = cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if region.sum() < 200:
            continue
        assert np.abs(warped - im1)[region].mean() < 0.008  # a 1-px error of H gives 0.01-0.03
        # warp_points agrees with H and refuses points outside the photo content
        ys, xs = np.nonzero(s["mask0"].numpy())
        pts = np.stack([xs, ys], 1)[::37].astype(np.float64)
        q, ok = warp_points(s, pts)
        p = np.c_[pts, np.ones(len(pts))] @ H.T
        np.testing.assert_allclose(q[ok], p[ok, :2] / p[ok, 2:], atol=1e-9)
        assert s["mask1"].numpy()[np.round(q[ok, 1]).astype(int), np.round(q[ok, 0]).astype(int)].all()
        checked += 1
    assert checked >= 3
    # deterministic sampling
    np.testing.assert_array_equal(ds[2]["image1"].numpy(), ds[2]["image1"].numpy())


def test_minification_and_antialiasing():
    from casp_hloc.train.data import antialiased, minification

    a = np.diag([3.0, 3.0, 1.0])  # canvas -> photo: 3 photo px per canvas px
    assert minification(a, (64, 48)) == pytest.approx(3.0)
    assert minification(np.linalg.inv(a), (64, 48)) == pytest.approx(1 / 3)
    # a 1-px checkerboard minified 3x: plain bilinear sampling aliases it into a strong pattern,
    # the pre-filtered photo gives (nearly) flat grey
    yy, xx = np.mgrid[:300, :300]
    photo = ((xx + yy) % 2).astype(np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    a = np.array([[3.1, 0, 0.3], [0, 3.1, 0.7], [0, 0, 1]])
    plain = cv2.warpPerspective(photo, a, (64, 48), flags=flags)
    filtered = cv2.warpPerspective(antialiased(photo, minification(a, (64, 48))), a, (64, 48), flags=flags)
    assert plain.std() > 0.1 and filtered.std() < 0.2 * plain.std()
    assert antialiased(photo, 0.8) is photo


def test_homography_pairs_bad_inputs(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="No images"):
        HomographyPairs(tmp_path / "empty")
    (tmp_path / "one").mkdir()
    cv2.imwrite(str(tmp_path / "one" / "x.png"), texture(64, 64))
    with pytest.raises(ValueError, match="multiples of 32"):
        HomographyPairs(tmp_path / "one", {"size": (100, 96)})


def test_coarse_and_fine_supervision_translation():
    w8, h8 = 16, 12
    s = homography_sample([[1, 0, 8], [0, 1, 16], [0, 0, 1]])
    i, j = supervision.coarse_matches(s, h8, w8)
    # token (r, c) -> (r + 2, c + 1), all those landing inside image 1
    rr, cc = i // w8, i % w8
    np.testing.assert_array_equal(j, (rr + 2) * w8 + cc + 1)
    assert len(i) == (h8 - 2) * (w8 - 1)
    # fine targets: the grid maps onto itself (offsets are whole tokens)
    q, t = supervision.fine_targets(s, i, j, w8)
    np.testing.assert_array_equal(t, np.tile(np.arange(64), (len(i), 1)))
    # sub-token shift of +1 px in x: grid column shifts by one, the last column leaves the window
    s2 = homography_sample([[1, 0, 9], [0, 1, 16], [0, 0, 1]])
    q2, t2 = supervision.fine_targets(s2, i, j, w8)
    a = np.arange(64)
    expect = np.where(a % 8 < 7, a + 1, -1)
    keep = (i % w8) + 1 < w8 - 1  # image-1 column stays inside the image for the whole window
    np.testing.assert_array_equal(t2[keep], np.tile(expect, (keep.sum(), 1)))
    np.testing.assert_allclose(q2[0, 0], [8 * (i[0] % w8) - 3.5 + 9, 8 * (i[0] // w8) - 3.5 + 16])


def test_supervision_build_scale_change():
    # zoom x2 around the origin: many-to-one at 1/8 is resolved to one-to-one by the mutual check
    s = homography_sample([[2, 0, 0], [0, 2, 0], [0, 0, 1]], size=(128, 128))
    spv = supervision.build([s, homography_sample(np.eye(3), size=(128, 128))], (128, 128), max_fine=50)
    g8 = spv["gt8"].numpy()
    for b in (0, 1):
        i, j = g8[1, g8[0] == b], g8[2, g8[0] == b]
        assert len(np.unique(i)) == len(i) and len(np.unique(j)) == len(j)  # one-to-one
    b1 = g8[:, g8[0] == 1]
    np.testing.assert_array_equal(b1[1], b1[2])  # identity
    assert b1.shape[1] == 16 * 16
    i0, j0 = g8[1, g8[0] == 0], g8[2, g8[0] == 0]
    np.testing.assert_array_equal(j0 % 16, 2 * (i0 % 16))
    # 1/16 one-to-many = max pooling of the 1/8 matrix
    w8 = 16
    g16 = spv["gt16"].numpy()
    expect = {(b, supervision.to_16(np.int64(i), w8), supervision.to_16(np.int64(j), w8)) for b, i, j in g8.T}
    assert {tuple(x) for x in g16.T} == expect
    # priors point to a GT 1/16 token; injected index sets are consistent
    pri = spv["spv_prior0to1"].numpy()
    assert pri.shape == (2, 64, 4)
    for b, k, t in zip(*np.nonzero(pri >= 0)):
        assert (b, k, pri[b, k, t]) in expect
    # every one-to-many 1/16 pair is a prior, each once, slots filled from the first
    assert {(b, k, pri[b, k, t]) for b, k, t in zip(*np.nonzero(pri >= 0))} == expect
    assert not ((pri[..., 1:] >= 0) & (pri[..., :-1] < 0)).any()
    np.testing.assert_array_equal(pri[1, :, 0], np.arange(64))
    assert (pri[1, :, 1:] == -1).all()
    ci = spv["spv_coarse_indices"].numpy()
    assert ci.shape[1] == 100 and spv["fine_target"].shape == (100, 64) and spv["fine_warp"].shape == (100, 64, 2)
    assert {tuple(x) for x in ci.T} <= {tuple(x) for x in g8.T}
    assert (np.diff(ci[0]) >= 0).all()


def test_supervision_no_overlap():
    s = homography_sample([[1, 0, 1000], [0, 1, 0], [0, 0, 1]])
    spv = supervision.build([s], (128, 96))
    assert spv["gt8"].shape == (3, 0) and spv["gt16"].shape == (3, 0)
    assert spv["spv_coarse_indices"].shape == (3, 0) and spv["fine_target"].shape == (0, 64)
    assert (spv["spv_prior0to1"] == -1).all()


# ----------------------------------------------------------------------------- MegaDepth layout
def make_megadepth(root, occlude=False):
    """Two cameras in front of a textured plane z = 5 (camera-0 frame), camera 1 shifted by 0.5 in x.
    Written in the LoFTR layout: scene-info npz + images + depth h5 (original size 200x150)."""
    W, H = 200, 150
    K = np.array([[180.0, 0, 99.5], [0, 180.0, 74.5], [0, 0, 1]])
    t = np.array([0.5, 0.0, 0.0])
    P0, P1 = np.eye(4), np.eye(4)
    P1[:3, 3] = t  # world-to-camera: X1 = X0 + t
    tex = texture(400, 600, 3)

    def render(P):  # image of the plane: pixel -> world point -> texture lookup
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        cam_t = P[:3, 3]
        lam = (5.0 + cam_t[2]) / rays[..., 2]
        Xc = rays * lam[..., None]
        Xw = Xc - cam_t
        u = (Xw[..., 0] * 60 + 300).astype(np.float32)
        v = (Xw[..., 1] * 60 + 200).astype(np.float32)
        return cv2.remap(tex, u, v, cv2.INTER_LINEAR), Xc[..., 2].astype(np.float32)

    (root / "Undistorted_SfM/0001/images").mkdir(parents=True)
    (root / "phoenix/0001/depths").mkdir(parents=True)
    paths, dpaths = [], []
    for k, P in enumerate((P0, P1)):
        img, depth = render(P)
        if occlude and k == 1:
            depth[:, 100:] = 2.0  # something in front of the plane in the right half of image 1
        ip, dp = f"Undistorted_SfM/0001/images/{k}.jpg", f"phoenix/0001/depths/{k}.h5"
        cv2.imwrite(str(root / ip), img)
        with h5py.File(root / dp, "w") as f:
            f["depth"] = depth
        paths.append(ip)
        dpaths.append(dp)
    info_dir = root / "scene_info"
    info_dir.mkdir()
    pair_infos = np.empty(1, dtype=object)
    pair_infos[0] = ((0, 1), 0.8, None)
    np.savez(info_dir / "0001.npz", image_paths=np.array(paths, dtype=object),
             depth_paths=np.array(dpaths, dtype=object), intrinsics=np.stack([K, K]),
             poses=np.stack([P0, P1]), pair_infos=pair_infos)
    return info_dir, K, t


@pytest.mark.parametrize("occlude", [False, True])
def test_megadepth_ground_truth(tmp_path, occlude):
    info_dir, K, t = make_megadepth(tmp_path, occlude)
    ds = MegaDepthPairs(tmp_path, info_dir, size=(128, 96), min_overlap=0.1)
    assert len(ds) == 1
    s = ds[0]
    assert s["image0"].shape == (1, 96, 128)
    scale = 128 / 200  # both sides scale by 0.64 -> 128 x 96
    rng = np.random.default_rng(0)
    pts = rng.uniform([2, 2], [120, 90], (300, 2))
    q, ok = warp_points(s, pts)
    # analytic: original pixel p -> X = 5 K^-1 p -> X + t -> K (X + t) / 5, through the resize rule
    orig = (pts + 0.5) / scale - 0.5
    X = 5.0 * (np.c_[orig, np.ones(len(pts))] @ np.linalg.inv(K).T) + t
    p1 = X @ K.T
    expect = (p1[:, :2] / p1[:, 2:] + 0.5) * scale - 0.5
    inside = (expect[:, 0] < 127) & (expect[:, 1] < 95)
    if occlude:
        inside &= expect[:, 0] < 100 * scale - 1  # depth check rejects the occluded half
        assert not ok[expect[:, 0] > 100 * scale + 1].any()
    assert ok[inside].mean() > 0.97
    np.testing.assert_allclose(q[ok], expect[ok], atol=1e-6)
    # the image content agrees with the ground truth too (image 1 sampled at the warp)
    im0, im1 = s["image0"][0].numpy(), s["image1"][0].numpy()
    sel = ok & (pts[:, 0] > 4) & (pts[:, 1] > 4) & (pts[:, 0] < 118) & (pts[:, 1] < 88)
    v0 = cv2.remap(im0, pts[sel, :1].astype(np.float32), pts[sel, 1:].astype(np.float32), cv2.INTER_LINEAR)
    v1 = cv2.remap(im1, q[sel, :1].astype(np.float32), q[sel, 1:].astype(np.float32), cv2.INTER_LINEAR)
    assert np.abs(v0 - v1).mean() < 0.03
    # and the 1/8 supervision is the analytic 8-px-ish shift
    spv = supervision.build([s], ds.size)
    assert spv["gt8"].shape[1] > (30 if occlude else 80)


def test_megadepth_bad_layout(tmp_path):
    (tmp_path / "info").mkdir()
    with pytest.raises(ValueError, match="No scene-info"):
        MegaDepthPairs(tmp_path, tmp_path / "info")
    np.savez(tmp_path / "info" / "x.npz", image_paths=np.array(["a"]))
    with pytest.raises(ValueError, match="lacks 'depth_paths'"):
        MegaDepthPairs(tmp_path, tmp_path / "info")


def test_synthetic_scene_pairs_match_generator():
    from casp_hloc.train.data import SyntheticScenePairs

    ds = SyntheticScenePairs(size=(128, 96), num_scenes=1, views_per_scene=3, photometric_aug=False)
    assert len(ds) == 6
    s = ds[0]
    assert s["kind"] == "depth" and s["image0"].shape == (1, 96, 128)
    k, a, b = ds.pairs[0]
    scene, va, vb = ds.scenes[k], ds.views[k][a], ds.views[k][b]
    # the generator's exact (ray-cast) correspondences, hloc convention
    kp0, kp1 = scene.correspondences(va, s["depth0"].numpy(), vb)
    assert len(kp0) > 50
    q, ok = warp_points(s, kp0)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(q[ok], kp1[ok], atol=1e-3)
    assert supervision.build([s], ds.size)["gt8"].shape[1] > 10
