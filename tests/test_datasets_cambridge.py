"""The Cambridge Landmarks layout: the mini generator writes exactly the documented layout with
ground truth consistent with the synthetic scene; the PoseNet reader, the 1024-px camera rescale
and the layout checker accept good files and name the file (and line) of bad ones."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from casp_hloc import colmap
from casp_hloc.datasets import MANIFEST, cambridge, mini_cambridge, read_manifest
from casp_hloc.datasets.common import cameras_at_image_size, read_name_list, scale_camera
from casp_hloc.synthetic import project
from casp_hloc.utils.image import read_size
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses

ROOT = Path(__file__).resolve().parents[1]
SCENE = "ShopFacade"
MODELS = f"{cambridge.MODELS_DIR}/{SCENE}"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_cambridge.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


@pytest.fixture(scope="module")
def views():
    return mini_cambridge.build_views(mini_cambridge.VARIANTS["small"])


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def test_layout_is_exactly_the_documented_one(dataset, views):
    _, train, test = views
    v = mini_cambridge.VARIANTS["small"]
    expected = {f"{SCENE}/{x.name}" for x in train + test}
    expected |= {f"{MODELS}/{m}/{f}.txt" for m in ("empty_all", "model_train")
                 for f in ("cameras", "images", "points3D")}
    expected |= {f"{MODELS}/list_query.txt", f"{MODELS}/list_db.txt",
                 f"{SCENE}/dataset_train.txt", f"{SCENE}/dataset_test.txt",
                 f"pairs/{SCENE}/pairs-query-gt{v.num_retrieved}.txt",
                 f"ground_truth/poses_{SCENE}.txt", MANIFEST}
    assert _files(dataset) == expected
    assert {x.name.split("/")[0] for x in train} == {"seq1", "seq3"}
    assert {x.name.split("/")[0] for x in test} == {"seq2"}
    assert all(x.name.split("/")[1].startswith("frame") and x.name.endswith(".png")
               for x in train + test)
    manifest = read_manifest(dataset)
    assert manifest["generator"] == mini_cambridge.GENERATOR_ID and manifest["variant"] == "small"
    assert manifest["scenes"] == [SCENE] and manifest["model_scale"] == 2
    info = cambridge.check_layout(dataset)[SCENE]
    assert info["test_names"] == [x.name for x in test]
    assert info["db_names"] == sorted(x.name for x in train)
    assert info["posenet"] == {"train": len(train), "test": len(test)}
    assert info["num_points3D"] == manifest["num_points3D"] > 100
    assert read_name_list(dataset / MODELS / "list_db.txt") == [x.name for x in train]
    for x in train + test:
        assert read_size(dataset / SCENE / x.name) == tuple(v.size) == (x.width, x.height)


def test_models_hold_the_exact_poses_and_2x_cameras(dataset, views):
    scene, train, test = views
    gt = colmap.read_model(dataset / MODELS / "empty_all", with_points2D=False)
    assert len(gt.point3D_ids) == 0
    by_name = gt.name_to_id()
    assert set(by_name) == {x.name for x in train + test}
    for x in train + test:
        im = gt.images[by_name[x.name]]
        np.testing.assert_allclose(im.R, x.R, atol=1e-12)
        np.testing.assert_allclose(im.t, x.t, atol=1e-12)
        cam = gt.cameras[im.camera_id]
        assert cam["model"] == "SIMPLE_RADIAL"
        assert (cam["width"], cam["height"]) == (2 * x.width, 2 * x.height)
        np.testing.assert_allclose(cam["params"], [2 * x.K[0, 0], 2 * x.K[0, 2], 2 * x.K[1, 2], 0])
    ref = colmap.read_model(dataset / MODELS / "model_train", with_xys=True)
    assert {im.name for im in ref.images.values()} == {x.name for x in train}
    # 2D points of model_train: projections at the model's (2x) size, 0.3 px noise per image px
    errs = []
    for x in train:
        im = ref.image_by_name(x.name)
        ok = im.point3D_ids >= 0
        xyz = ref.lookup_xyz(im.point3D_ids[ok])
        K2 = np.diag([2.0, 2.0, 1.0]) @ x.K
        proj, _ = project(xyz, K2, x.R, x.t)
        errs.append(np.linalg.norm(proj - im.xys[ok], axis=1))
    errs = np.concatenate(errs)
    assert len(errs) > 200 and np.median(errs) < 1.5 and errs.max() < 6
    # the manifest's ground truth is the test images' exact pose
    poses = read_poses(dataset / read_manifest(dataset)["ground_truth"][SCENE])
    assert set(poses) == {x.name for x in test}
    for x in test:
        np.testing.assert_allclose(qvec_to_rotmat(poses[x.name][0]), x.R, atol=1e-8)
        np.testing.assert_allclose(poses[x.name][1], x.t, atol=1e-8)
    # retrieval-style pairs: test image -> training images
    pairs = parse_pairs(dataset / read_manifest(dataset)["query_pairs_file"][SCENE])
    assert {q for q, _ in pairs} == {x.name for x in test}
    assert {r for _, r in pairs} <= {x.name for x in train}


def test_posenet_files_follow_the_visualsfm_convention(dataset, views, tmp_path):
    _, train, test = views
    for split, vs in (("train", train), ("test", test)):
        poses = cambridge.read_posenet_list(dataset / SCENE / f"dataset_{split}.txt")
        assert set(poses) == {x.name for x in vs}
        for x in vs:
            R, t = poses[x.name]
            np.testing.assert_allclose(R, x.R, atol=1e-8)
            np.testing.assert_allclose(t, x.t, atol=1e-7)
    # by hand: camera centre (1, 2, 3), world-to-camera rotation of 90 deg about z
    f = tmp_path / "dataset_test.txt"
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    f.write_text("Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
                 f"seq2/frame00001.png 1 2 3 {c} 0 0 {s}\n")
    R, t = cambridge.read_posenet_list(f)["seq2/frame00001.png"]
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(-R.T @ t, [1, 2, 3], atol=1e-12)  # the camera centre
    np.testing.assert_allclose(R @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)  # world x -> cam y


HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
GOOD = "seq1/frame00001.png 1 2 3 1 0 0 0\n"


@pytest.mark.parametrize("text, line, message", [
    ("PoseNet\n\n\n" + GOOD, 1, "PoseNet header"),
    ("Visual Landmark Dataset V1\n\n\n" + GOOD, 2, "header lines"),
    (HEADER + GOOD + "seq1/frame00002.png 1 2 3 1 0 0\n", 5, "8 fields"),
    (HEADER + "seq1/frame00002.png 1 2 x 1 0 0 0\n", 4, "non-numeric"),
    (HEADER + "seq1/frame00002.png 1 2 nan 1 0 0 0\n", 4, "non-finite"),
    (HEADER + "seq1/frame00002.png 1 2 3 2 0 0 0\n", 4, "length 2"),
    (HEADER + GOOD + "\n" + GOOD, 6, "listed twice"),
])
def test_posenet_reader_names_file_and_line(tmp_path, text, line, message):
    f = tmp_path / "dataset_train.txt"
    f.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        cambridge.read_posenet_list(f)
    assert f"{f}:{line}:" in str(err.value)


def test_posenet_reader_refuses_missing_and_empty_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.txt"):
        cambridge.read_posenet_list(tmp_path / "nowhere.txt")
    (tmp_path / "empty.txt").write_text(HEADER)
    with pytest.raises(ValueError, match="holds no pose"):
        cambridge.read_posenet_list(tmp_path / "empty.txt")


def test_1024px_cameras_rescale_to_the_image_size(dataset, views):
    _, train, test = views
    gt = colmap.read_model(dataset / MODELS / "empty_all", with_points2D=False)
    names = [x.name for x in test + train]
    cams = cameras_at_image_size(gt, dataset / SCENE, names)
    for x in test + train:
        cam = cams[gt.image_by_name(x.name).camera_id]
        assert (cam["width"], cam["height"]) == (x.width, x.height)
        np.testing.assert_allclose(cam["params"], [x.K[0, 0], x.K[0, 2], x.K[1, 2], 0.0],
                                   rtol=1e-15)
    # by hand: hloc's Cambridge case, 1024x576 -> 1920x1080 (x1.875)
    cam = {"model": "SIMPLE_RADIAL", "width": 1024, "height": 576,
           "params": np.array([800.0, 512.0, 288.0, -0.02])}
    out = scale_camera(cam, 1920, 1080)
    np.testing.assert_allclose(out["params"], [1500.0, 960.0, 540.0, -0.02])
    assert (out["width"], out["height"]) == (1920, 1080) and cam["params"][0] == 800.0
    out = scale_camera({"model": "PINHOLE", "width": 100, "height": 50,
                        "params": [90.0, 80.0, 50.0, 25.0]}, 50, 25)
    np.testing.assert_allclose(out["params"], [45.0, 40.0, 25.0, 12.5])
    out = scale_camera({"model": "OPENCV", "width": 100, "height": 50,
                        "params": [90.0, 80.0, 50.0, 25.0, 0.1, 0.2, 0.3, 0.4]}, 200, 100)
    np.testing.assert_allclose(out["params"], [180.0, 160.0, 100.0, 50.0, 0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ValueError, match=r"camera 7.*differ"):
        scale_camera(cam, 1920, 1000, what="camera 7")
    with pytest.raises(ValueError, match="cannot rescale a FOV camera"):
        scale_camera({"model": "FOV", "width": 10, "height": 10, "params": [1, 2, 3, 4, 5]}, 5, 5)


def test_images_sharing_a_camera_must_share_a_size(dataset, views, tmp_path):
    _, train, _ = views
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    small = ds / SCENE / train[1].name
    cv2.imwrite(str(small), np.zeros((20, 30, 3), np.uint8))
    gt = colmap.read_model(ds / MODELS / "empty_all", with_points2D=False)
    with pytest.raises(ValueError, match=rf"{train[1].name}.*differ"):
        cameras_at_image_size(gt, ds / SCENE, [train[1].name])
    gt.images[gt.name_to_id()[train[1].name]].camera_id = gt.image_by_name(train[0].name).camera_id
    with pytest.raises(ValueError, match="share camera"):
        cameras_at_image_size(gt, ds / SCENE, [train[0].name, train[1].name])


@pytest.mark.parametrize("remove", [f"{MODELS}/empty_all/images.txt", f"{MODELS}/model_train",
                                    f"{MODELS}/list_query.txt", SCENE, f"{SCENE}/seq2"])
def test_check_layout_names_what_is_missing(dataset, tmp_path, remove):
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    target = ds / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(FileNotFoundError) as err:
        cambridge.check_layout(ds, [SCENE])
    assert str(target) in str(err.value)


def test_check_layout_malformed_files(dataset, tmp_path):
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    lst = ds / MODELS / "list_query.txt"
    good = lst.read_text()
    lst.write_text(good + "seq2/frame09999.png\n")
    n = len(good.splitlines()) + 1
    with pytest.raises(ValueError, match=rf"{lst}:{n}: test image seq2/frame09999.png has no pose"):
        cambridge.check_layout(ds)
    lst.write_text(good + good.splitlines()[0] + "\n")
    with pytest.raises(ValueError, match=rf"{lst}:{n}: .* listed twice \(also on line 1\)"):
        cambridge.check_layout(ds)
    lst.write_text(good + "seq2/a.png seq2/b.png\n")
    with pytest.raises(ValueError, match=rf"{lst}:{n}: expected one image name per line"):
        cambridge.check_layout(ds)
    lst.write_text(good)
    posenet = ds / SCENE / "dataset_test.txt"
    posenet.write_text(posenet.read_text() + "seq2/frame00009.png 1 2\n")
    with pytest.raises(ValueError, match=rf"{posenet}:\d+: expected 'name X Y Z W P Q R'"):
        cambridge.check_layout(ds)
    posenet.unlink()  # optional
    assert cambridge.check_layout(ds)[SCENE]["posenet"]["test"] is None
    with pytest.raises(ValueError, match="Unknown Cambridge scene"):
        cambridge.check_layout(ds, ["Shop"])
    with pytest.raises(FileNotFoundError, match="KingsCollege is incomplete"):
        cambridge.check_layout(ds, [SCENE, "KingsCollege"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds none of the scenes"):
        cambridge.check_layout(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        cambridge.check_layout(tmp_path / "nowhere")


def test_read_size_from_png_header_and_by_decoding(tmp_path):
    img = np.zeros((7, 11, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "a.jpg"), img)
    assert read_size(tmp_path / "a.png") == (11, 7) == read_size(tmp_path / "a.jpg")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nxx")
    with pytest.raises(ValueError, match="bad.png"):
        read_size(tmp_path / "bad.png")


def test_generator_cli_help():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.datasets.mini_cambridge", "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--dataset_root" in out.stdout and "--variant" in out.stdout
