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
