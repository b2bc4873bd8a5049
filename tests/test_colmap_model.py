"""casp_hloc.colmap.model: writing and reading models (exact synthetic poses)."""
import numpy as np
import pytest

from casp_hloc import colmap
from colmap_synth import data, reference  # noqa: F401 (fixture)


def test_model_roundtrip(tmp_path, data):
    _, views, _ = data
    ref = reference(tmp_path, views)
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
