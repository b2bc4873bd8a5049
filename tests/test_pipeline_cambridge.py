"""End to end: the Cambridge Landmarks pipeline on the small embedded dataset.

* with exact ground-truth features/matches written where the matching steps put theirs (the
  steps then find every pair done and skip), the rescaled reference, triangulation and
  localization must localize every test image within (1 cm, 0.1 deg);
* with random weights (threshold 0, garbage matches) on the dataset without its manifest (a
  "real" one: no pairs given, so the retrieval step computes them) every step runs, writes its
  outputs in the documented formats, and a second run resumes instead of redoing work;
* a missing or malformed input fails naming the file before any matching; a test image without
  a pose counts as failed in the medians.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from casp_hloc import colmap, extract_global, match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import MANIFEST, mini_cambridge, read_manifest
from casp_hloc.evaluate import evaluate
from casp_hloc.pipelines import cambridge as pipeline, scene_loc
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_image_list, parse_pairs
from casp_hloc.utils.poses import read_poses

from scene_truth import write_ground_truth_matches

ROOT = Path(__file__).resolve().parents[1]
SCENE = "ShopFacade"
STEPS = ["check_dataset", f"{SCENE}/reference", f"{SCENE}/covisibility_pairs",
         f"{SCENE}/match_database", f"{SCENE}/triangulation", f"{SCENE}/match_queries",
         f"{SCENE}/localization", "evaluate"]
FAST = {"matcher": {"num_workers": 0, "model": {"threshold": 0.0}}}  # random weights: keep matches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_cambridge.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


def _mini_conf(**overrides) -> dict:
    _, conf = pipeline.resolve_conf(None, mini=True)
    return merge(conf, overrides)


def _pairs(dataset: Path) -> Path:
    return scene_loc.resolve_query_pairs(dataset / read_manifest(dataset)["query_pairs"], SCENE, 1)


def test_ground_truth_matches_localize_every_query(dataset, tmp_path):
    outputs = tmp_path / "out"
    conf = _mini_conf(matcher={"num_workers": 0}, num_covis=3)
    paths = pipeline.output_paths(outputs, SCENE, conf, _pairs(dataset))
    scene, train, test = mini_cambridge.build_views(mini_cambridge.VARIANTS["small"])
    write_ground_truth_matches(scene, train, test, paths)
    results = pipeline.main(outputs=outputs, dataset=dataset, conf=conf, weights="random")
    assert results == {SCENE: paths["results"]} and paths["results"] == outputs / SCENE / "results.txt"
    ev = json.loads((outputs / "eval.json").read_text())
    assert ev["thresholds"] == [[0.01, 1], [0.02, 2], [0.03, 3], [0.05, 5], [0.25, 2], [0.5, 5],
                                [5, 10]]
    e = ev["scenes"][SCENE]
    assert e["recall"] == [1.0] * 7 and e["num_queries"] == len(test) == e["num_results"]
    assert e["num_fallback"] == 0 and e["missing"] == []
    assert e["median_translation_m"] < 0.01 and e["median_rotation_deg"] < 0.1
    details = json.loads((outputs / "eval_details.json").read_text())[SCENE]
    assert set(details) == {x.name for x in test}
    assert all(t < 0.01 and r < 0.1 for r, t in details.values())
    # hloc's results format: the name relative to the scene folder, then qw qx qy qz tx ty tz
    lines = results[SCENE].read_text().splitlines()
    assert sorted(line.split()[0] for line in lines) == sorted(x.name for x in test)
    assert all(len(line.split()) == 8 for line in lines)
    # the "1024px" cameras (2x here) were rescaled to the image size, for queries and database
    for name, cam in parse_image_list(paths["query_list"]):
        x = next(v for v in test if v.name == name)
        assert cam["model"] == "SIMPLE_RADIAL" and (cam["width"], cam["height"]) == (x.width, x.height)
        np.testing.assert_allclose(cam["params"], [x.K[0, 0], x.K[0, 2], x.K[1, 2], 0.0])
    ref = colmap.read_model(paths["reference"], with_points2D=False)
    assert {im.name for im in ref.images.values()} == {x.name for x in train}
    assert all((c["width"], c["height"]) == (x.width, x.height) for c in ref.cameras.values())
    timings = json.loads((outputs / "timings.json").read_text())
    assert set(STEPS) <= set(timings) and "dataset" not in timings
    record = json.loads(paths["record"].read_text())
    assert record["scene"] == SCENE and record["conf"]["num_covis"] == 3


def test_random_weights_with_retrieval_end_to_end_then_resume(dataset, tmp_path):
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    (ds / MANIFEST).unlink()  # a "real" dataset: no pairs given -> the retrieval step
    outputs = tmp_path / "out"
    conf = _mini_conf(**FAST)
    kwargs = dict(outputs=outputs, dataset=ds, num_covis=1, num_loc=1, conf=conf,
                  weights="random")
    results = pipeline.main(**kwargs)
    resolved = merge(conf, {"num_covis": 1, "num_loc": 1})
    paths = pipeline.output_paths(outputs, SCENE, resolved, None)
    assert paths["loc_matches"].name == "matches-casp_cambridge_mini_pairs-query-casp_gem1.h5"
    for key in ("query_list", "global_features", "retrieval_pairs", "sfm_pairs", "features",
                "sfm_matches", "query_features", "loc_matches", "results", "record"):
        assert paths[key].exists(), key
    assert (paths["sfm"] / "images.bin").exists() and (paths["reference"] / "images.bin").exists()
    test = parse_image_list(paths["query_list"], with_intrinsics=False)
    retrieved = parse_pairs(paths["retrieval_pairs"])
    assert [q for q, _ in retrieved] == test and all(r.startswith(("seq1/", "seq3/"))
                                                     for _, r in retrieved)
    assert len(read_poses(results[SCENE])) == len(test)  # localized or fallback, one line each
    ev = json.loads((outputs / "eval.json").read_text())["scenes"][SCENE]
    assert len(ev["recall"]) == 7 and all(0 <= r <= 1 for r in ev["recall"])
    assert all(a <= b for a, b in zip(ev["recall"][:4], ev["recall"][1:4]))
    # query keypoints are new, database keypoints the fixed ones of the mapping step
    q, r = retrieved[0]
    np.testing.assert_array_equal(h5.read_keypoints(paths["query_features"], r),
                                  h5.read_keypoints(paths["features"], r))
    assert h5.read_provenance(paths["loc_matches"]) is not None

    stamps = {k: paths[k].stat().st_mtime_ns for k in ("query_list", "global_features",
                                                       "retrieval_pairs", "sfm_pairs", "features",
                                                       "sfm_matches", "loc_matches")}
    pipeline.main(**kwargs)  # resume: nothing is redone
    assert {k: paths[k].stat().st_mtime_ns for k in stamps} == stamps
    timings = json.loads((outputs / "timings.json").read_text())
    assert {f"{SCENE}/reference", f"{SCENE}/retrieval",
            f"{SCENE}/covisibility_pairs"} <= set(timings["skipped_steps"])
    # another conf on the same outputs is refused before any work, naming --overwrite
    with pytest.raises(ValueError, match="--overwrite"):
        pipeline.main(**{**kwargs, "conf": merge(conf, {"matcher": {"model": {"threshold": 0.5}}})})


@pytest.fixture
def no_work(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("work started before the inputs were checked")
    monkeypatch.setattr(match_pairs, "main", fail)
    monkeypatch.setattr(extract_global, "main", fail)


@pytest.mark.parametrize("remove", [
    f"CambridgeLandmarks_Colmap_Retriangulated_1024px/{SCENE}/empty_all/cameras.txt",
    f"CambridgeLandmarks_Colmap_Retriangulated_1024px/{SCENE}/list_query.txt",
    f"{SCENE}/seq1/frame00002.png"])
def test_missing_dataset_file_fails_before_matching(dataset, tmp_path, no_work, remove):
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    (ds / remove).unlink()
    with pytest.raises(FileNotFoundError) as err:
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    assert str(ds / remove) in str(err.value)
    assert not list((tmp_path / "out").rglob("*.h5"))


def test_query_pairs_are_checked_before_matching(dataset, tmp_path, no_work):
    ds = tmp_path / "cambridge"
    shutil.copytree(dataset, ds)
    pairs = _pairs(ds)
    good = pairs.read_text()
    pairs.write_text(good + "seq2/frame00001.png\n")
    with pytest.raises(ValueError, match=rf"{pairs.name}:\d+"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    pairs.write_text("seq1/frame00001.png seq1/frame00002.png\n")  # no test image first
    with pytest.raises(ValueError, match="No pair of .* is \\(test image"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    # pairs of other images are dropped (warning), the rest goes on to matching
    pairs.write_text(good + "seq2/frame00001.png seq2/frame00002.png\n")
    with pytest.raises(AssertionError, match="work started"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    assert parse_pairs(tmp_path / "out" / SCENE / f"{pairs.stem}_listed.txt") == parse_pairs(
        dataset.joinpath(read_manifest(dataset)["query_pairs_file"][SCENE]))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        pipeline.main(outputs=tmp_path / "out2", dataset=ds, query_pairs=tmp_path / "none.txt")
    with pytest.raises(FileNotFoundError, match="Cambridge dataset folder does not exist"):
        pipeline.main(outputs=tmp_path / "out2", dataset=tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="KingsCollege is incomplete"):
        pipeline.main(outputs=tmp_path / "out2", dataset=ds, scenes=[SCENE, "KingsCollege"])


def test_query_pairs_resolution(tmp_path):
    for scene in ("A", "B"):
        (tmp_path / "folder" / scene).mkdir(parents=True)
        (tmp_path / "folder" / scene / "pairs-query-netvlad10.txt").write_text("")
        (tmp_path / "flat").mkdir(exist_ok=True)
        (tmp_path / "flat" / f"{scene}_top10.txt").write_text("")
    resolve = scene_loc.resolve_query_pairs
    assert resolve(tmp_path / "folder", "A", 2) == tmp_path / "folder/A/pairs-query-netvlad10.txt"
    assert resolve(tmp_path / "flat", "B", 2) == tmp_path / "flat/B_top10.txt"
    assert resolve(str(tmp_path / "folder/{scene}/pairs-query-netvlad10.txt"), "B", 2) == \
        tmp_path / "folder/B/pairs-query-netvlad10.txt"
    assert resolve(tmp_path / "flat/A_top10.txt", "A", 1) == tmp_path / "flat/A_top10.txt"
    with pytest.raises(ValueError, match="One query pairs file .* for 2 scenes"):
        resolve(tmp_path / "flat/A_top10.txt", "A", 2)
    with pytest.raises(FileNotFoundError, match="holds none of"):
        resolve(tmp_path / "flat", "C", 1)
    (tmp_path / "flat" / "A.txt").write_text("")
    with pytest.raises(FileNotFoundError, match=r"holds several \(A.txt, A_top10.txt\)"):
        resolve(tmp_path / "flat", "A", 1)
    with pytest.raises(FileNotFoundError, match="from the pattern"):
        resolve(str(tmp_path / "{scene}.txt"), "Z", 1)


def test_missing_queries_count_as_failed(dataset, tmp_path):
    """hloc's evaluation: a test image without a pose is 180 deg / infinitely far, in the
    medians and the percentages, and names are matched exactly (basenames repeat across
    sequences)."""
    info = pipeline.BENCHMARK.check_layout(dataset)[SCENE]
    gt = scene_loc.ground_truth(info)
    name0, name1 = info["test_names"]
    res = tmp_path / "results.txt"
    q, t = gt[name0]
    res.write_text(f"{name0} " + " ".join(str(v) for v in (*q, *(t + [0.025, 0, 0]))) + "\n")
    ev = scene_loc.evaluate_scenes({SCENE: info}, {SCENE: res}, "cambridge",
                                   scene_loc.root_paths(tmp_path))
    e = ev["scenes"][SCENE]
    assert e["missing"] == [name1] and e["num_results"] == 1 and e["num_queries"] == 2
    assert e["median_translation_m"] is None  # median of (0.025, inf)
    assert e["recall"] == [0.0, 0.0, 0.5, 0.5, 0.5, 0.5, 0.5]
    details = json.loads((tmp_path / "eval_details.json").read_text())[SCENE]
    assert details[name1] == [180.0, None] and abs(details[name0][1] - 0.025) < 1e-9
    assert "inf / 180.00" not in scene_loc.results_table(ev) and "inf" in scene_loc.results_table(ev)
    # a result for another sequence's frame of the same basename is not taken for it
    other = name1.replace("seq2/", "seq9/")
    res.write_text(res.read_text() + f"{other} " + " ".join(str(v) for v in (*q, *t)) + "\n")
    report = evaluate(res, gt, "cambridge", exact_names=True, missing_in_medians=True)
    assert report["missing"] == [name1]
    assert report["median_rotation_deg"] == pytest.approx(90.0, abs=1e-6)  # median of (0, 180)
    assert evaluate(res, gt, "cambridge")["missing"] == []  # the basename rule would match it


def test_cli_help_and_scene_choices():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.pipelines.cambridge", "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ("--dataset", "--scenes", "--query_pairs", "--num_covis", "--num_loc",
                 "--outputs", "--conf", "--weights", "--overwrite", "--dataset_root",
                 "--variant", "KingsCollege", "GreatCourt"):
        assert flag in out.stdout
    with pytest.raises(SystemExit):
        pipeline.build_parser().parse_args(["--scenes", "Shop"])


def test_refuses_torchrun(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError, match="torchrun"):
        pipeline.main(outputs=tmp_path / "out")
    assert not (tmp_path / "out").exists()
