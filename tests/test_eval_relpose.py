"""Relative-pose evaluation tool: pose estimation on exact synthetic data and the CLI loop."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from casp_hloc.eval import relpose

from test_train_data import texture

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def test_pose_from_exact_correspondences():
    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (200, 3))
    R = Rotation.from_euler("xyz", [3, -10, 5], degrees=True).as_matrix()
    t = np.array([0.6, 0.1, -0.2])
    x0 = X @ K.T
    x1 = (X @ R.T + t) @ K.T
    kp0, kp1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    est = relpose.estimate_pose(kp0, kp1, K, K)
    err_r, err_t = relpose.pose_error(T, est[0], est[1])
    assert err_r < 0.1 and err_t < 0.5 and est[2] > 190
    # the inverse pose is far off (the convention X1 = R X0 + t matters)
    err_r_inv, _ = relpose.pose_error(np.linalg.inv(T), est[0], est[1])
    assert err_r_inv > 15
    assert relpose.estimate_pose(kp0[:4], kp1[:4], K, K) is None


def test_pose_error_of_a_known_pose():
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.0]
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    a = np.radians(150)  # 150 deg off the true direction = 30 deg off its opposite (sign-free)
    err_r, err_t = relpose.pose_error(T, R, np.array([np.cos(a), np.sin(a), 0.0]))
    assert err_r == pytest.approx(30.0, abs=1e-9) and err_t == pytest.approx(30.0, abs=1e-9)
    err_r, err_t = relpose.pose_error(T, R.T @ R, np.array([0.0, 0.0, 5.0]))
    assert err_r == pytest.approx(0.0, abs=1e-6) and err_t == pytest.approx(90.0, abs=1e-9)
    assert relpose.angle_error_vec(np.zeros(3), T[:3, 3]) == 180.0


def test_relpose_main_and_bad_input(tmp_path):
    d = tmp_path / "data"
    (d / "images").mkdir(parents=True)
    img = texture(240, 320, 4)
    cv2.imwrite(str(d / "images" / "a.png"), img)
    cv2.imwrite(str(d / "images" / "b.png"), np.roll(img, 12, axis=1))
    T = np.eye(4)
    T[0, 3] = 1.0
    row = ["a.png", "b.png", "0", "0", *map(str, K.ravel()), *map(str, K.ravel()), *map(str, T.ravel())]
    (d / "pairs_with_gt.txt").write_text(" ".join(row) + "\n")
    res = relpose.main(d, weights="random", threshold=0.0, resize_max=192, json_path=tmp_path / "r.json")
    assert res["n_pairs"] == 1 and set(res["methods"]) == {"casp", "sift"}
    rec = res["pairs"][0]
    for m in ("casp", "sift"):
        r = rec[m]
        assert r["error"] == max(r["err_R"], r["err_t"]) and r["matches"] >= 0
        # no pose: both errors are 180; a pose: the translation error is folded to <= 90
        assert (r["err_R"], r["err_t"]) == (180.0, 180.0) if r["inliers"] == 0 else r["err_t"] <= 90
    assert json.loads((tmp_path / "r.json").read_text())["n_pairs"] == 1
    assert "AUC@5" in relpose.table(res)
    (d / "pairs_with_gt.txt").write_text("a.png b.png 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="38 columns"):
        relpose.read_pairs(d)


@pytest.mark.shared
@pytest.mark.slow
def test_relpose_shared_runs(shared_dir):
    res = relpose.main(shared_dir / "data" / "relpose_scannet_superglue_samples", weights="random",
                       threshold=0.0, resize_max=320, max_pairs=1)
    assert res["n_pairs"] == 1
