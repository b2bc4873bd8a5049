"""localize_inloc on the small mini InLoc dataset: scan lifting, localization from exact
matches, statuses and fallback poses."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from casp_hloc import localize_inloc
from casp_hloc.datasets import mini_inloc, read_manifest
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses
from inloc_truth import write_ground_truth_matches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_inloc.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


def test_exact_matches_localize_every_query(dataset, tmp_path):
    pairs = dataset / read_manifest(dataset)["pairs"]
    features, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    write_ground_truth_matches(dataset, features, matches)
    results = localize_inloc.main(dataset, pairs, features, matches, tmp_path / "poses.txt",
                                  conf=localize_inloc.confs["small_images"])
    truth = {v.name: v for fl in mini_inloc.build_floors(mini_inloc.VARIANTS["small"]).values()
             for v in fl["queries"]}
    poses = read_poses(results)
    assert sorted(poses) == sorted(Path(q).name for q in truth)
    for q, v in truth.items():
        R, t = qvec_to_rotmat(poses[Path(q).name][0]), poses[Path(q).name][1]
        assert np.linalg.norm(-R.T @ t - (-v.R.T @ v.t)) < 0.02      # camera centre, metres
        assert np.degrees(np.arccos(np.clip((np.trace(R @ v.R.T) - 1) / 2, -1, 1))) < 0.2
    summary = json.loads(Path(f"{results}_summary.json").read_text())
    assert summary["num_localized"] == len(truth) and summary["num_fallback"] == 0
    with open(f"{results}_logs.pkl", "rb") as f:
        logs = pickle.load(f)["loc"]
    for q in truth:
        log = logs[q]
        assert log["status"] == "localized"
        assert log["PnP_ret"]["num_inliers"] >= 10
        # the other floor's distractor has no matches and is skipped
        used = {r for r, _, _ in log["cutouts_used"]}
        assert log["cutouts_skipped"] and used and used < set(log["db"])
    # an inlier bar above every query's inliers: the same poses fail as too_few_inliers
    strict = localize_inloc.main(dataset, pairs, features, matches, tmp_path / "strict.txt",
                                 conf={**localize_inloc.confs["small_images"],
                                       "min_num_inliers": 10 ** 6, "fallback": False})
    summary = json.loads(Path(f"{strict}_summary.json").read_text())
    assert summary["num_localized"] == 0 and set(summary["failed"].values()) == {"too_few_inliers"}
    assert strict.read_text() == ""


def test_lift_keypoints_bilinear_nearest_and_invalid():
    h, w = 7, 9
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xyz = np.stack([2 * xs + 1, 3 * ys - 2, xs + ys], -1)  # linear in the pixel coordinates
    xyz[5, 6] = np.nan  # a scanner hole
    xyz[0:2, 0:2] = np.nan
    kp = np.array([[2.25, 3.5], [5.6, 4.4], [5.2, 4.8], [0.3, 0.4], [8.0, 6.0], [-0.4, 3.0]])
    X, valid = localize_inloc.lift_keypoints(xyz, kp)
    np.testing.assert_allclose(X[0], [5.5, 8.5, 5.75])             # bilinear = exact here
    np.testing.assert_allclose(X[1], [13, 10, 10])                 # nearest (6, 4): (5,6) is NaN
    np.testing.assert_allclose(X[2], [11, 13, 10])                 # nearest (5, 5)
    assert not valid[3] and np.isnan(X[3]).all()                   # nearest pixel is a hole
    np.testing.assert_allclose(X[4], [17, 16, 14])                 # last pixel centre
    np.testing.assert_allclose(X[5], [1, 7, 3])                    # clamped to the border
    assert valid[[0, 1, 2, 4, 5]].all()
    # an image twice the scan's resolution maps about pixel corners: pixel (1.5, 1.5) -> (0.5, 0.5)
    X2, _ = localize_inloc.lift_keypoints(np.stack([xs, ys, xs * 0], -1), np.array([[5.5, 5.5]]),
                                          image_size=(2 * w, 2 * h))
    np.testing.assert_allclose(X2[0, :2], [2.5, 2.5])


def test_localize_inloc_without_matches_gets_fallback_lines(dataset, tmp_path):
    pairs = dataset / read_manifest(dataset)["pairs"]
    features, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    plist = parse_pairs(pairs)
    for name in {n for p in plist for n in p}:
        h5.write_features(features, name, np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                          (160, 120))
    for q, r in plist[1:]:  # the first pair is absent from the matches file altogether
        h5.write_matches(matches, q, r, np.zeros(0, np.int32), np.zeros(0, np.float32))
    results = localize_inloc.main(dataset, pairs, features, matches, tmp_path / "poses.txt")
    summary = json.loads(Path(f"{results}_summary.json").read_text())
    assert summary["num_localized"] == 0
    assert set(summary["failed"].values()) == {"no_matches"}
    queries = list(dict.fromkeys(q for q, _ in plist))
    poses = read_poses(results)
    assert sorted(poses) == sorted(Path(q).name for q in queries)  # one line per query
    assert summary["num_fallback"] == len(queries) and summary["num_without_pose"] == 0
    # no matches: the first retrieved cutout; its pose is estimated from its own scan
    truth = {v.name: v for fl in mini_inloc.build_floors(mini_inloc.VARIANTS["small"]).values()
             for v in fl["cutouts"]}
    for q in queries:
        top = next(r for qq, r in plist if qq == q)
        assert summary["fallback"][q].startswith(top)
        qvec, t = poses[Path(q).name]
        R = qvec_to_rotmat(qvec)
        v = truth[top]
        assert np.linalg.norm(-R.T @ t - (-v.R.T @ v.t)) < 0.02      # camera centre, metres
        assert np.degrees(np.arccos(np.clip((np.trace(R @ v.R.T) - 1) / 2, -1, 1))) < 0.5
    off = localize_inloc.main(dataset, pairs, features, matches, tmp_path / "off.txt",
                              fallback=False)
    assert off.read_text() == ""
    assert json.loads(Path(f"{off}_summary.json").read_text())["num_without_pose"] == len(queries)
