"""casp_hloc.match_write (stage 2 of match_pairs) on a hand-made raw store: no network."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from casp_hloc import match_pairs
from casp_hloc.match_job import MatchJob
from casp_hloc.match_write import _space_needed, write
from casp_hloc.utils import h5, io, keypoint_sets
from casp_hloc.utils.distributed import Dist
from casp_hloc.utils.raw_matches import RawStore


def _job(tmp_path: Path, fed, **extra) -> MatchJob:
    out = tmp_path / "out"
    matches = out / "m.h5"
    conf = match_pairs.merge(match_pairs.confs["casp_sfm"], {})
    args = dict(pairs=tuple(fed), fed=tuple(fed), sizes={"a": (64, 64), "b": (64, 64)}, fixed={},
                grown={}, queries_raw=False, image_dir=tmp_path, features=out / "f.h5",
                matches=matches, existing=None, registry=("m.h5",), raw_dir=out / "m.h5.raw", journal=out / "m.h5.raw" / "commit.json",
                conf=conf, max_kps=None, fingerprint="fp", overwrite=False, dist=Dist())
    return MatchJob(**{**args, **extra})


def _store(job: MatchJob) -> RawStore:
    store = RawStore(job.raw_dir, "matcher-fp", {"weights": "w"}).open_writer(0)
    kp0 = np.array([[4.0, 4.0], [12.0, 4.0], [20.0, 20.0]], np.float32)
    store.append("a", "b", kp0, kp0 + 0.25, np.array([0.9, 0.8, 0.7]), (1, 1), (1, 1))
    store.commit()
    store.close()
    return store


def test_write_merges_the_raw_store_into_both_outputs(tmp_path, monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    job = _job(tmp_path, [("a", "b")])
    write(job, _store(job))
    matches0 = h5.get_matches(job.matches, "a", "b")[0]
    assert len(matches0) == 3 and len(h5.read_keypoints(job.features, "b")) == 3
    prov = h5.read_provenance(job.matches)
    prov_f = h5.read_provenance(job.features)
    assert prov_f.pop("matches_files") == ["m.h5"]  # the features file records who indexes it
    # the matches file records the keypoint sets its indices point at
    kps = {n: h5.read_keypoints(job.features, n) for n in ("a", "b")}
    assert prov.pop("keypoint_sets") == {n: [len(k), keypoint_sets.keypoint_digest(k)] for n, k in kps.items()}
    assert prov == prov_f
    assert (prov["fingerprint"], prov["matcher_fingerprint"], prov["weights"]) == \
        ("fp", "matcher-fp", "w")
    assert not job.raw_dir.exists() and not list(job.features.parent.glob("*.tmp"))


def test_pairs_without_raw_results_and_full_disks_are_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    job = _job(tmp_path, [("a", "b"), ("b", "a")])
    store = _store(job)
    with pytest.raises(RuntimeError, match="1 pairs have no raw results"):
        write(job, store)
    job = _job(tmp_path, [("a", "b")])
    index = store.index()
    need = _space_needed(job, index, [])
    assert need == 8 * 3 + 12 * 6 + 3 + 4096 * 3
    monkeypatch.setattr(io, "free_bytes", lambda d: need - 1)
    with pytest.raises(OSError, match="Not enough free space"):
        write(job, store)
    assert job.raw_dir.exists() and not job.matches.exists()
