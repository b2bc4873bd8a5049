"""NVM -> COLMAP: the converted model keeps the NVM's poses and tracks and reprojects its own
observations (with lens distortion, intrinsics from the images or from a file, ids from a
database), and conventions that do not fit are refused."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from casp_hloc import colmap, colmap_from_nvm
from casp_hloc.datasets import nvm

from test_nvm import synthetic_nvm

ROOT = Path(__file__).resolve().parents[1]


def _setup(tmp_path, radial=-0.08):
    model, (w, h) = synthetic_nvm(num_cams=5, num_points=80, radial=radial)
    path = nvm.write_nvm(tmp_path / "3D-models" / "db.nvm", model)
    images = tmp_path / "images"
    for c in model.cameras:
        (images / c.name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(images / c.name), np.zeros((h, w, 3), np.uint8))
    return model, path, images, (w, h)


@pytest.mark.parametrize("radial,camera_model", [(-0.01, "SIMPLE_RADIAL"), (-0.08, "RADIAL")])
def test_distorted_nvm_reprojects_after_conversion(tmp_path, radial, camera_model):
    model, path, images, (w, h) = _setup(tmp_path, radial)
    out = colmap_from_nvm.main(path, output=tmp_path / "sfm", image_dir=images)
    errors = colmap.reprojection_errors(out)
    assert len(errors) == len(model.obs_point)
    # the NVM measurements are exact: what remains is the distortion fit (far below 1 px)
    assert np.median(errors) < 0.05 and errors.max() < 0.5
    rec = colmap.read_model(out)
    assert len(rec.images) == len(model.cameras) and len(rec.point3D_ids) == model.num_points
    for cam_nvm, im in zip(model.cameras, sorted(rec.images.values(), key=lambda i: i.image_id)):
        assert im.name == cam_nvm.name
        np.testing.assert_allclose(im.R, cam_nvm.R, atol=1e-9)
        np.testing.assert_allclose(im.center, cam_nvm.center, atol=1e-9)
        cam = rec.cameras[im.camera_id]
        assert cam["model"] == camera_model and (cam["width"], cam["height"]) == (w, h)
        np.testing.assert_allclose(cam["params"][:3], [cam_nvm.focal, w / 2, h / 2])
    # points seen in several images keep their whole track
    counts = np.bincount(model.obs_point, minlength=model.num_points)
    assert counts.min() >= 2
    order = np.argsort(rec.point3D_ids)
    np.testing.assert_array_equal(rec.track_lengths[order], counts)
    np.testing.assert_allclose(rec.xyz[order], model.xyz, atol=1e-12)
    stats = json.loads((out / colmap_from_nvm.CONVERSION_RECORD).read_text())
    assert stats["num_observations"] == len(errors) and stats["reprojection_median_px"] < 0.05


def test_intrinsics_file_database_ids_and_skip_points(tmp_path):
    model, path, images, (w, h) = _setup(tmp_path, radial=0.0)
    lines = [f"{c.name} SIMPLE_RADIAL {w} {h} {c.focal} {w / 2} {h / 2} 0" for c in model.cameras]
    intr = tmp_path / "database_intrinsics.txt"
    intr.write_text("\n".join(lines) + "\n")
    out = colmap_from_nvm.main(path, intr, output=tmp_path / "sfm")  # no images needed
    errors = colmap.reprojection_errors(out)
    assert np.median(errors) < 1e-6  # exact measurements, exact camera
    # ids taken from a COLMAP database (hloc's aachen.db)
    ids = {c.name: 10 + 3 * i for i, c in enumerate(model.cameras)}
    ref = colmap.write_model(tmp_path / "ref", {ids[c.name]: {"model": "SIMPLE_RADIAL", "width": w,
                                                               "height": h,
                                                               "params": [c.focal, w / 2, h / 2, 0]}
                                                for c in model.cameras},
                             [(ids[c.name], c.name, ids[c.name], c.R, c.t) for c in model.cameras])
    db = tmp_path / "db.db"
    colmap.create_database_from_model(ref, db)
    out2 = colmap_from_nvm.main(path, intr, db, tmp_path / "sfm2")
    rec = colmap.read_model(out2)
    assert {im.name: iid for iid, im in rec.images.items()} == ids
    assert np.median(colmap.reprojection_errors(out2)) < 1e-6
    poses_only = colmap.read_model(colmap_from_nvm.main(path, intr, output=tmp_path / "sfm3",
                                                        skip_points=True))
    assert len(poses_only.point3D_ids) == 0 and len(poses_only.images) == len(model.cameras)


def test_conventions_that_do_not_fit_are_refused(tmp_path):
    model, path, images, (w, h) = _setup(tmp_path, radial=0.0)
    # intrinsics of the images at twice the size the NVM was made at: far off
    wrong = tmp_path / "wrong.txt"
    wrong.write_text("".join(f"{c.name} SIMPLE_RADIAL {2 * w} {2 * h} {2 * c.focal} {w} {h} 0\n"
                             for c in model.cameras))
    with pytest.raises(ValueError, match="does not reproject"):
        colmap_from_nvm.main(path, wrong, output=tmp_path / "sfm")
    assert not (tmp_path / "sfm").exists() and not list(tmp_path.glob("sfm.tmp*"))
    partial = tmp_path / "partial.txt"
    partial.write_text(wrong.read_text().splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="no intrinsics for 4 of the 5 images"):
        colmap_from_nvm.main(path, partial, output=tmp_path / "sfm")
    with pytest.raises(ValueError, match="pass image_dir"):
        colmap_from_nvm.main(path, output=tmp_path / "sfm")
    (images / model.cameras[2].name).unlink()
    with pytest.raises(FileNotFoundError, match=model.cameras[2].name):
        colmap_from_nvm.main(path, output=tmp_path / "sfm", image_dir=images)


def test_cli(tmp_path):
    _, path, images, _ = _setup(tmp_path)
    env_cmd = [sys.executable, "-m", "casp_hloc.colmap_from_nvm"]
    r = subprocess.run(env_cmd + ["--help"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "--intrinsics" in r.stdout and "--skip_points" in r.stdout
    r = subprocess.run(env_cmd + ["--nvm", str(path), "--output", str(tmp_path / "m"),
                                  "--image_dir", str(images)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(tmp_path / "m") and (tmp_path / "m" / "images.bin").is_file()
    r = subprocess.run(env_cmd + ["--nvm", str(tmp_path / "none.nvm"), "--output", str(tmp_path / "x")],
                       capture_output=True, text=True)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode != 0 and last.startswith("error:") and "none.nvm" in last
    assert "Traceback" not in r.stderr
