"""casp_hloc.colmap.database: keypoints (+0.5), matches and image import."""
import numpy as np
import pycolmap
import pytest

from casp_hloc import colmap
from colmap_synth import all_matches, data, database_with_keypoints  # noqa: F401 (fixture)


def _cameras(database_path):
    """{image name: camera dict} of a database."""
    with pycolmap.Database.open(str(database_path)) as db:
        cams = {c.camera_id: colmap.camera_to_dict(c) for c in db.read_all_cameras()}
        return {im.name: cams[im.camera_id] for im in db.read_all_images()}


def test_database_import_applies_half_pixel_shift(tmp_path, data):
    _, views, tracks = data
    _, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    assert sorted(n2i) == sorted(v.name for v in views)
    with pycolmap.Database.open(str(db)) as d:
        stored = d.read_keypoints(n2i[views[0].name])
    np.testing.assert_allclose(stored[:, :2], tracks.keypoints[0] + 0.5, atol=1e-4)
    stats = colmap.import_matches(db, n2i, all_matches(views, tracks)
                                  + [(views[1].name, views[0].name, tracks.matches(1, 0))])
    assert stats["pairs"] == 10 and stats["skipped_duplicates"] == 1
    with pytest.raises(ValueError, match="not in the database"):
        colmap.import_matches(db, n2i, [("nope.png", views[0].name, np.zeros((1, 2), int))])
    with pytest.raises(ValueError, match="itself"):
        colmap.import_matches(db, n2i, [(views[0].name, views[0].name, np.zeros((1, 2), int))])
    with pytest.raises(ValueError, match="not in the database"):
        colmap.import_keypoints(db, n2i, [("nope.png", np.zeros((1, 2)))])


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
    cams = _cameras(tmp_path / "db.db")
    assert cams["c.png"]["width"] == 313 and cams["c.png"]["model"] == "SIMPLE_RADIAL"
    ids = colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png", "b.png"],
                               camera_mode="single", camera_model="PINHOLE",
                               camera_params="100,100,80,60")
    assert colmap.database_stats(tmp_path / "db.db")["num_cameras"] == 1
    params = _cameras(tmp_path / "db.db")["b.png"]["params"]
    assert list(params) == [100, 100, 80, 60]
    with pytest.raises(ValueError, match="one size"):
        colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png", "c.png"], camera_mode="single")
    with pytest.raises(ValueError, match="camera_mode"):
        colmap.import_images(tmp_path / "db.db", tmp_path, ["a.png"], camera_mode="weird")


def test_verified_pairs_name_the_pairs_and_their_inliers(tmp_path, data):
    _, views, tracks = data
    _, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    assert colmap.verified_pairs(db) == {}
    rows = all_matches(views, tracks)
    colmap.import_matches(db, n2i, rows, geometry_config="calibrated")
    got = colmap.verified_pairs(db)
    want = {tuple(sorted((a, b))): len(m) for a, b, m in rows}
    assert got == want
    cut = sorted(want.values())[len(want) // 2]
    assert colmap.verified_pairs(db, cut) == {k: v for k, v in want.items() if v >= cut}
