"""End to end: the Aachen v1.1 pipeline on the small embedded dataset.

* with exact ground-truth features/matches written where the matching steps put theirs (the
  steps then find every pair done and skip), triangulation + localization must localize every
  day and night query within (0.25 m, 2 deg);
* with random weights (threshold 0, garbage matches) every step runs, writes its outputs in the
  documented formats, and a second run resumes (skips) instead of redoing work;
* a missing or malformed dataset fails naming the file before any matching.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from casp_hloc import match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import aachen as aachen_ds, mini_aachen
from casp_hloc.datasets import read_manifest
from casp_hloc.pipelines import aachen as pipeline
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs
from casp_hloc.utils.poses import read_poses

ROOT = Path(__file__).resolve().parents[1]
STEPS = ["check_dataset", "covisibility_pairs", "match_database", "triangulation",
         "match_queries", "localization", "view", "evaluate"]
FAST = {"matcher": {"num_workers": 0, "model": {"threshold": 0.0}}}  # random weights: keep matches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mini_aachen.main(dataset_root=tmp_path_factory.mktemp("datasets"), variant="small")


def _write_ground_truth_matches(dataset: Path, outputs: Path, num_covis: int,
                                variant: str = "small") -> dict:
    """Exact tracks of the synthetic scene written as the pipeline's four h5 files (database
    features + all database pairs; database + query features + all query-database pairs)."""
    scene, db, day, night = mini_aachen.build_views(mini_aachen.VARIANTS[variant])
    views = db + day + night
    tracks = scene.make_tracks(views, num_points=3000, seed=3)
    _, conf = pipeline.resolve_conf(None, mini=True)
    paths = pipeline.output_paths(outputs, conf, num_covis,
                                  dataset / read_manifest(dataset)["query_pairs"])
    outputs.mkdir(parents=True, exist_ok=True)
    n_db = len(db)
    for i, v in enumerate(views):
        kp = tracks.keypoints[i]
        files = [paths["query_features"]] + ([paths["features"]] if i < n_db else [])
        for f in files:
            h5.write_features(f, v.name, kp, np.ones(len(kp), np.float32), (v.width, v.height))

    def write(path, i, j):
        m = tracks.matches(i, j)
        m0 = np.full(len(tracks.keypoints[i]), -1, np.int32)
        m0[m[:, 0]] = m[:, 1]
        h5.write_matches(path, views[i].name, views[j].name, m0, (m0 >= 0).astype(np.float32))

    for i in range(n_db):
        for j in range(i + 1, n_db):
            write(paths["sfm_matches"], i, j)
    for i in range(n_db, len(views)):
        for j in range(n_db):
            write(paths["loc_matches"], i, j)
    return paths


def test_ground_truth_matches_localize_every_query(dataset, tmp_path):
    outputs = tmp_path / "out"
    paths = _write_ground_truth_matches(dataset, outputs, num_covis=3)
    _, conf = pipeline.resolve_conf(None, mini=True)
    results = pipeline.main(outputs=outputs, dataset=dataset, num_covis=3,
                            conf=merge(conf, {"matcher": {"num_workers": 0}}), weights="random")
    assert results == paths["results"]
    ev = json.loads((outputs / "eval.json").read_text())
    assert set(ev) == {"thresholds", "day", "night"}
    assert ev["thresholds"] == [[0.25, 2], [0.5, 5], [5, 10]]
    assert ev["day"] == [1.0, 1.0, 1.0] and ev["night"] == [1.0, 1.0, 1.0]
    details = json.loads((outputs / "eval_details.json").read_text())
    errors = [e for g in details.values() for e in g["errors_deg_m"].values()]
    assert len(errors) == 4 and all(e[1] < 0.01 and e[0] < 0.1 for e in errors)
    # submission: one line per query, basename + 7 numbers (visuallocalization.net format)
    lines = results.read_text().splitlines()
    manifest = read_manifest(dataset)
    assert len(lines) == sum(manifest["num_queries"].values())
    for line in lines:
        name, *vals = line.split()
        assert "/" not in name and name.startswith("IMG_") and len(vals) == 7
        assert abs(np.linalg.norm(np.array(vals[:4], float)) - 1) < 1e-6
    timings = json.loads((outputs / "timings.json").read_text())
    assert set(STEPS) <= set(timings) and timings["total"] >= timings["triangulation"]


@pytest.mark.parametrize("variant", ["small_poses_only", "small_day_only"])
def test_poses_only_model_and_day_only_dataset(tmp_path, variant, caplog):
    """A reference model without 3D points gets database pairs from the poses; a dataset
    without night queries (empty night list) runs, and only its day queries are evaluated."""
    dataset = mini_aachen.main(dataset_root=tmp_path / "datasets", variant=variant)
    manifest = read_manifest(dataset)
    layout = aachen_ds.check_layout(dataset)
    outputs = tmp_path / "out"
    paths = _write_ground_truth_matches(dataset, outputs, num_covis=3, variant=variant)
    _, conf = pipeline.resolve_conf(None, mini=True)
    with caplog.at_level("INFO", logger="casp_hloc"):
        results = pipeline.main(outputs=outputs, dataset=dataset, num_covis=3,
                                conf=merge(conf, {"matcher": {"num_workers": 0}}),
                                weights="random")
    ev = json.loads((outputs / "eval.json").read_text())
    lines = results.read_text().splitlines()
    assert len(lines) == sum(manifest["num_queries"].values())
    sfm_pairs = parse_pairs(paths["sfm_pairs"])
    if variant == "small_poses_only":
        assert layout["num_points3D"] == 0 and manifest["num_points3D"] == 0
        assert "has no 3D points" in caplog.text and "from the poses" in caplog.text
        assert len(sfm_pairs) >= manifest["num_db"] - 1  # every image paired
        assert {n for p in sfm_pairs for n in p} == {
            v.name for v in mini_aachen.build_views(mini_aachen.VARIANTS[variant])[1]}
        assert ev["day"] == [1.0, 1.0, 1.0] and ev["night"] == [1.0, 1.0, 1.0]
    else:
        assert layout["num_queries"] == {"day": 2, "night": 0}
        assert "night query list" in caplog.text and "is empty" in caplog.text
        assert set(ev) == {"thresholds", "day"} and ev["day"] == [1.0, 1.0, 1.0]
    summary = json.loads(Path(f"{results}_summary.json").read_text())
    assert summary["num_localized"] == len(lines) and summary["num_fallback"] == 0


def test_pairs_from_poses_picks_near_cameras_looking_alike(tmp_path):
    from casp_hloc import colmap, pairs_from_poses
    from casp_hloc.synthetic import look_at

    cam = {"model": "PINHOLE", "width": 100, "height": 80, "params": [80.0, 80.0, 50.0, 40.0]}
    rows = []
    for k, x in enumerate([0.0, 1.0, 2.0, 3.0, 10.0]):  # a row of cameras looking along +y
        R, t = look_at(np.array([x, 0.0, 0.0]), np.array([x, 5.0, 0.0]))
        rows.append((k + 1, f"c{k}.jpg", 1, R, t))
    R, t = look_at(np.array([0.5, 0.0, 0.0]), np.array([0.5, -5.0, 0.0]))  # near, looking back
    rows.append((6, "back.jpg", 1, R, t))
    model = colmap.write_model(tmp_path / "m", {1: cam}, rows)
    out = pairs_from_poses.main(model, tmp_path / "p.txt", num_matched=2, max_angle=45)
    got = {}
    for line in out.read_text().splitlines():
        a, b = line.split()
        got.setdefault(a, []).append(b)
    assert got["c0.jpg"] == ["c1.jpg", "c2.jpg"]   # nearest first; back.jpg is nearer but opposed
    assert got["c4.jpg"] == ["c3.jpg", "c2.jpg"]
    assert sorted(got["back.jpg"]) == ["c0.jpg", "c1.jpg"]  # nobody looks alike: filled by distance
    out = pairs_from_poses.main(model, tmp_path / "q.txt", num_matched=2, fill=False)
    assert "back.jpg" not in out.read_text()
    # hloc's keyword and flag name for the angle: back.jpg (180 deg off) pairs only at 180
    out = pairs_from_poses.main(model, tmp_path / "r.txt", num_matched=2, fill=False,
                                rotation_threshold=180)
    assert "back.jpg" in out.read_text()
    out = pairs_from_poses.cli(["--model", str(model), "--output", str(tmp_path / "s.txt"),
                                "--num_matched", "2", "--no_fill", "--rotation_threshold", "180"])
    assert out.read_text() == (tmp_path / "r.txt").read_text()


def test_random_weights_end_to_end_then_resume(dataset, tmp_path):
    outputs = tmp_path / "out"
    # one retrieved image per query keeps this test short
    pairs = tmp_path / "pairs-query-top1.txt"
    seen, lines = set(), []
    for line in (dataset / read_manifest(dataset)["query_pairs"]).read_text().splitlines():
        if line.split()[0] not in seen:
            seen.add(line.split()[0])
            lines.append(line)
    pairs.write_text("\n".join(lines))  # no trailing newline, like hloc's shipped files
    _, conf = pipeline.resolve_conf(None, mini=True)
    conf = merge(conf, FAST)
    kwargs = dict(outputs=outputs, dataset=dataset, num_covis=1, query_pairs=pairs, conf=conf,
                  weights="random")
    results = pipeline.main(**kwargs)
    paths = pipeline.output_paths(outputs, conf, 1, pairs)
    for key in ("sfm_pairs", "features", "sfm_matches", "query_features", "loc_matches", "results",
                "eval", "timings", "record", "view"):
        assert paths[key].exists(), key
    assert (paths["sfm"] / "images.bin").exists()
    poses = read_poses(results)  # parses (garbage matches may localize nothing)
    page = paths["view"].read_text()  # the 3D view holds every query of the submission
    assert poses and all(json.dumps(name) in page for name in poses)
    assert (paths["sfm"] / "model.html").exists()  # triangulation's own view
    ev = json.loads(paths["eval"].read_text())
    assert set(ev) == {"thresholds", "day", "night"}
    assert all(len(ev[g]) == 3 and all(0.0 <= r <= 1.0 for r in ev[g]) for g in ("day", "night"))
    assert all(a <= b for g in ("day", "night") for a, b in zip(ev[g], ev[g][1:]))
    assert h5.read_provenance(paths["loc_matches"]) is not None
    # query keypoints are new, database keypoints the fixed ones of the mapping step
    name = next(n for n, _ in parse_pairs(pairs))
    db_name = next(r for q, r in parse_pairs(pairs) if q == name)
    np.testing.assert_array_equal(h5.read_keypoints(paths["query_features"], db_name),
                                  h5.read_keypoints(paths["features"], db_name))

    stamps = {k: paths[k].stat().st_mtime_ns for k in ("sfm_pairs", "features", "sfm_matches",
                                                       "loc_matches")}
    pipeline.main(**kwargs)  # resume: nothing is redone
    assert {k: paths[k].stat().st_mtime_ns for k in stamps} == stamps
    timings = json.loads(paths["timings"].read_text())
    assert "covisibility_pairs" in timings["skipped_steps"]
    # another conf on the same outputs is refused before any work, naming --overwrite
    with pytest.raises(ValueError, match="--overwrite"):
        pipeline.main(**{**kwargs, "conf": merge(conf, {"matcher": {"model": {"threshold": 0.5}}})})


@pytest.fixture
def no_matching(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("matching started before the dataset was checked")
    monkeypatch.setattr(match_pairs, "main", fail)


@pytest.mark.parametrize("remove", ["queries/night_time_queries_with_intrinsics.txt",
                                    "3D-models/aachen_v_1_1/images.bin",
                                    "images_upright/db"])
def test_missing_dataset_file_fails_before_matching(dataset, tmp_path, no_matching, remove):
    ds = tmp_path / "aachen_v1.1"
    shutil.copytree(dataset, ds)
    target = ds / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(FileNotFoundError) as err:
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    assert str(target) in str(err.value)
    assert not list((tmp_path / "out").glob("*.h5"))


def test_malformed_inputs_fail_before_matching(dataset, tmp_path, no_matching):
    ds = tmp_path / "aachen_v1.1"
    shutil.copytree(dataset, ds)
    pairs = ds / read_manifest(ds)["query_pairs"]
    pairs.write_text(pairs.read_text() + "query/day/nexus5x/IMG_x.jpg\n")
    with pytest.raises(ValueError, match=rf"{pairs.name}:\d+"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    first_query = pairs.read_text().split()[0]
    pairs.write_text(f"{first_query} db/missing.jpg\n")
    with pytest.raises(FileNotFoundError, match="db/missing.jpg"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    pairs.write_text("query/day/nexus5x/IMG_unlisted.jpg db/1000.jpg\n")
    with pytest.raises(ValueError, match="No pair of .* starts with a query of the day/night lists"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    (ds / "casp_hloc_mini.json").unlink()  # now a "real" dataset: the pairs must be given
    with pytest.raises(ValueError, match="--query_pairs is required"):
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        pipeline.main(outputs=tmp_path / "out", dataset=tmp_path / "nowhere", query_pairs=pairs)
    # #24 item 14: a missing dataset said "--query_pairs is required"
    with pytest.raises(FileNotFoundError, match="Aachen dataset folder does not exist: .*nowhere"):
        pipeline.main(outputs=tmp_path / "out", dataset=tmp_path / "nowhere")


def test_pairs_of_unlisted_queries_are_skipped(dataset, tmp_path, no_matching):
    """hloc's netvlad50 file names more query images than the day/night lists: their pairs are
    dropped (warning) before the image check and matching, even if their images are absent."""
    ds = tmp_path / "aachen_v1.1"
    shutil.copytree(dataset, ds)
    pairs = ds / read_manifest(ds)["query_pairs"]
    listed = parse_pairs(pairs)
    pairs.write_text(pairs.read_text() + "query/day/nexus5x/IMG_unlisted.jpg db/1000.jpg\n")
    with pytest.raises(AssertionError, match="matching started"):  # got past every check
        pipeline.main(outputs=tmp_path / "out", dataset=ds, weights="random")
    kept = tmp_path / "out" / f"{pairs.stem}_listed.txt"
    assert parse_pairs(kept) == listed


def test_cli_help():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.pipelines.aachen", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ("--dataset", "--outputs", "--num_covis", "--query_pairs", "--conf", "--weights",
                 "--overwrite", "--dataset_root", "--variant"):
        assert flag in out.stdout


def test_refuses_torchrun(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError, match="torchrun"):
        pipeline.main(outputs=tmp_path / "out")
    assert not (tmp_path / "out").exists()
