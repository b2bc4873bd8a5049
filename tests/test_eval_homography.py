"""Homography evaluation tool on a synthetic pair with a known homography."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from casp_hloc.eval import homography
from casp_hloc.eval.common import auc

from test_train_data import texture



def make_pairs(root: Path, H: np.ndarray, size=(471, 313)) -> Path:
    w, h = size
    rng = np.random.default_rng(0)
    img0 = texture(h, w, 7)
    for _ in range(40):  # blobs and corners for SIFT
        c = tuple(int(v) for v in rng.integers([0, 0], [w, h]))
        cv2.circle(img0, c, int(rng.integers(3, 12)), int(rng.integers(0, 255)), -1)
    img1 = cv2.warpPerspective(img0, H, (w, h), flags=cv2.INTER_LINEAR)
    (root / "scene").mkdir(parents=True)
    cv2.imwrite(str(root / "scene" / "img0.png"), img0)
    cv2.imwrite(str(root / "scene" / "img1.png"), img1)
    np.savetxt(root / "scene" / "H_0to1.txt", H)
    (root / "pairs.tsv").write_text("# name\timg0\timg1\nscene\timg0.png\timg1.png\n")
    return root


def known_h():
    a = np.radians(8)
    return np.array([[1.05 * np.cos(a), -1.05 * np.sin(a), 30], [1.05 * np.sin(a), 1.05 * np.cos(a), -10],
                     [1e-5, 2e-5, 1]])


def test_auc_and_corner_error():
    # SuperGlue / LoFTR convention: recall linearly interpolated between sorted errors
    assert auc([1.0, np.inf], [2])[0] == pytest.approx(0.375)
    assert auc([0.0, 0.0], [3])[0] == pytest.approx(1.0)
    assert auc([], [3]) == [0.0]
    assert auc([5.0], [3])[0] == 0.0
    H = known_h()
    assert homography.corner_error(H, H, 100, 80) == 0.0
    shifted = np.array([[1, 0, 2.0], [0, 1, 0], [0, 0, 1]]) @ H
    assert homography.corner_error(shifted, H, 100, 80) == pytest.approx(2.0)
    assert homography.corner_error(None, H, 100, 80) == np.inf


def test_homography_eval_synthetic(tmp_path, capsys):
    data = make_pairs(tmp_path / "data", known_h())
    out = tmp_path / "res.json"
    res = homography.main(data, weights="random", threshold=0.0, resize_max=192, json_path=out)
    sift = res["methods"]["sift"]
    assert res["n_pairs"] == 1
    assert res["pairs"][0]["sift"]["error"] < 1.0  # the known homography is recovered
    assert sift["auc@10"] > 85 and sift["failures"] == 0
    casp = res["pairs"][0]["casp"]
    assert casp["matches"] > 0 and casp["time"] > 0  # random weights: matches exist, accuracy is noise
    saved = json.loads(out.read_text())
    assert saved["methods"]["sift"]["auc@3"] == pytest.approx(sift["auc@3"])
    text = homography.table(res)
    assert "sift" in text and "AUC@3" in text


def test_homography_eval_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="pairs.tsv"):
        homography.read_pairs(tmp_path)
    (tmp_path / "pairs.tsv").write_text("a\timg0.png\timg1.png\n")
    with pytest.raises(FileNotFoundError, match="H_0to1"):
        homography.read_pairs(tmp_path)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "H_0to1.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="3x3"):
        homography.read_pairs(tmp_path)


@pytest.mark.shared
@pytest.mark.slow
def test_homography_eval_shared_sift(shared_dir):
    res = homography.main(shared_dir / "data" / "homography_cmp_homogr", weights="random",
                          threshold=0.0, resize_max=320, max_pairs=2)
    assert res["n_pairs"] == 2 and "sift" in res["methods"]


def test_match_precision_counts_matches_near_the_ground_truth_warp():
    H = np.array([[1.2, 0.1, 5.0], [-0.05, 0.9, -3.0], [1e-4, 0.0, 1.0]])
    kp0 = np.array([[10.0, 20.0], [100.0, 50.0], [30.0, 80.0], [60.0, 60.0]])
    q = np.concatenate([kp0, np.ones((4, 1))], 1) @ H.T
    kp1 = q[:, :2] / q[:, 2:]
    kp1[1] += [3.0, 3.0]   # 4.2 px off: correct at 5 px
    kp1[3] += [0.0, 9.0]   # wrong
    prec, correct = homography.match_precision(kp0, kp1, H, thresh=5.0)
    assert correct == 3 and prec == pytest.approx(0.75)
    assert homography.match_precision(kp0, kp1, H, thresh=4.0)[1] == 2
    assert homography.match_precision(np.zeros((0, 2)), np.zeros((0, 2)), H) == (0.0, 0)
