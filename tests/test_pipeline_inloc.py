"""End to end: the InLoc pipeline and localize_inloc on the small embedded dataset.

* exact ground-truth features/matches (the matching step then finds every pair done) must
  localize every query of both floors within (0.25 m, 10 deg), through the cutouts' XYZcut
  scans, the alignment files and InLoc's query intrinsics;
* with random weights every step runs and writes the documented files;
* missing scan/alignment files fail naming them before any matching;
* the XYZcut lookup (bilinear, nearest where a neighbour has no depth) is exact on a linear field.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from casp_hloc import localize_inloc, match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import inloc as inloc_ds, mini_inloc
from casp_hloc.datasets import read_manifest
from casp_hloc.pipelines import inloc as pipeline
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_inloc.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


def _write_ground_truth_matches(dataset: Path, features: Path, matches: Path) -> None:
    """Exact tracks per floor (cutouts + queries) as hloc files; pairs across floors get an
    empty (all -1) matches0, as a matcher finding nothing would write."""
    floors = mini_inloc.build_floors(mini_inloc.VARIANTS["small"])
    index = {}
    for fl in floors.values():
        views = fl["cutouts"] + fl["queries"]
        tracks = fl["scene"].make_tracks(views, num_points=2000, seed=5)
        for i, v in enumerate(views):
            kp = tracks.keypoints[i]
            h5.write_features(features, v.name, kp, np.ones(len(kp), np.float32),
                              (v.width, v.height))
            index[v.name] = (tracks, i)
    for k, (q, r) in enumerate(parse_pairs(dataset / read_manifest(dataset)["pairs"])):
        (tq, iq), (tr, ir) = index[q], index[r]
        m0 = np.full(len(tq.keypoints[iq]), -1, np.int32)
        if tq is tr:
            m = tq.matches(iq, ir)
            m0[m[:, 0]] = m[:, 1]
        # stored as (cutout, query) for one pair in two: the reader must find either order
        if k % 2 and tq is tr:
            m1 = np.full(len(tr.keypoints[ir]), -1, np.int32)
            m1[m0[m0 >= 0]] = np.flatnonzero(m0 >= 0)
            h5.write_matches(matches, r, q, m1, (m1 >= 0).astype(np.float32))
        else:
            h5.write_matches(matches, q, r, m0, (m0 >= 0).astype(np.float32))


def test_ground_truth_matches_localize_every_query(dataset, tmp_path, monkeypatch):
    reads = []
    real_read = localize_inloc.read_xyzcut
    monkeypatch.setattr(localize_inloc, "read_xyzcut", lambda path: reads.append(path) or real_read(path))
    outputs = tmp_path / "out"
    outputs.mkdir()
    _, conf = pipeline.resolve_conf(None, mini=True)
    conf = merge(conf, {"matcher": {"num_workers": 0}})
    pairs = dataset / read_manifest(dataset)["pairs"]
    paths = pipeline.output_paths(outputs, conf, pairs)
    _write_ground_truth_matches(dataset, paths["features"], paths["matches"])
    results = pipeline.main(outputs=outputs, dataset=dataset, conf=conf, weights="random")
    ev = json.loads((outputs / "eval.json").read_text())
    assert set(ev) == {"thresholds", "DUC1", "DUC2"}
    assert ev["thresholds"] == [[0.25, 10], [0.5, 10], [1.0, 10]]
    assert ev["DUC1"] == [1.0, 1.0, 1.0] and ev["DUC2"] == [1.0, 1.0, 1.0]
    details = json.loads((outputs / "eval_details.json").read_text())
    errors = [e for g in details.values() for e in g["errors_deg_m"].values()]
    assert len(errors) == 2 and all(e[1] < 0.02 and e[0] < 0.2 for e in errors)
    lines = results.read_text().splitlines()
    assert len(lines) == sum(len(v) for v in read_manifest(dataset)["groups"].values())
    for line in lines:
        name, *vals = line.split()
        assert name.startswith("IMG_") and name.endswith(".JPG") and len(vals) == 7
    summary = json.loads(Path(f"{results}_summary.json").read_text())
    assert summary["num_localized"] == len(lines)
    timings = json.loads((outputs / "timings.json").read_text())
    assert {"check_dataset", "match", "localization", "evaluate", "total"} <= set(timings)
    # every scan read once although several queries retrieve the same cutouts
    cutouts = {c for _, c in parse_pairs(pairs)}
    assert 0 < len(reads) == len(set(reads)) <= len(cutouts) < len(parse_pairs(pairs))


def test_random_weights_end_to_end(dataset, tmp_path):
    outputs = tmp_path / "out"
    _, conf = pipeline.resolve_conf(None, mini=True)
    conf = merge(conf, {"matcher": {"num_workers": 0, "model": {"threshold": 0.0}}})
    results = pipeline.main(outputs=outputs, dataset=dataset, conf=conf, weights="random",
                            skip_matches=1)
    pairs = dataset / read_manifest(dataset)["pairs"]
    paths = pipeline.output_paths(outputs, conf, pairs)
    for key in ("features", "matches", "results", "eval", "timings", "record"):
        assert paths[key].exists(), key
    assert results == paths["results"]
    read_poses(results)
    for q, r in parse_pairs(pairs):  # full-length matches0 for every pair, query-first lookups
        m, _ = h5.get_matches(paths["matches"], q, r)
        assert len(m) == 0 or m[:, 0].max() < len(h5.read_keypoints(paths["features"], q))
    ev = json.loads(paths["eval"].read_text())
    assert all(len(ev[g]) == 3 and all(0 <= v <= 1 for v in ev[g]) for g in ("DUC1", "DUC2"))
    stamp = paths["matches"].stat().st_mtime_ns
    pipeline.main(outputs=outputs, dataset=dataset, conf=conf, weights="random", skip_matches=1)
    assert paths["matches"].stat().st_mtime_ns == stamp  # resumed, not redone


@pytest.fixture
def no_matching(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("matching started before the dataset was checked")
    monkeypatch.setattr(match_pairs, "main", fail)


@pytest.mark.parametrize("what", ["mat", "alignment", "cutout", "folder"])
def test_missing_files_fail_before_matching(dataset, tmp_path, no_matching, what):
    ds = tmp_path / "inloc"
    shutil.copytree(dataset, ds)
    q, r = parse_pairs(ds / read_manifest(ds)["pairs"])[0]
    target = {"mat": inloc_ds.scan_file(ds, r), "alignment": inloc_ds.alignment_file(ds, r),
              "cutout": ds / r, "folder": ds / "query/iphone7"}[what]
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(FileNotFoundError) as err:
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    assert str(target) in str(err.value)
    assert not list((tmp_path / "out").glob("*.h5"))


def test_real_dataset_needs_pairs(dataset, tmp_path, no_matching):
    ds = tmp_path / "inloc"
    shutil.copytree(dataset, ds)
    (ds / "casp_hloc_mini.json").unlink()
    with pytest.raises(ValueError, match="--pairs is required"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds)
    with pytest.raises(FileNotFoundError, match="Pairs file does not exist"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, pairs=tmp_path / "none.txt")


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


@pytest.mark.parametrize("module", ["casp_hloc.pipelines.inloc", "casp_hloc.localize_inloc"])
def test_cli_help(module):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--overwrite" in out.stdout
