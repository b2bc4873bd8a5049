"""casp_hloc.colmap.pose: absolute pose from exact correspondences with outliers."""
import numpy as np
import pytest

from casp_hloc import colmap
from casp_hloc.utils.poses import rotmat_to_qvec
from colmap_synth import data  # noqa: F401 (fixture)


def test_absolute_pose(data):
    _, views, tracks = data
    v, kp, ids = views[3], tracks.keypoints[3], tracks.point_ids[3]
    X = tracks.points3D[ids]
    rng = np.random.default_rng(0)
    # 30% outliers
    n_out = int(0.3 * len(kp))
    kp_noisy = np.concatenate([kp, rng.uniform(0, 300, (n_out, 2))])
    X_noisy = np.concatenate([X, rng.uniform(-3, 3, (n_out, 3))])
    cam = v.camera
    params_before = cam["params"].copy()
    ret = colmap.estimate_absolute_pose(kp_noisy, X_noisy, cam, refine_focal_length=True)
    np.testing.assert_array_equal(cam["params"], params_before)  # caller's camera untouched
    assert ret["num_inliers"] >= len(kp) and ret["inlier_mask"][:len(kp)].all()
    np.testing.assert_allclose(ret["R"], v.R, atol=1e-6)
    np.testing.assert_allclose(ret["t"], v.t, atol=1e-5)
    np.testing.assert_allclose(ret["qvec"], rotmat_to_qvec(v.R), atol=1e-6)
    assert colmap.estimate_absolute_pose(kp[:2], X[:2], cam) is None
    assert colmap.estimate_absolute_pose(np.zeros((0, 2)), np.zeros((0, 3)), cam) is None
    with pytest.raises(ValueError, match="differ"):
        colmap.estimate_absolute_pose(kp[:5], X[:4], cam)
