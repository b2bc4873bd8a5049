"""Pose files, pose errors, recall thresholds and similarity alignment."""
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from casp_hloc import evaluate
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses, rotmat_to_qvec, write_poses


def test_quaternion_roundtrip():
    for seed in range(20):
        R = Rotation.random(random_state=seed).as_matrix()
        q = rotmat_to_qvec(R)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1)
        np.testing.assert_allclose(qvec_to_rotmat(q), R, atol=1e-12)
        x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy: xyzw
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        np.testing.assert_allclose(q, ref, atol=1e-12)
    with pytest.raises(ValueError):
        qvec_to_rotmat([0, 0, 0, 0])


def test_poses_file_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    poses = {f"query/cam{i}/img{i}.jpg":
             (rotmat_to_qvec(Rotation.random(random_state=i).as_matrix()), rng.normal(size=3))
             for i in range(3)}
    p = write_poses(tmp_path / "poses.txt", poses)
    lines = p.read_text().splitlines()
    assert len(lines) == 3 and lines[0].split()[0] == "img0.jpg" and len(lines[0].split()) == 8
    back = read_poses(p)
    for name, (q, t) in poses.items():
        q2, t2 = back[name.split("/")[-1]]
        np.testing.assert_allclose(q2, q, atol=1e-15)
        np.testing.assert_allclose(t2, t, atol=1e-15)
    p2 = write_poses(tmp_path / "p2.txt", poses, prepend_camera_name=True)
    assert "cam1/img1.jpg" in read_poses(p2)
    with pytest.raises(ValueError, match="both map"):
        write_poses(tmp_path / "p3.txt", {"a/x.jpg": poses["query/cam0/img0.jpg"],
                                          "b/x.jpg": poses["query/cam0/img0.jpg"]})
    write_poses(tmp_path / "empty.txt", {})
    assert read_poses(tmp_path / "empty.txt") == {}


def test_read_poses_errors(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("# comment\n\nimg.jpg 1 0 0 0 1 2\n")
    with pytest.raises(ValueError, match=r"bad.txt:3"):
        read_poses(bad)
    bad.write_text("img.jpg 1 0 0 0 1 2 x\n")
    with pytest.raises(ValueError, match="non-numeric"):
        read_poses(bad)
    bad.write_text("a 1 0 0 0 1 2 3\na 1 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="duplicate"):
        read_poses(bad)
    with pytest.raises(FileNotFoundError):
        read_poses(tmp_path / "none.txt")


def test_pose_errors():
    R_gt = Rotation.random(random_state=1).as_matrix()
    t_gt = np.array([1.0, 2.0, 3.0])
    dR = Rotation.from_rotvec(np.deg2rad(3.0) * np.array([0, 0.6, 0.8])).as_matrix()
    R_est = dR @ R_gt
    c_gt = -R_gt.T @ t_gt
    c_est = c_gt + np.array([0.3, 0.0, 0.4])  # 0.5 m off
    rot, trans = evaluate.pose_errors(R_est, -R_est @ c_est, R_gt, t_gt)
    assert rot == pytest.approx(3.0, abs=1e-9)
    assert trans == pytest.approx(0.5, abs=1e-12)


def test_recall_thresholds():
    errors = {"a": (1.0, 0.1), "b": (4.0, 0.4), "c": (9.0, 4.0), "d": (20.0, 0.1)}
    assert evaluate.recall(errors, "aachen") == [0.25, 0.5, 0.75]
    assert evaluate.recall(errors, "aachen", num_queries=8) == [0.125, 0.25, 0.375]
    assert evaluate.recall(errors, "inloc") == [0.25, 0.5, 0.5]
    assert evaluate.recall(errors, "0.5,5") == [0.5]
    assert evaluate.recall({}, "aachen") == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="Thresholds"):
        evaluate.parse_thresholds("nonsense")


def test_evaluate_counts_missing_as_failures(tmp_path):
    R = np.eye(3)
    gt = {f"q{i}.jpg": (rotmat_to_qvec(R), np.array([0.0, 0, i])) for i in range(4)}
    res = {"q0.jpg": gt["q0.jpg"], "q1.jpg": (gt["q1.jpg"][0], np.array([0, 0, 1.3]))}
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "res.txt", res)
    rep = evaluate.evaluate(tmp_path / "res.txt", tmp_path / "gt.txt", "aachen")
    assert rep["num_queries"] == 4 and rep["num_localized"] == 2
    assert sorted(rep["missing"]) == ["q2.jpg", "q3.jpg"]
    assert rep["recall"] == [0.25, 0.5, 0.5]
    out = evaluate.main(tmp_path / "res.txt", tmp_path / "gt.txt", "inloc", tmp_path / "rep.json")
    assert json.loads(out.read_text())["recall"] == [0.25, 0.5, 0.5]
    r = subprocess.run([sys.executable, "-m", "casp_hloc.evaluate", "--results",
                        str(tmp_path / "res.txt"), "--ground_truth", str(tmp_path / "gt.txt")],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "25.0 / 50.0 / 50.0" in r.stdout
    r = subprocess.run([sys.executable, "-m", "casp_hloc.evaluate", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--thresholds" in r.stdout


def test_similarity_alignment_and_sfm_accuracy():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    R = Rotation.random(random_state=3).as_matrix()
    s, t = 2.5, np.array([1.0, -2.0, 0.5])
    dst = s * src @ R.T + t
    s2, R2, t2 = evaluate.align_similarity(src, dst)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)
    # cameras: the estimate is the ground truth seen in a scaled, rotated, shifted frame
    gt, est = {}, {}
    for i in range(6):
        Rc = Rotation.random(random_state=10 + i).as_matrix()
        c = rng.normal(size=3)
        gt[f"{i}"] = (Rc, -Rc @ c)
        c_est = (R.T @ (c - t)) / s  # so that s R c_est + t = c
        R_est = Rc @ R               # world_gt = s R world_est + t
        est[f"{i}"] = (R_est, -R_est @ c_est)
    acc = evaluate.sfm_accuracy(est, gt)
    assert acc["max_center_error"] < 1e-9 and acc["max_rotation_error_deg"] < 1e-6
    assert acc["scale"] == pytest.approx(s)
    assert evaluate.sfm_accuracy({"a": est["0"]}, gt)["num_common"] == 0
