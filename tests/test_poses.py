"""utils.poses: rotation angles exact near 0 and 180 degrees, quaternion round trips."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from casp_hloc.utils.poses import qvec_to_rotmat, rotation_angle, rotmat_to_qvec


@pytest.mark.parametrize("deg", [0.0, 1e-9, 1e-6, 1e-3, 0.5, 30.0, 90.0, 179.0, 179.999, 180.0])
def test_rotation_angle_is_exact_over_the_whole_range(deg):
    rng = np.random.default_rng(int(deg * 1000) % 97)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
    # float64 rotation matrices carry ~1e-16 per entry: the angle is good to ~1e-14 deg
    assert rotation_angle(R) == pytest.approx(deg, rel=1e-9, abs=1e-12)


def test_identity_and_its_products_have_zero_angle():
    assert rotation_angle(np.eye(3)) == 0.0
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = Rotation.random(random_state=rng).as_matrix()
        assert rotation_angle(R @ R.T) < 1e-12          # arccos gives up to ~1e-6 here
        R2 = qvec_to_rotmat(rotmat_to_qvec(R))
        assert rotation_angle(R2 @ R.T) < 1e-12
