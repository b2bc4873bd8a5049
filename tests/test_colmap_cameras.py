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
