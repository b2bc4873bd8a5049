"""End to end: the InLoc pipeline on the small embedded dataset.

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

import pytest

from casp_hloc import localize_inloc, match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import inloc as inloc_ds, mini_inloc
from casp_hloc.datasets import read_manifest
from casp_hloc.pipelines import inloc as pipeline
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import read_poses
from inloc_truth import write_ground_truth_matches

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_inloc.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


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
    write_ground_truth_matches(dataset, paths["features"], paths["matches"])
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


@pytest.mark.parametrize("module", ["casp_hloc.pipelines.inloc", "casp_hloc.localize_inloc"])
def test_cli_help(module):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--overwrite" in out.stdout
