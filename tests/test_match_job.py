"""casp_hloc.match_job: the job of a match_pairs run and the checks of existing outputs."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from casp_hloc.match_job import (MatchJob, check_provenance, fed_order, pairs_to_match,
                                 ref_paths, registry_after, renewed_images)
from casp_hloc.utils import h5
from casp_hloc.utils.distributed import Dist


def test_images_with_keypoints_are_fed_first():
    pairs = [("q", "db"), ("db", "q2"), ("db", "db2"), ("q", "q2")]
    assert fed_order(pairs, {"db", "db2"}) == [("db", "q"), ("db", "q2"), ("db", "db2"),
                                              ("q", "q2")]
    job = MatchJob(pairs=tuple(pairs), fed=tuple(fed_order(pairs, {"db"})), sizes={}, fixed={},
                   grown={}, queries_raw=False, image_dir=Path("."), features=Path("f.h5"),
                   matches=Path("m.h5"), existing=None, registry=None, raw_dir=Path("m.h5.raw"), journal=Path("m.h5.raw/commit.json"),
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


def _features(path, names, registry=None):
    for n in names:
        h5.write_features(path, n, np.zeros((3, 2), np.float32), np.ones(3, np.float32), (8, 8))
    if registry is not None:
        h5.write_provenance(path, {"matches_files": registry})


def _matches(path, pairs):
    for a, b in pairs:
        h5.write_matches(path, a, b, np.array([0, -1, 1]), np.ones(3, np.float32))


def test_renewed_images_are_those_no_other_pair_uses(tmp_path):
    feats = tmp_path / "feats.h5"
    _features(feats, ["a", "b", "q"], registry=["map.h5", "loc.h5"])
    _matches(tmp_path / "map.h5", [("a", "b")])
    _matches(tmp_path / "loc.h5", [("q", "a"), ("q", "b")])
    loc = tmp_path / "loc.h5"
    assert renewed_images(feats, loc, [("q", "a"), ("q", "b")]) == {"q"}
    # a pair of the same file outside the call uses b (either orientation counts as the call's)
    assert renewed_images(feats, loc, [("a", "q")]) == set()
    assert renewed_images(feats, tmp_path / "map.h5", [("b", "a")]) == set()  # used by loc.h5
    (tmp_path / "map.h5").unlink()  # a matches file removed: its pairs no longer count
    assert renewed_images(feats, loc, [("q", "a"), ("q", "b")]) == {"q", "a", "b"}
    # images not in the features file are new, not renewed
    assert renewed_images(feats, loc, [("x", "q")]) == set()


def test_nothing_is_renewed_without_a_record_of_the_matches_files(tmp_path):
    feats = tmp_path / "feats.h5"  # e.g. written by hloc: no provenance
    _features(feats, ["a", "q"])
    _matches(tmp_path / "loc.h5", [("q", "a")])
    assert renewed_images(feats, tmp_path / "loc.h5", [("q", "a")]) == set()
    _features(feats, ["a", "q"], registry=["loc.h5", "hloc.h5"])
    with h5py.File(tmp_path / "hloc.h5", "w") as f:  # hloc's pair groups record no names
        f.create_group("q.jpg/a").create_dataset("matches0", data=np.zeros(3, np.int32))
    assert renewed_images(feats, tmp_path / "loc.h5", [("q", "a")]) == set()


def test_registry_after(tmp_path):
    feats, sub = tmp_path / "feats.h5", tmp_path / "sub" / "m.h5"
    assert registry_after(None, feats, sub) == ("sub/m.h5",)
    _features(feats, ["a"])
    assert registry_after(feats, feats, sub) is None  # an extended file that records none
    _features(feats, ["a"], registry=["z.h5"])
    assert registry_after(feats, feats, sub) == ("sub/m.h5", "z.h5")
