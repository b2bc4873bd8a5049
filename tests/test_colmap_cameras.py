"""casp_hloc.colmap.cameras: camera dicts validated into pycolmap cameras."""
import pytest

from casp_hloc import colmap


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


@pytest.mark.parametrize("model, params, message", [
    ("PINHOLE", "1,2,3", r"PINHOLE takes 4 values \(fx, fy, cx, cy\), got 3"),
    ("PINHOLE", "abc", "must be comma-separated numbers"),
    ("NOPE", None, "Unknown COLMAP camera model 'NOPE'"),
])
def test_camera_params_are_checked_before_colmap(model, params, message):
    """#24 item 14: bad --camera_params gave COLMAP's "Check failed: options_.Check()"."""
    with pytest.raises(ValueError, match=message):
        colmap.check_camera_params(model, params)
    colmap.check_camera_params("SIMPLE_RADIAL", "500,320,240,0.01")  # a good one passes
