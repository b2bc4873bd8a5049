"""triangulation.main: known poses + exact matches in hloc files -> exact 3D points."""
import json
import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import colmap, triangulation
from casp_hloc.synthetic import make_scene, orbit_views, write_tracks
from casp_hloc.utils import h5, keypoint_sets

FAST = {"num_threads": 1}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("tri")
    scene = make_scene(seed=1)
    views = orbit_views(5, width=320, height_px=240, seed=1, jitter=0.1)
    tracks = scene.make_tracks(views, num_points=1500, seed=1)
    pairs = write_tracks(tracks, views, d / "feats.h5", d / "matches.h5",
                         pairs_file=d / "pairs.txt")
    ref = colmap.write_model(d / "ref", {i + 1: v.camera for i, v in enumerate(views)},
                             [(i + 1, v.name, i + 1, v.R, v.t) for i, v in enumerate(views)])
    return d, views, tracks, ref, pairs


def _check_points(sfm_dir, views, tracks, tol):
    model = colmap.read_model(sfm_dir)
    n = 0
    for i, v in enumerate(views):
        im = model.image_by_name(v.name)
        sel = im.point3D_ids >= 0
        err = np.linalg.norm(model.lookup_xyz(im.point3D_ids[sel])
                             - tracks.points3D[tracks.point_ids[i][sel]], axis=1)
        assert err.max() < tol
        n += sel.sum()
    return model, n


@pytest.mark.parametrize("conf", ["default", "ransac", "no_verification"])
def test_triangulation_recovers_points(setup, tmp_path, conf):
    d, views, tracks, ref, _ = setup
    out = triangulation.main(tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5",
                             d / "matches.h5", conf={**triangulation.confs[conf], **FAST})
    assert out == tmp_path / "sfm"
    model, n_obs = _check_points(out, views, tracks, tol=1e-4)
    n_multi = (np.bincount(np.concatenate(tracks.point_ids)) >= 3).sum()
    assert len(model.point3D_ids) >= 0.98 * n_multi
    rec = json.loads((out / "triangulation.json").read_text())
    assert rec["conf"]["verification"] == triangulation.confs[conf]["verification"]
    assert rec["stats"]["num_points3D"] == len(model.point3D_ids)
    assert rec["stats"]["mean_reprojection_error"] < 1e-3
    # poses are unchanged
    for v in views:
        np.testing.assert_allclose(model.image_by_name(v.name).R, v.R, atol=1e-12)


def test_epipolar_filter_removes_wrong_matches(setup, tmp_path):
    d, views, tracks, ref, pairs = setup
    rng = np.random.default_rng(0)
    matches = tmp_path / "noisy.h5"
    n_bad = 0
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            m0 = np.full(len(tracks.keypoints[i]), -1, np.int32)
            m = tracks.matches(i, j)
            m0[m[:, 0]] = m[:, 1]
            free0 = np.flatnonzero(m0 < 0)
            free1 = np.setdiff1d(np.arange(len(tracks.keypoints[j])), m[:, 1])
            k = min(30, len(free0), len(free1))
            m0[rng.choice(free0, k, replace=False)] = rng.choice(free1, k, replace=False)
            n_bad += k
            h5.write_matches(matches, views[i].name, views[j].name, m0,
                             np.ones(len(m0), np.float32))
    out = triangulation.main(tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5", matches,
                             conf=FAST, max_epipolar_error=1.0)
    rec = json.loads((out / "triangulation.json").read_text())
    assert rec["conf"]["max_epipolar_error"] == 1.0
    ver = rec["stats"]["verification"]
    n_true = sum(len(tracks.matches(i, j)) for i in range(5) for j in range(i + 1, 5))
    assert n_true <= ver["inliers"] < n_true + 0.2 * n_bad
    _check_points(out, views, tracks, tol=1e-4)


