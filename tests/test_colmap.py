"""casp_hloc.colmap against the installed pycolmap (4.2.1 in CI), on exact synthetic data."""
import numpy as np
import pycolmap
import pytest

from casp_hloc import colmap
from casp_hloc.synthetic import make_scene, orbit_views
from casp_hloc.utils.poses import rotmat_to_qvec


@pytest.fixture(scope="module")
def data():
    scene = make_scene(seed=0)
    views = orbit_views(5, width=320, height_px=240)
    tracks = scene.make_tracks(views, num_points=1500, seed=0)
    return scene, views, tracks


def _reference(tmp_path, views):
    cams = {i + 1: v.camera for i, v in enumerate(views)}
    rows = [(i + 1, v.name, i + 1, v.R, v.t) for i, v in enumerate(views)]
    return colmap.write_model(tmp_path / "ref", cams, rows)


def _all_matches(views, tracks):
    return [(views[i].name, views[j].name, tracks.matches(i, j))
            for i in range(len(views)) for j in range(i + 1, len(views))]


def test_camera_validation():
    cam = colmap.make_camera({"model": "PINHOLE", "width": 320, "height": 240,
                              "params": [300, 300, 160, 120]})
    assert cam.model_name == "PINHOLE"
    with pytest.raises(ValueError, match="expects parameters"):
        colmap.make_camera({"model": "PINHOLE", "width": 320, "height": 240, "params": [300, 160]})
    with pytest.raises(ValueError, match="Unknown COLMAP camera model"):
        colmap.make_camera({"model": "NOPE", "width": 320, "height": 240, "params": [1]})
    with pytest.raises(ValueError, match="needs model"):
        colmap.make_camera({"width": 3})


def test_pixel_convention_in_normalisation():
    cam = {"model": "PINHOLE", "width": 320, "height": 240, "params": [300, 300, 160, 120]}
    # hloc pixel (159.5, 119.5) is COLMAP's (160, 120), the principal point
    np.testing.assert_allclose(colmap.normalize_points(cam, np.array([[159.5, 119.5]])), [[0, 0]],
                               atol=1e-12)


def test_model_roundtrip(tmp_path, data):
    _, views, _ = data
    ref = _reference(tmp_path, views)
    model = colmap.read_model(ref)
    assert len(model.images) == len(views) and len(model.point3D_ids) == 0
    for v in views:
        im = model.image_by_name(v.name)
        np.testing.assert_allclose(im.R, v.R, atol=1e-12)
        np.testing.assert_allclose(im.t, v.t, atol=1e-12)
        np.testing.assert_allclose(model.cameras[im.camera_id]["params"], v.camera["params"])
    stats = colmap.model_stats(ref)
    assert stats["num_reg_images"] == len(views) and stats["num_points3D"] == 0
    with pytest.raises(FileNotFoundError):
        colmap.read_model(tmp_path / "missing")
    with pytest.raises(ValueError, match="Duplicate"):
        colmap.write_model(tmp_path / "dup", {1: views[0].camera},
                           [(1, "a", 1, views[0].R, views[0].t),
                            (2, "a", 1, views[0].R, views[0].t)])


def test_database_import_applies_half_pixel_shift(tmp_path, data):
    _, views, tracks = data
    ref = _reference(tmp_path, views)
    db = tmp_path / "db.db"
    n2i = colmap.create_database_from_model(ref, db)
    assert sorted(n2i) == sorted(v.name for v in views)
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    with pycolmap.Database.open(str(db)) as d:
        stored = d.read_keypoints(n2i[views[0].name])
    np.testing.assert_allclose(stored[:, :2], tracks.keypoints[0] + 0.5, atol=1e-4)
    stats = colmap.import_matches(db, n2i, _all_matches(views, tracks)
                                  + [(views[1].name, views[0].name, tracks.matches(1, 0))])
    assert stats["pairs"] == 10 and stats["skipped_duplicates"] == 1
    with pytest.raises(ValueError, match="not in the database"):
        colmap.import_matches(db, n2i, [("nope.png", views[0].name, np.zeros((1, 2), int))])
    with pytest.raises(ValueError, match="itself"):
        colmap.import_matches(db, n2i, [(views[0].name, views[0].name, np.zeros((1, 2), int))])
    with pytest.raises(ValueError, match="not in the database"):
        colmap.import_keypoints(db, n2i, [("nope.png", np.zeros((1, 2)))])


def test_known_pose_filter_and_triangulation(tmp_path, data, capfd):
    _, views, tracks = data
    ref = _reference(tmp_path, views)
    db = tmp_path / "db.db"
    n2i = colmap.create_database_from_model(ref, db)
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    rng = np.random.default_rng(0)
    rows, n_true = [], 0
    for n0, n1, m in _all_matches(views, tracks):
        i0 = [v.name for v in views].index(n0)
        i1 = [v.name for v in views].index(n1)
        # add wrong matches between keypoints that are not matched
        free0 = np.setdiff1d(np.arange(len(tracks.keypoints[i0])), m[:, 0])
        free1 = np.setdiff1d(np.arange(len(tracks.keypoints[i1])), m[:, 1])
        k = min(40, len(free0), len(free1))
        bad = np.stack([rng.choice(free0, k, replace=False),
                        rng.choice(free1, k, replace=False)], 1)
        rows.append((n0, n1, np.concatenate([m, bad])))
        n_true += len(m)
    colmap.import_matches(db, n2i, rows)
    stats = colmap.verify_with_known_poses(db, ref, max_error=1.0)
    # streaming the pairs (here in reversed order) gives the same result
    reversed_pairs = [(b, a) for a, b, _ in rows]
    assert colmap.verify_with_known_poses(db, ref, max_error=1.0, pairs=reversed_pairs) == stats
    assert stats["inliers"] >= n_true  # every true match survives
    assert stats["inliers"] - n_true < 0.2 * (stats["matches"] - n_true)  # most outliers go
    capfd.readouterr()
    out = colmap.triangulate_points(ref, db, tmp_path / "tri", num_threads=1)
    assert capfd.readouterr().err.count("\n") < 3  # COLMAP's log is silenced
    model = colmap.read_model(out, with_xys=True)
    # COLMAP ignores two-view tracks by default: every point seen 3+ times is triangulated
    n_multi = (np.bincount(np.concatenate(tracks.point_ids)) >= 3).sum()
    assert len(model.point3D_ids) >= 0.98 * n_multi
    for i, v in enumerate(views):
        im = model.image_by_name(v.name)
        # positions come back in the hloc convention
        np.testing.assert_allclose(im.xys, tracks.keypoints[i], atol=1e-4)
        sel = im.point3D_ids >= 0
        gt = tracks.points3D[tracks.point_ids[i][sel]]
        err = np.abs(model.lookup_xyz(im.point3D_ids[sel]) - gt)
        assert err.max() < 1e-3
    covis = colmap.covisibility(model)
    assert covis[1][2] > 0


