"""casp_hloc.match_job: the job of a match_pairs run and the checks of existing outputs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from casp_hloc.match_job import (MatchJob, check_provenance, fed_order, pairs_to_match,
                                 ref_paths)
from casp_hloc.utils import h5
from casp_hloc.utils.distributed import Dist


def test_images_with_keypoints_are_fed_first():
    pairs = [("q", "db"), ("db", "q2"), ("db", "db2"), ("q", "q2")]
    assert fed_order(pairs, {"db", "db2"}) == [("db", "q"), ("db", "q2"), ("db", "db2"),
                                              ("q", "q2")]
    job = MatchJob(pairs=tuple(pairs), fed=tuple(fed_order(pairs, {"db"})), sizes={}, fixed={},
                   grown={}, image_dir=Path("."), features=Path("f.h5"), matches=Path("m.h5"),
                   existing=None, raw_dir=Path("m.h5.raw"), journal=Path("m.h5.raw/commit.json"),
                   conf={"merge": {}, "batch_size": 2, "keep_raw": False}, max_kps=None,
                   fingerprint="fp", overwrite=False, dist=Dist())
    assert job.swapped == [True, False, False, False]
    assert job.results_conf == {"merge": {}}
    with pytest.raises(AttributeError):
        job.max_kps = 3  # frozen


def test_ref_paths():
    assert ref_paths(None) == []
    assert ref_paths("a.h5") == [Path("a.h5")]
    assert ref_paths([Path("a.h5"), "b.h5"]) == [Path("a.h5"), Path("b.h5")]


def _write(features: Path, matches: Path, fingerprint: str = "fp") -> None:
    kps = np.zeros((2, 2), np.float32)
    for name in ("a.jpg", "b.jpg"):
        h5.write_features(features, name, kps, np.ones(2, np.float32), (10, 10))
    h5.write_matches(matches, "a.jpg", "b.jpg", np.array([0, -1]), np.array([1.0, 0.0]))
    for path in (features, matches):
        h5.write_provenance(path, {"fingerprint": fingerprint, "features_id": "id"})


def test_stored_pairs_are_skipped_and_outputs_must_agree(tmp_path):
    features, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    pairs = [("b.jpg", "a.jpg"), ("a.jpg", "c.jpg")]
    assert pairs_to_match(pairs, features, matches, False) == pairs  # nothing yet
    _write(features, matches)
    assert pairs_to_match(pairs, features, matches, False) == [("a.jpg", "c.jpg")]
    assert pairs_to_match(pairs, features, matches, True) == pairs
    with pytest.raises(ValueError, match="does not exist"):
        pairs_to_match(pairs, tmp_path / "other.h5", matches, False)
    h5.write_provenance(features, {"features_id": "another"})
    with pytest.raises(ValueError, match="another features file"):
        pairs_to_match(pairs, features, matches, False)


def test_outputs_of_another_conf_are_refused(tmp_path):
    features, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    _write(features, matches, "old")
    check_provenance(features, "old", False)
    check_provenance(tmp_path / "absent.h5", "new", False)
    check_provenance(features, "new", True)
    with pytest.raises(ValueError, match="--overwrite"):
        check_provenance(features, "new", False)
