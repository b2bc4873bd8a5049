"""casp_hloc.reconstruction: hloc's ``reconstruction.main`` argument order and return type."""
import os
from pathlib import Path

import pycolmap
import pytest

from casp_hloc import reconstruction
from casp_hloc.synthetic import make_scene, orbit_views, write_images, write_tracks
from casp_hloc.utils.parsers import write_pairs


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("hloc_rec")
    views = orbit_views(5, width=320, height_px=240, arc_deg=80, seed=4, jitter=0.1)
    write_images(make_scene(seed=4), views, d / "images", supersample=1)
    tracks = make_scene(seed=4).make_tracks(views, num_points=2000, seed=4)
    write_tracks(tracks, views, d / "feats.h5", d / "matches.h5")
    names = [v.name for v in views]
    write_pairs(d / "pairs.txt", [(a, b) for i, a in enumerate(names) for b in names[i + 1:]])
    return d, views


def test_hloc_order_camera_mode_and_image_list(scene, tmp_path):
    d, views = scene
    names = [v.name for v in views]
    K = views[0].K
    model = reconstruction.main(
        tmp_path / "sfm_custom", d / "images", d / "pairs.txt", d / "feats.h5", d / "matches.h5",
        camera_mode=pycolmap.CameraMode.SINGLE, image_list=names[:4],
        image_options={"camera_model": "PINHOLE",
                       "camera_params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]},
        mapper_options={"ba_refine_focal_length": False}, conf={"num_threads": 1})
    assert isinstance(model, pycolmap.Reconstruction)  # what hloc's notebooks hand to viz_3d
    assert model.num_reg_images() == 4 and model.num_points3D() > 300
    assert len(model.cameras) == 1                      # CameraMode.SINGLE
    assert sorted(im.name for im in model.images.values()) == sorted(names[:4])
    # it also stands for its directory, which holds the model and the run record
    assert os.fspath(model) == str(tmp_path / "sfm_custom") and model == tmp_path / "sfm_custom"
    assert (model / "summary.json").exists() and Path(model).joinpath("images.bin").exists()
    cam = next(iter(model.cameras.values()))
    assert cam.model.name == "PINHOLE" and abs(cam.params[0] - K[0, 0]) < 1e-6  # focal kept


def test_unsupported_hloc_options_are_refused_by_name(scene, tmp_path):
    d, _ = scene
    with pytest.raises(ValueError, match="existing_camera_id"):
        reconstruction.main(tmp_path / "sfm", d / "images", d / "pairs.txt", d / "feats.h5",
                            d / "matches.h5", image_options={"existing_camera_id": 1})
    with pytest.raises(ValueError, match="camera_mode"):
        reconstruction.main(tmp_path / "sfm", d / "images", d / "pairs.txt", d / "feats.h5",
                            d / "matches.h5", camera_mode="STEREO")
