"""casp_hloc.utils.keypoint_sets: what a matches file records of the keypoints it indexes, and
the check against a features file (end to end: test_triangulation.py, test_localize.py)."""
import numpy as np
import pytest

from casp_hloc.utils import h5, keypoint_sets as ks


def test_record_and_check(tmp_path):
    feats = tmp_path / "f.h5"
    kp = np.random.default_rng(0).uniform(0, 100, (20, 2)).astype(np.float32)
    h5.write_features(feats, "a.jpg", kp, np.ones(20), (100, 100))
    recorded = ks.keypoint_sets(feats, ["a.jpg", "missing.jpg"])
    assert recorded == {"a.jpg": [20, ks.keypoint_digest(kp)]}
    ks.check_indexed_keypoints(recorded, "a.jpg", kp, "m.h5", feats)  # the same points
    more = np.concatenate([kp, [[1.0, 2.0]]]).astype(np.float32)
    ks.check_indexed_keypoints(recorded, "a.jpg", more, "m.h5", feats)  # appended: still valid
    for other in (kp[:19], kp[::-1], kp + 0.01):
        with pytest.raises(ValueError, match=r"m.h5 indexes other keypoints of a.jpg than"):
            ks.check_indexed_keypoints(recorded, "a.jpg", other, "m.h5", feats)
    ks.check_indexed_keypoints(None, "a.jpg", kp[:3], "m.h5", feats)  # no record: no check
    ks.check_indexed_keypoints(recorded, "b.jpg", kp[:3], "m.h5", feats)  # not recorded
    assert ks.keypoint_digest(kp.astype(np.float64)) == ks.keypoint_digest(kp)


def test_recorded_sets_come_from_our_provenance(tmp_path):
    m = tmp_path / "m.h5"
    h5.write_matches(m, "a.jpg", "b.jpg", np.array([0, -1], np.int32), np.ones(2, np.float32))
    assert ks.recorded_keypoint_sets(m) is None  # e.g. a file written by hloc
    h5.write_provenance(m, {ks.KEYPOINT_SETS: {"a.jpg": [2, "x"]}})
    assert ks.recorded_keypoint_sets(m) == {"a.jpg": [2, "x"]}
