"""The 7-Scenes layout: the mini generator writes exactly the documented layout, its pose files
and depth maps agree with the SfM model and the synthetic scene; the readers and the layout
checker accept good files and name the file (and line) of bad ones."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from casp_hloc import colmap
from casp_hloc.datasets import MANIFEST, mini_sevenscenes, read_manifest, sevenscenes
from casp_hloc.synthetic import project
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses

ROOT = Path(__file__).resolve().parents[1]
SCENE = "chess"
MODEL = f"{sevenscenes.SFM_DIR}/{SCENE}/triangulated"
RETRIEVAL = f"{sevenscenes.RETRIEVAL_DIR}/{SCENE}_top10.txt"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_sevenscenes.main(dataset_root=tmp_path_factory.mktemp("datasets"),
                                 variant="small")


@pytest.fixture(scope="module")
def views():
    return mini_sevenscenes.build_views(mini_sevenscenes.VARIANTS["small"])


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def test_layout_is_exactly_the_documented_one(dataset, views):
    _, train, test = views
    expected = set()
    for x in train + test:
        stem = x.name[:-len(".color.png")]
        expected |= {f"{SCENE}/{stem}.{k}" for k in ("color.png", "depth.png", "pose.txt")}
    expected |= {f"{MODEL}/{f}.bin" for f in ("cameras", "images", "points3D")}
    expected |= {f"{MODEL}/list_test.txt", RETRIEVAL, f"{SCENE}/TrainSplit.txt",
                 f"{SCENE}/TestSplit.txt", f"ground_truth/poses_{SCENE}.txt", MANIFEST}
    assert _files(dataset) == expected
    assert all(x.name.startswith(("seq-01/frame-", "seq-02/frame-")) for x in train)
    assert all(x.name.startswith("seq-03/frame-") for x in test)
    assert test[0].name == "seq-03/frame-000000.color.png"
    info = sevenscenes.check_layout(dataset)[SCENE]
    assert info["splits"] == {"train": ["seq-01", "seq-02"], "test": ["seq-03"]}
    assert info["test_names"] == [x.name for x in test]
    assert info["db_names"] == sorted(x.name for x in train)
    assert info["gt_model"] == info["reference"] == dataset / MODEL
    assert info["query_pairs"] == dataset / RETRIEVAL
    manifest = read_manifest(dataset)
    assert manifest["generator"] == mini_sevenscenes.GENERATOR_ID and manifest["scenes"] == [SCENE]
    pairs = parse_pairs(dataset / RETRIEVAL)
    assert {q for q, _ in pairs} == {x.name for x in test}
    assert {r for _, r in pairs} <= {x.name for x in train}


def test_pose_files_agree_with_the_model_and_the_scene(dataset, views):
    scene, train, test = views
    model = colmap.read_model(dataset / MODEL, with_xys=True)
    assert len(model.cameras) == 1 and model.cameras[1]["model"] == "SIMPLE_PINHOLE"
    K = train[0].K
    np.testing.assert_allclose(model.cameras[1]["params"], [K[0, 0], K[0, 2], K[1, 2]])
    for x in train + test:
        T = sevenscenes.read_pose_file(dataset / SCENE / x.name.replace(".color.png", ".pose.txt"))
        R, t = sevenscenes.cam_from_world(T)
        im = model.image_by_name(x.name)
        np.testing.assert_allclose(R, im.R, atol=1e-9)
        np.testing.assert_allclose(t, im.t, atol=1e-8)
        np.testing.assert_allclose(R, x.R, atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], x.center, atol=1e-8)  # camera-to-world: the centre
        # the model's 2D points are projections of its 3D points (0.3 px noise)
        ok = im.point3D_ids >= 0
        proj, _ = project(model.lookup_xyz(im.point3D_ids[ok]), x.K, x.R, x.t)
        assert ok.sum() > 50 and np.median(np.linalg.norm(proj - im.xys[ok], axis=1)) < 0.8
    poses = read_poses(dataset / read_manifest(dataset)["ground_truth"][SCENE])
    assert set(poses) == {x.name for x in test}
    for x in test:
        np.testing.assert_allclose(qvec_to_rotmat(poses[x.name][0]), x.R, atol=1e-8)


def test_depth_maps_are_millimetres_with_65535_invalid(dataset, views):
    scene, train, _ = views
    x = train[0]
    path = dataset / SCENE / x.name.replace(".color.png", ".depth.png")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (x.height, x.width)
    _, depth = scene.render_view(x)
    depth_m = sevenscenes.read_depth(path)
    valid = depth > 0
    assert (raw[~valid] == 65535).all() and np.isnan(depth_m[~valid]).all()
    assert np.abs(depth_m[valid] - depth[valid]).max() <= 0.0005 + 1e-6
    assert valid.any() and (~valid).any()  # the sky is invalid
    cv2.imwrite(str(dataset.parent / "d8.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="d8.png must be single-channel uint16"):
        sevenscenes.read_depth(dataset.parent / "d8.png")


ROWS = ["1 0 0 0.5", "0 1 0 -1", "0 0 1 2", "0 0 0 1"]


@pytest.mark.parametrize("lines, message", [
    (ROWS[:3], "4x4 matrix"),
    (ROWS[:1] + ["0 1 0"] + ROWS[2:], r":2: expected 4 numbers"),
    (ROWS[:2] + ["0 0 x 2"] + ROWS[3:], r":3: non-numeric"),
    (ROWS[:2] + ["0 0 inf 2"] + ROWS[3:], r":3: non-finite"),
    (ROWS[:3] + ["0 0 1 1"], r":4: the last row"),
    (["2 0 0 0.5"] + ROWS[1:], "not a rotation"),
    (["-1 0 0 0.5"] + ROWS[1:], r"not a rotation .*det -1"),
])
def test_pose_reader_refuses_non_rigid_files(tmp_path, lines, message):
    f = tmp_path / "frame-000000.pose.txt"
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=message) as err:
        sevenscenes.read_pose_file(f)
    assert str(f) in str(err.value)


def test_pose_reader_and_writer_round_trip(tmp_path):
    f = tmp_path / "frame-000000.pose.txt"
    f.write_text("\t".join(ROWS[0].split()) + "\t\n" + "\n".join(ROWS[1:]) + "\n")
    R, t = sevenscenes.cam_from_world(sevenscenes.read_pose_file(f))
    np.testing.assert_allclose(-R.T @ t, [0.5, -1, 2])
    f.write_text(sevenscenes.pose_file_text(R, t))
    np.testing.assert_allclose(sevenscenes.read_pose_file(f)[:3, 3], [0.5, -1, 2])
    with pytest.raises(FileNotFoundError, match="nowhere"):
        sevenscenes.read_pose_file(tmp_path / "nowhere.pose.txt")


def test_split_reader(tmp_path):
    f = tmp_path / "TrainSplit.txt"
    f.write_text("sequence1\nsequence12\n")
    assert sevenscenes.read_split(f) == ["seq-01", "seq-12"]
    f.write_text("sequence1\nseq-02\n")
    with pytest.raises(ValueError, match=rf"{f}:2: expected 'sequence<N>'"):
        sevenscenes.read_split(f)


@pytest.mark.parametrize("remove", [f"{MODEL}/points3D.bin", f"{MODEL}/list_test.txt",
                                    f"{SCENE}/seq-02", SCENE, f"{SCENE}/seq-03/frame-000001.color.png"])
def test_check_layout_names_what_is_missing(dataset, tmp_path, remove):
    ds = tmp_path / "7scenes"
    shutil.copytree(dataset, ds)
    target = ds / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(FileNotFoundError) as err:
        sevenscenes.check_layout(ds, [SCENE])
    assert str(target) in str(err.value)


def test_check_layout_malformed_files_and_optional_ones(dataset, tmp_path):
    ds = tmp_path / "7scenes"
    shutil.copytree(dataset, ds)
    lst = ds / MODEL / "list_test.txt"
    good = lst.read_text()
    lst.write_text(good + "seq-03/frame-000099.color.png\n")
    n = len(good.splitlines()) + 1
    with pytest.raises(ValueError, match=rf"{lst}:{n}: test image .* has no pose in the SfM"):
        sevenscenes.check_layout(ds)
    lst.write_text(good)
    split = ds / SCENE / "TestSplit.txt"
    split.write_text("sequence3\nthree\n")
    with pytest.raises(ValueError, match=rf"{split}:2"):
        sevenscenes.check_layout(ds)
    split.unlink()
    (ds / RETRIEVAL).unlink()
    info = sevenscenes.check_layout(ds)[SCENE]  # splits and retrieval pairs are optional
    assert info["query_pairs"] is None and info["splits"]["test"] is None
    with pytest.raises(ValueError, match="Unknown 7-Scenes scene"):
        sevenscenes.check_layout(ds, ["kitchen"])


def test_generator_cli_help():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.datasets.mini_sevenscenes", "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--dataset_root" in out.stdout and "--variant" in out.stdout
