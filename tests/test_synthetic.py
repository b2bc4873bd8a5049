"""The synthetic scene: exact geometry, photo-like texture, hloc pixel convention."""
import cv2
import numpy as np
import pytest

from casp_hloc.synthetic import (backproject, intrinsics, look_at, make_scene, orbit_views, project,
                                 random_views, write_images, write_tracks)
from casp_hloc.utils import h5


@pytest.fixture(scope="module")
def scene():
    return make_scene(seed=0)


@pytest.fixture(scope="module")
def views():
    return orbit_views(4, width=320, height_px=240)


def test_look_at_and_intrinsics_conventions():
    R, t = look_at((0, -5, 1), (0, 0, 1))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the target is straight ahead, world up (+z) is image up (-y)
    Xc = R @ np.array([0, 0, 1.0]) + t
    np.testing.assert_allclose(Xc, [0, 0, 5], atol=1e-12)
    assert (R @ np.array([0, 0, 1.0]))[1] < -0.99
    K = intrinsics(320, 240, 90)
    assert K[0, 0] == pytest.approx(160)
    # the principal point (COLMAP convention W/2, H/2) is pixel (W/2-0.5, H/2-0.5) in hloc's
    xy, z = project(np.array([[0, 0, 1.0]]), K, R, t)
    np.testing.assert_allclose(xy[0], [159.5, 119.5], atol=1e-9)
    with pytest.raises(ValueError):
        look_at((0, 0, 0), (0, 0, 1))


def test_project_backproject_roundtrip(views):
    rng = np.random.default_rng(0)
    v = views[1]
    xy = rng.uniform(0, 300, (50, 2))
    z = rng.uniform(1, 10, 50)
    X = backproject(xy, z, v.K, v.R, v.t)
    xy2, z2 = project(X, v.K, v.R, v.t)
    np.testing.assert_allclose(xy2, xy, atol=1e-9)
    np.testing.assert_allclose(z2, z, atol=1e-9)


def test_render_shapes_depth_and_determinism(scene, views):
    img, depth = scene.render_view(views[0], supersample=1)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert depth.shape == (240, 320) and depth.dtype == np.float32
    assert (depth == 0).any() and (depth > 0).mean() > 0.5  # some sky, mostly geometry
    assert img.std() > 20  # textured
    img2, depth2 = make_scene(seed=0).render_view(views[0], supersample=1)
    np.testing.assert_array_equal(img, img2)
    np.testing.assert_array_equal(depth, depth2)
    img3, _ = make_scene(seed=1).render_view(views[0], supersample=1)
    assert np.abs(img3.astype(int) - img).mean() > 10


def test_depth_is_exact(scene, views):
    v = views[2]
    _, depth = scene.render_view(v, supersample=1)
    ys, xs = np.nonzero(depth > 0)
    sel = np.random.default_rng(0).choice(len(xs), 300, replace=False)
    xy = np.stack([xs[sel], ys[sel]], 1).astype(np.float64)
    X = backproject(xy, depth[ys[sel], xs[sel]], v.K, v.R, v.t)
    # every back-projected pixel lies on one of the scene's quads (float32 depth precision)
    dist = np.min(np.stack([np.abs((X - q.origin) @ q.normal) for q in scene.quads]), 0)
    assert dist.max() < 1e-5 * depth.max()


def test_correspondences_are_photo_consistent(scene, views):
    img0, d0 = scene.render_view(views[0])
    img1, _ = scene.render_view(views[1])
    kp0, kp1 = scene.correspondences(views[0], d0, views[1], step=4)
    assert len(kp0) > 1000 and kp0.dtype == np.float32
    assert np.all((kp1 >= -0.5) & (kp1 <= [319.5, 239.5]))
    a = img0[kp0[:, 1].astype(int), kp0[:, 0].astype(int)].astype(float)
    b = cv2.remap(img1, kp1[:, :1], kp1[:, 1:], cv2.INTER_LINEAR).reshape(-1, 3).astype(float)
    assert np.median(np.abs(a - b)) < 6  # same surface point, same colour
    # a wrong shift of half a pixel is visibly worse (the convention matters)
    b_shift = cv2.remap(img1, kp1[:, :1] + 2.0, kp1[:, 1:], cv2.INTER_LINEAR).reshape(-1, 3)
    assert np.abs(a - b_shift).mean() > np.abs(a - b).mean() * 1.5


def test_sift_finds_texture(scene, views):
    img, _ = scene.render_view(views[0])
    kps = cv2.SIFT_create().detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
    assert len(kps) > 150


def test_odd_image_size(scene):
    K = intrinsics(313, 471, 50)
    R, t = look_at((0, -6, 1.5), (0, 0, 1))
    img, depth = scene.render(K, 313, 471, R, t, supersample=1)
    assert img.shape == (471, 313, 3) and depth.shape == (471, 313)


def test_tracks_and_hloc_files(scene, views, tmp_path):
    tracks = scene.make_tracks(views, num_points=800, seed=3)
    assert len(tracks.points3D) > 100
    for v, kp, ids in zip(views, tracks.keypoints, tracks.point_ids):
        xy, z = project(tracks.points3D[ids], v.K, v.R, v.t)
        np.testing.assert_allclose(kp, xy, atol=1e-4)
        assert np.all(z > 0) and len(np.unique(ids)) == len(ids)
    m = tracks.matches(0, 1)
    np.testing.assert_array_equal(tracks.point_ids[0][m[:, 0]], tracks.point_ids[1][m[:, 1]])
    pairs = write_tracks(tracks, views, tmp_path / "f.h5", tmp_path / "m.h5",
                         pairs_file=tmp_path / "pairs.txt")
    assert len(pairs) == 6 and (tmp_path / "pairs.txt").read_text().count("\n") == 6
    np.testing.assert_array_equal(h5.read_keypoints(tmp_path / "f.h5", views[2].name),
                                  tracks.keypoints[2])
    got, _ = h5.get_matches(tmp_path / "m.h5", views[1].name, views[0].name)  # reversed order
    np.testing.assert_array_equal(np.sort(got[:, ::-1], 0), np.sort(m, 0))


def test_visibility_handles_occlusion(scene, views):
    v = views[0]
    c = v.center
    # a point behind a wall as seen from the camera is not visible
    wall = next(q for q in scene.quads if q.name == "wall_back")
    on_wall = wall.origin + 0.5 * wall.edge_u + 0.5 * wall.edge_v
    behind = c + 1.5 * (on_wall - c)
    assert not scene.visible(behind[None], v)[0]


def test_write_images(scene, views, tmp_path):
    paths = write_images(scene, views[:2], tmp_path / "imgs", supersample=1)
    img = cv2.imread(str(paths[0]))
    assert img.shape == (240, 320, 3)


def test_random_views_overlap(scene):
    views = random_views(4, seed=5)
    assert views[0].name == "rand000.png"
    again = random_views(4, seed=5)
    np.testing.assert_array_equal(views[2].R, again[2].R)
    for v in views:
        np.testing.assert_allclose(v.R @ v.R.T, np.eye(3), atol=1e-12)
    _, d0 = scene.render_view(views[0], supersample=1)
    assert (d0 > 0).mean() > 0.5  # mostly looking at the scene
    kp0, kp1 = scene.correspondences(views[0], d0, views[1], step=8)
    assert kp0.shape == kp1.shape
