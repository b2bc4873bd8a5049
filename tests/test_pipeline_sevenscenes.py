"""End to end: the 7-Scenes pipeline on the small embedded dataset.

* with exact ground-truth features/matches in place of the matching outputs, the reference
  (the SfM model without its test images), triangulation and localization must localize every
  test image within (1 cm, 0.1 deg), against the SfM model's test poses;
* with random weights (threshold 0) and the shipped DenseVLAD-style pairs every step runs and a
  second run resumes;
* the test images never enter the database side (covisibility pairs, reference model); bad
  inputs fail naming the file before any matching; a scene without retrieval pairs goes to the
  retrieval step.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from casp_hloc import colmap, extract_global, match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import mini_sevenscenes, sevenscenes
from casp_hloc.pipelines import sevenscenes as pipeline
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import read_poses

from scene_truth import write_ground_truth_matches

ROOT = Path(__file__).resolve().parents[1]
SCENE = "chess"
FAST = {"matcher": {"num_workers": 0, "model": {"threshold": 0.0}}}  # random weights: keep matches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_sevenscenes.main(dataset_root=tmp_path_factory.mktemp("datasets"),
                                 variant="small")


def _mini_conf(**overrides) -> dict:
    _, conf = pipeline.resolve_conf(None, mini=True)
    return merge(conf, overrides)


def test_ground_truth_matches_localize_every_query(dataset, tmp_path):
    outputs = tmp_path / "out"
    conf = _mini_conf(matcher={"num_workers": 0}, num_covis=3)
    pairs = sevenscenes.scene_paths(dataset, SCENE)["retrieval"]
    paths = pipeline.output_paths(outputs, SCENE, conf, pairs)
    scene, train, test = mini_sevenscenes.build_views(mini_sevenscenes.VARIANTS["small"])
    write_ground_truth_matches(scene, train, test, paths)
    results = pipeline.main(outputs=outputs, dataset=dataset, conf=conf, weights="random")
    assert results == {SCENE: outputs / SCENE / "results.txt"}
    e = json.loads((outputs / "eval.json").read_text())["scenes"][SCENE]
    assert e["recall"] == [1.0] * 7 and e["num_queries"] == len(test) and e["missing"] == []
    assert e["median_translation_m"] < 0.01 and e["median_rotation_deg"] < 0.1
    poses = read_poses(results[SCENE])
    assert sorted(poses) == sorted(x.name for x in test)  # seq-03/frame-000000.color.png ...
    # the database side never holds a test image
    tests = {x.name for x in test}
    ref = colmap.read_model(paths["reference"], with_points2D=False)
    assert {im.name for im in ref.images.values()} == {x.name for x in train}
    assert not tests & {n for p in parse_pairs(paths["sfm_pairs"]) for n in p}
    sfm = colmap.read_model(paths["sfm"], with_points2D=False)
    assert {im.name for im in sfm.images.values()} == {x.name for x in train}
    assert len(sfm.point3D_ids) > 100


def test_random_weights_end_to_end_then_resume(dataset, tmp_path):
    outputs = tmp_path / "out"
    conf = _mini_conf(**FAST)
    kwargs = dict(outputs=outputs, dataset=dataset, num_covis=1, conf=conf, weights="random")
    results = pipeline.main(**kwargs)
    pairs = sevenscenes.scene_paths(dataset, SCENE)["retrieval"]
    paths = pipeline.output_paths(outputs, SCENE, merge(conf, {"num_covis": 1}), pairs)
    assert paths["loc_matches"].name == "matches-casp_7scenes_mini_chess_top10.h5"
    for key in ("query_list", "sfm_pairs", "features", "sfm_matches", "query_features",
                "loc_matches", "results", "record"):
        assert paths[key].exists(), key
    assert not paths["global_features"].exists()  # the dataset's pairs: no retrieval
    assert len(read_poses(results[SCENE])) == 2
    ev = json.loads((outputs / "eval.json").read_text())
    assert list(ev["scenes"]) == [SCENE] and len(ev["scenes"][SCENE]["recall"]) == 7
    stamps = {k: paths[k].stat().st_mtime_ns for k in ("query_list", "sfm_pairs", "features",
                                                       "sfm_matches", "loc_matches")}
    pipeline.main(**kwargs)
    assert {k: paths[k].stat().st_mtime_ns for k in stamps} == stamps
    timings = json.loads((outputs / "timings.json").read_text())
    assert {f"{SCENE}/reference", f"{SCENE}/covisibility_pairs"} <= set(timings["skipped_steps"])
    with pytest.raises(ValueError, match="--overwrite"):
        pipeline.main(**{**kwargs, "num_covis": 2})


@pytest.fixture
def no_work(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("work started before the inputs were checked")
    monkeypatch.setattr(match_pairs, "main", fail)
    monkeypatch.setattr(extract_global, "main", fail)


def test_bad_inputs_fail_before_matching(dataset, tmp_path, no_work):
    ds = tmp_path / "7scenes"
    shutil.copytree(dataset, ds)
    model = ds / sevenscenes.SFM_DIR / SCENE / "triangulated"
    (model / "images.bin").unlink()
    with pytest.raises(FileNotFoundError, match=str(model / "images.bin")):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    shutil.copy(dataset / sevenscenes.SFM_DIR / SCENE / "triangulated/images.bin", model)
    pairs = sevenscenes.scene_paths(ds, SCENE)["retrieval"]
    pairs.write_text(pairs.read_text() + "seq-03/frame-000000.color.png a b\n")
    with pytest.raises(ValueError, match=rf"{pairs.name}:\d+"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    # --query_pairs replaces the DenseVLAD file (a folder of <scene>_*.txt)
    own = tmp_path / "pairs"
    own.mkdir()
    shutil.copy(dataset / sevenscenes.RETRIEVAL_DIR / f"{SCENE}_top10.txt", own / f"{SCENE}_mine.txt")
    with pytest.raises(AssertionError, match="work started"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, query_pairs=own, weights="random")
    record = json.loads((tmp_path / "out" / SCENE / "pipeline.json").read_text())
    assert record["query_pairs"] == str(own / f"{SCENE}_mine.txt")
    # without pairs the scene goes to the retrieval step (after the reference step)
    pairs.unlink()
    with pytest.raises(AssertionError, match="work started"):
        pipeline.main(outputs=tmp_path / "out2", dataset=ds, weights="random")
    assert (tmp_path / "out2" / SCENE / "query_list_with_intrinsics.txt").exists()
    record = json.loads((tmp_path / "out2" / SCENE / "pipeline.json").read_text())
    assert record["query_pairs"] == "retrieval"


def test_cli_help():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.pipelines.sevenscenes", "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ("--dataset", "--scenes", "--query_pairs", "--num_covis", "--num_loc",
                 "--outputs", "--conf", "--weights", "--overwrite", "--dataset_root",
                 "--variant", "redkitchen", "use_dense_depth"):
        assert flag in out.stdout


def test_refuses_torchrun(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError, match="torchrun"):
        pipeline.main(outputs=tmp_path / "out")
    assert not (tmp_path / "out").exists()
