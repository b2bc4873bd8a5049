"""Real multi-view training pairs (train.multiview) and their sparse supervision: crops keep
exact correspondences (checked against the synthetic scene's poses), the 1/8 and fine ground
truth of sparse points, and the trainer runs on them."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from casp_hloc import colmap
from casp_hloc.conf import merge
from casp_hloc.synthetic import make_scene, orbit_views
from casp_hloc.train import supervision
from casp_hloc.train.multiview import TrackPairs, pair_correspondences
from casp_hloc.train.trainer import default_conf, main
from casp_hloc.utils.image import write_image
from casp_hloc.weights import load_checkpoint


@pytest.fixture(scope="module")
def synthetic_set(tmp_path_factory):
    """A rendered scene, its views' images and a COLMAP model of its exact tracks."""
    root = tmp_path_factory.mktemp("mv")
    scene = make_scene(seed=2)
    views = orbit_views(5, radius=6.0, arc_deg=40, width=320, height_px=240)
    for v in views:
        write_image(root / "images" / v.name, scene.render_view(v)[0], rgb=True)
    tracks = scene.make_tracks(views, num_points=1500, seed=1)
    cams = {i + 1: {"model": "PINHOLE", "width": v.width, "height": v.height,
                    "params": [v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]]} for i, v in enumerate(views)}
    images = [colmap.ImageData(i + 1, v.name, i + 1, v.R, v.t, tracks.keypoints[i].astype(np.float64),
                               tracks.point_ids[i]) for i, v in enumerate(views)]
    model, _ = colmap.write_model_with_points(root / "sfm", cams, images, tracks.points3D)
    return root, views, model


def _original(pts, crop):
    """Network pixels back to original-image pixels (the sample's crop record)."""
    sx, sy, ox, oy = crop
    return (np.asarray(pts) + [ox, oy] + 0.5) / [sx, sy] - 0.5


def _sampson(x0, x1, v0, v1):
    """Sampson distance (px^2) of hloc-convention points under the views' exact geometry (K is
    in COLMAP's convention, pixel centres at +0.5)."""
    x0, x1 = np.asarray(x0) + 0.5, np.asarray(x1) + 0.5
    R = v1.R @ v0.R.T
    t = v1.t - R @ v0.t
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    F = np.linalg.inv(v1.K).T @ E @ np.linalg.inv(v0.K)
    h0, h1 = np.c_[x0, np.ones(len(x0))], np.c_[x1, np.ones(len(x1))]
    Fx0, Ftx1 = h0 @ F.T, h1 @ F
    num = np.sum(h1 * Fx0, 1) ** 2
    return num / (Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)


def test_pairs_and_crops_keep_exact_correspondences(synthetic_set):
    root, views, model = synthetic_set
    pairs = pair_correspondences(model, max_error=1.0, min_shared=50)
    assert len(pairs) >= 4 and all(len(p[2]) >= 50 for p in pairs)
    by_name = {v.name: v for v in views}
    ds = TrackPairs({"sets": [[str(model), str(root / "images")]], "long_side": (300, 600),
                     "min_in_crop": 16}, size=(128, 96), length=20)
    assert len(ds) == 20
    n_checked = 0
    for k in range(len(ds)):
        s = ds[k]
        assert s["kind"] == "sparse" and s["image0"].shape == (1, 96, 128)
        p0, p1 = s["pts0"].numpy(), s["pts1"].numpy()
        assert len(p0) == len(p1) and ((p0 > -0.5) & (p0 < [127.5, 95.5])).all()
        v0, v1 = (by_name[n.rsplit("/", 1)[-1]] for n in s["names"])
        x0, x1 = _original(p0, s["crop0"]), _original(p1, s["crop1"])
        # exact projections of the same 3D points: epipolar error ~0 in the original images
        assert np.sqrt(_sampson(x0, x1, v0, v1)).max() < 1e-3
        n_checked += len(p0)
    assert n_checked > 20 * 16 // 2
    # deterministic per index
    np.testing.assert_array_equal(ds[3]["pts0"].numpy(), ds[3]["pts0"].numpy())
    with pytest.raises(ValueError, match="No image pair shares 100000"):
        TrackPairs({"sets": [[str(model), str(root / "images")]], "min_shared": 100000})


def test_sparse_coarse_and_fine_ground_truth():
    # two points in token (2, 3) of image 0 (the nearer one wins), one more elsewhere
    s = {"kind": "sparse",
         "pts0": np.array([[16.4, 24.2], [17.9, 21.0], [40.0, 8.0]]),
         "pts1": np.array([[30.1, 10.6], [33.0, 12.0], [5.2, 40.3]])}
    i, j, k = supervision.sparse_coarse_matches(s, h8=8, w8=8)
    assert k.tolist() == [0, 2] and i.tolist() == [3 * 8 + 2, 1 * 8 + 5]
    assert j.tolist() == [1 * 8 + 4, 5 * 8 + 1]
    q, t = supervision.sparse_fine_targets(s, i, j, k, w8=8)
    assert (t >= 0).sum(1).tolist() == [1, 1]  # one fine position per correspondence
    a = int(np.flatnonzero(t[0] >= 0)[0])
    g = supervision.FINE_GRID[a]
    np.testing.assert_allclose([16, 24] + g, [16.5, 24.5])  # the grid point nearest (16.4, 24.2)
    np.testing.assert_allclose(q[0, a], [30.1, 10.6] + ([16.5, 24.5] - np.array([16.4, 24.2])), atol=1e-6)
    gx, gy = np.floor(q[0, a] - [32, 8] + 4).astype(int)
    assert t[0, a] == gy * 8 + gx
    # a batch mixing a sparse and a homography sample
    h = {"kind": "homography", "H_0to1": np.eye(3), "image0": torch.zeros(1, 64, 64),
         "image1": torch.zeros(1, 64, 64)}
    spv = supervision.build([s, h], (64, 64), max_fine=8)
    assert (spv["gt8"][0] == 0).sum() == 2 and (spv["gt8"][0] == 1).sum() == 64
    assert spv["fine_target"].shape == (2 + 8, 64)


def test_trainer_runs_on_multiview_pairs(synthetic_set, tmp_path):
    root, _, model = synthetic_set
    conf = merge(default_conf, {
        "dataset": "homography", "homography": {"size": (128, 96)}, "mix_multiview": 1.0,
        "multiview": {"sets": [[str(model), str(root / "images")]], "long_side": (300, 600)},
        "pairs_per_photo": 2, "warmup_steps": 1, "lr": 1e-4, "max_fine": 16,
        "checkpoint_every_s": 1e9, "log_every": 1})
    photos = tmp_path / "photos"
    write_image(photos / "a.png", (np.random.default_rng(0).random((160, 200)) * 255).astype(np.uint8))
    ckpt = main(conf, photos, tmp_path / "run", max_steps=2, num_threads=1)
    log = [__import__("json").loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 2 and all(np.isfinite(r["loss"]) and r["n_gt8"] > 0 for r in log)
    assert load_checkpoint(tmp_path / "run" / "latest_fp16.pth")[1]["train_size"] == 128
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["step"] == 2
