"""casp_hloc.colmap.mapping: incremental mapping from exact matches, and its explicit empty
result (triangulation: test_colmap_verification.py)."""
import pytest

from casp_hloc import colmap
from colmap_synth import all_matches, data, database_with_keypoints  # noqa: F401 (fixture)


def test_mapping_without_matches_returns_empty(tmp_path, data):
    _, views, tracks = data
    _, db, _ = database_with_keypoints(tmp_path, views, tracks)
    assert colmap.incremental_mapping(db, tmp_path / "models", num_threads=1) == []


def test_mapping_from_exact_matches(tmp_path, data):
    _, views, tracks = data
    _, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    colmap.import_matches(db, n2i, all_matches(views, tracks), geometry_config="calibrated")
    models = colmap.incremental_mapping(db, tmp_path / "models", num_threads=1,
                                        options={"min_model_size": 3})
    assert len(models) >= 1
    assert models[0][1]["num_reg_images"] == len(views)
    assert models[0][1]["mean_reprojection_error"] < 0.01
    with pytest.raises(ValueError, match="Invalid COLMAP"):
        colmap.incremental_mapping(db, tmp_path / "m2", options={"not_an_option": 1})


def test_images_without_the_models_structure_are_taken_out(tmp_path, data):
    """#24 item 1: an image registered without the model's multi-view structure is
    deregistered before the models are compared, and named with its point count."""
    from casp_hloc.colmap.mapping import deregister_weak_images, multiview_points

    _, views, tracks = data
    _, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    colmap.import_matches(db, n2i, all_matches(views, tracks), geometry_config="calibrated")
    opts = {"min_model_size": 3}
    (d, stats), = colmap.incremental_mapping(db, tmp_path / "a", num_threads=1, options=opts,
                                             min_image_points=1)
    assert stats["num_reg_images"] == len(views) and stats["weak_images"] == {}
    rec = colmap.Reconstruction(d)
    counts = multiview_points(rec)
    for i in rec.reg_image_ids():  # the count: points of tracks over >= 3 of the 5 images
        im = rec.images[i]
        assert counts[im.name] == sum(p.has_point3D() and rec.points3D[p.point3D_id].track.length()
                                      >= 3 for p in im.points2D) > 0
    weakest = min(counts, key=counts.get)
    assert deregister_weak_images(rec, counts[weakest] + 1) == {weakest: counts[weakest]}
    assert rec.num_reg_images() == len(views) - 1
    assert not rec.images[rec.find_image_with_name(weakest).image_id].has_pose
    # through the mapping: with an impossible bar every image is out, and the stats say so
    (d, stats), = colmap.incremental_mapping(db, tmp_path / "b", num_threads=1, options=opts,
                                             min_image_points=10 ** 6)
    assert stats["num_reg_images"] == 0 and sorted(stats["weak_images"]) == sorted(counts)