def test_verify_matches_ransac(tmp_path, data):
    _, views, tracks = data
    ref = _reference(tmp_path, views)
    db = tmp_path / "db.db"
    n2i = colmap.create_database_from_model(ref, db)
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    colmap.import_matches(db, n2i, _all_matches(views, tracks))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b, _ in _all_matches(views, tracks)))
    stats = colmap.verify_matches(db, pairs)
    assert stats["num_verified_pairs"] == 10
    assert stats["num_inlier_matches"] == sum(len(m) for *_, m in _all_matches(views, tracks))


def test_absolute_pose(data):
    _, views, tracks = data
    v, kp, ids = views[3], tracks.keypoints[3], tracks.point_ids[3]
    X = tracks.points3D[ids]
    rng = np.random.default_rng(0)
    # 30% outliers
    n_out = int(0.3 * len(kp))
    kp_noisy = np.concatenate([kp, rng.uniform(0, 300, (n_out, 2))])
    X_noisy = np.concatenate([X, rng.uniform(-3, 3, (n_out, 3))])
    cam = v.camera
    params_before = cam["params"].copy()
    ret = colmap.estimate_absolute_pose(kp_noisy, X_noisy, cam, refine_focal_length=True)
    np.testing.assert_array_equal(cam["params"], params_before)  # caller's camera untouched
    assert ret["num_inliers"] >= len(kp) and ret["inlier_mask"][:len(kp)].all()
    np.testing.assert_allclose(ret["R"], v.R, atol=1e-6)
    np.testing.assert_allclose(ret["t"], v.t, atol=1e-5)
    np.testing.assert_allclose(ret["qvec"], rotmat_to_qvec(v.R), atol=1e-6)
    assert colmap.estimate_absolute_pose(kp[:2], X[:2], cam) is None
    assert colmap.estimate_absolute_pose(np.zeros((0, 2)), np.zeros((0, 3)), cam) is None
    with pytest.raises(ValueError, match="differ"):
        colmap.estimate_absolute_pose(kp[:5], X[:4], cam)


def test_mapping_without_matches_returns_empty(tmp_path, data):
    _, views, tracks = data
    db = tmp_path / "db.db"
    n2i = colmap.create_database_with_cameras(db, [(v.name, v.camera) for v in views])
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    assert colmap.incremental_mapping(db, tmp_path / "models", num_threads=1) == []


def test_mapping_from_exact_matches(tmp_path, data):
    _, views, tracks = data
    db = tmp_path / "db.db"
    n2i = colmap.create_database_with_cameras(db, [(v.name, v.camera) for v in views])
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    colmap.import_matches(db, n2i, _all_matches(views, tracks), geometry_config="calibrated")
    models = colmap.incremental_mapping(db, tmp_path / "models", num_threads=1,
                                        options={"min_model_size": 3})
    assert len(models) >= 1
    assert models[0][1]["num_reg_images"] == len(views)
    assert models[0][1]["mean_reprojection_error"] < 0.01
    with pytest.raises(ValueError, match="Invalid COLMAP"):
        colmap.incremental_mapping(db, tmp_path / "m2", options={"not_an_option": 1})


def test_import_images_camera_modes(tmp_path, data):
    scene, _, _ = data
    from casp_hloc.synthetic import intrinsics, look_at
    import cv2
    R, t = look_at((0, -6, 1.5), (0, 0, 1))
    for name, (w, h) in {"a.png": (160, 120), "b.png": (160, 120), "c.png": (313, 471)}.items():
        img, _ = scene.render(intrinsics(w, h), w, h, R, t, supersample=1)
        cv2.imwrite(str(tmp_path / name), img)
    ids = colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png", "b.png", "c.png"])
    assert sorted(ids) == ["a.png", "b.png", "c.png"]
    cams = colmap.database_cameras(tmp_path / "db.db")
    assert cams["c.png"]["width"] == 313 and cams["c.png"]["model"] == "SIMPLE_RADIAL"
    ids = colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png", "b.png"],
                               camera_mode="single", camera_model="PINHOLE",
                               camera_params="100,100,80,60")
    assert colmap.database_stats(tmp_path / "db.db")["num_cameras"] == 1
    params = colmap.database_cameras(tmp_path / "db.db")["b.png"]["params"]
    assert list(params) == [100, 100, 80, 60]
    with pytest.raises(ValueError, match="one size"):
        colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png", "c.png"], camera_mode="single")
    with pytest.raises(ValueError, match="camera_mode"):
        colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png"], camera_mode="weird")