def test_resume_and_conf_change(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    args = (tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5", d / "matches.h5")
    triangulation.main(*args, conf=FAST)
    stamp = (tmp_path / "sfm" / "points3D.bin").stat().st_mtime_ns
    view = tmp_path / "sfm" / "model.html"  # the 3D view, written with the model
    assert str(len(views)) + " cameras" in view.read_text()
    view.unlink()
    triangulation.main(*args, conf=FAST)  # same conf: nothing redone but a missing view
    assert (tmp_path / "sfm" / "points3D.bin").stat().st_mtime_ns == stamp
    assert view.exists()
    with pytest.raises(ValueError, match="overwrite"):
        triangulation.main(*args, conf=FAST, max_epipolar_error=2.0)
    triangulation.main(*args, conf=FAST, max_epipolar_error=2.0, overwrite=True)
    rec = json.loads((tmp_path / "sfm" / "triangulation.json").read_text())
    assert rec["conf"]["max_epipolar_error"] == 2.0


def test_no_matches_gives_empty_model(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    matches = tmp_path / "empty.h5"
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            n = len(tracks.keypoints[i])
            h5.write_matches(matches, views[i].name, views[j].name, np.full(n, -1, np.int32),
                             np.zeros(n, np.float32))
    out = triangulation.main(tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5", matches,
                             conf=FAST)
    rec = json.loads((out / "triangulation.json").read_text())
    assert rec["stats"]["num_points3D"] == 0 and rec["stats"]["num_reg_images"] == len(views)
    assert "0 points" in (out / "model.html").read_text()  # an empty model still has its view


def test_bad_inputs_are_named(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    bad_pairs = tmp_path / "pairs.txt"
    bad_pairs.write_text(f"{views[0].name} unknown.png\n")
    with pytest.raises(ValueError, match="unknown.png"):
        triangulation.main(tmp_path / "a", ref, None, bad_pairs, d / "feats.h5", d / "matches.h5",
                           conf=FAST)
    other = tmp_path / "other.h5"
    h5.write_matches(other, views[0].name, views[1].name,
                     np.full(len(tracks.keypoints[0]), -1, np.int32),
                     np.zeros(len(tracks.keypoints[0]), np.float32))
    with pytest.raises(ValueError, match="missing from the matches"):
        triangulation.main(tmp_path / "b", ref, None, d / "pairs.txt", d / "feats.h5", other,
                           conf=FAST)
    with pytest.raises(FileNotFoundError, match="reference model"):
        triangulation.main(tmp_path / "c", tmp_path / "nope", None, d / "pairs.txt", d / "feats.h5",
                           d / "matches.h5")
    with pytest.raises(ValueError, match="Unknown configuration key"):
        triangulation.main(tmp_path / "d", ref, None, d / "pairs.txt", d / "feats.h5",
                           d / "matches.h5", conf={"max_error": 3})


def test_cli(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    r = subprocess.run([sys.executable, "-m", "casp_hloc.triangulation", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--max_epipolar_error" in r.stdout
    out = triangulation.cli(["--sfm_dir", str(tmp_path / "sfm"), "--reference_model", str(ref),
                             "--pairs", str(d / "pairs.txt"), "--features", str(d / "feats.h5"),
                             "--matches", str(d / "matches.h5"), "--conf", "strict",
                             "num_threads=1", "mapper.triangulation.min_angle=2.0"])
    rec = json.loads((out / "triangulation.json").read_text())
    assert rec["conf"]["max_epipolar_error"] == 2.0
    assert rec["conf"]["mapper"]["triangulation"]["min_angle"] == 2.0


@pytest.mark.parametrize("keyword, verification", [("skip_geometric_verification", "none"),
                                                   ("estimate_two_view_geometries", "ransac")])
def test_hloc_keywords_and_return_type(setup, tmp_path, keyword, verification):
    """hloc's call form: its keywords, and a pycolmap.Reconstruction back (for viz_3d) that
    still stands for the model directory."""
    import pycolmap
    d, views, tracks, ref, _ = setup
    model = triangulation.main(tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5",
                               d / "matches.h5", conf=FAST, **{keyword: True},
                               mapper_options={"triangulation": {"min_angle": 2.5}})
    assert isinstance(model, pycolmap.Reconstruction) and model.num_points3D() > 300
    assert model.num_reg_images() == len(views)
    rec = json.loads((model / "triangulation.json").read_text())
    assert rec["conf"]["verification"] == verification
    assert rec["conf"]["mapper"]["triangulation"]["min_angle"] == 2.5
    assert triangulation.main(tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5",
                              d / "matches.h5", conf=FAST, **{keyword: True},
                              mapper_options={"triangulation": {"min_angle": 2.5}}) == model.path
    with pytest.raises(ValueError, match="exclude each other"):
        triangulation.main(tmp_path / "x", ref, None, d / "pairs.txt", d / "feats.h5",
                           d / "matches.h5", skip_geometric_verification=True,
                           estimate_two_view_geometries=True)


def test_cli_takes_hlocs_flag_names(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    out = triangulation.cli(["--sfm_dir", str(tmp_path / "sfm"), "--reference_sfm_model", str(ref),
                             "--pairs", str(d / "pairs.txt"), "--features", str(d / "feats.h5"),
                             "--matches", str(d / "matches.h5"), "--skip_geometric_verification",
                             "num_threads=1"])
    assert json.loads((out / "triangulation.json").read_text())["conf"]["verification"] == "none"


def test_a_killed_rerun_is_redone_not_skipped(setup, tmp_path, monkeypatch):
    """#24 item 9 (triangulation): a run killed after it began replacing an earlier model of the
    same conf left a record that the next run took for a finished model."""
    d, views, tracks, ref, _ = setup
    args = (tmp_path / "sfm", ref, None, d / "pairs.txt", d / "feats.h5", d / "matches.h5")
    triangulation.main(*args, conf=FAST)

    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(triangulation, "_triangulate", killed)
    with pytest.raises(KeyboardInterrupt):
        triangulation.main(*args, conf=FAST, overwrite=True)
    monkeypatch.undo()
    rec = json.loads((tmp_path / "sfm" / "triangulation.json").read_text())
    assert rec["status"] == "running"
    stamp = (tmp_path / "sfm" / "points3D.bin").stat().st_mtime_ns
    triangulation.main(*args, conf=FAST)  # redone, not skipped
    assert (tmp_path / "sfm" / "points3D.bin").stat().st_mtime_ns != stamp
    rec = json.loads((tmp_path / "sfm" / "triangulation.json").read_text())
    assert "status" not in rec and rec["stats"]["num_points3D"] > 0


def test_keypoints_other_than_the_matches_index_are_refused(setup, tmp_path):
    """#24 item 2: a features file rebuilt after the matching (same counts, other points) gave
    matches whose indices point at other keypoints, silently. A matches file of ours records the
    keypoint sets it indexes; keypoints appended later (extend_keypoints) still pass."""
    import shutil

    d, views, tracks, ref, _ = setup
    matches, feats = tmp_path / "matches.h5", tmp_path / "feats.h5"
    shutil.copy(d / "matches.h5", matches)
    shutil.copy(d / "feats.h5", feats)
    names = [v.name for v in views]
    h5.write_provenance(matches, {keypoint_sets.KEYPOINT_SETS: keypoint_sets.keypoint_sets(feats, names)})
    kp, sc = h5.read_keypoints(feats, names[1]), h5.read_scores(feats, names[1])
    grown = np.concatenate([kp, [[5.0, 6.0]]]).astype(np.float32)
    h5.write_features(feats, names[1], grown, np.append(sc, 1.0), (320, 240))
    triangulation.main(tmp_path / "ok", ref, None, d / "pairs.txt", feats, matches, conf=FAST)
    h5.write_features(feats, names[1], kp[::-1].copy(), sc[::-1].copy(), (320, 240))
    with pytest.raises(ValueError, match=rf"matches.h5 indexes other keypoints of {names[1]} "
                                         r"than .*feats.h5"):
        triangulation.main(tmp_path / "bad", ref, None, d / "pairs.txt", feats, matches,
                           conf=FAST)


def test_a_reference_that_is_not_a_model_is_named(setup, tmp_path):
    d, views, tracks, ref, _ = setup
    (tmp_path / "notamodel").mkdir()
    with pytest.raises(ValueError, match=r"Cannot read a COLMAP model from .*notamodel"):
        triangulation.main(tmp_path / "sfm", tmp_path / "notamodel", None, d / "pairs.txt",
                           d / "feats.h5", d / "matches.h5", conf=FAST)
