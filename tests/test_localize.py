"""localize_sfm.main: held-out synthetic views localized from exact 2D-3D matches."""
import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import colmap, evaluate, localize_sfm, triangulation
from casp_hloc.localize_common import check_inputs_fit
from casp_hloc.synthetic import make_scene, orbit_views, write_tracks
from casp_hloc.utils import h5, keypoint_sets
from casp_hloc.utils.poses import read_poses, rotmat_to_qvec, write_poses

QUERIES = (2, 5)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("loc")
    scene = make_scene(seed=2)
    # odd, portrait image size on purpose (principal point at a half pixel)
    views = orbit_views(8, width=313, height_px=471, fov_deg=45, arc_deg=100, seed=2, jitter=0.1)
    tracks = scene.make_tracks(views, num_points=2500, seed=2)
    db = [i for i in range(len(views)) if i not in QUERIES]
    write_tracks(tracks, views, d / "feats.h5", d / "matches.h5",
                 pairs=[(i, j) for i in db for j in db if i < j], pairs_file=d / "pairs-db.txt")
    write_tracks(tracks, views, d / "feats.h5", d / "matches.h5",
                 pairs=[(q, i) for q in QUERIES for i in db], pairs_file=d / "pairs-loc.txt")
    ref = colmap.write_model(d / "ref", {k + 1: views[i].camera for k, i in enumerate(db)},
                             [(k + 1, views[i].name, k + 1, views[i].R, views[i].t)
                              for k, i in enumerate(db)])
    sfm = triangulation.main(d / "sfm", ref, None, d / "pairs-db.txt", d / "feats.h5",
                             d / "matches.h5", conf={"num_threads": 1})
    queries = d / "queries.txt"
    queries.write_text("".join(
        f"{views[q].name} PINHOLE 313 471 " + " ".join(map(str, views[q].camera["params"])) + "\n"
        for q in QUERIES))
    gt = write_poses(d / "gt.txt", {views[q].name: (views[q].qvec, views[q].t) for q in QUERIES})
    return d, views, sfm, queries, gt


@pytest.mark.parametrize("clustering", [False, True])
def test_localization_is_exact(setup, tmp_path, clustering):
    d, views, sfm, queries, gt = setup
    results = localize_sfm.main(sfm, queries, d / "pairs-loc.txt", d / "feats.h5", d / "matches.h5",
                                tmp_path / "poses.txt", covisibility_clustering=clustering)
    report = evaluate.evaluate(results, gt, "aachen")
    assert report["num_localized"] == len(QUERIES)
    for rot, trans in report["errors"].values():
        assert rot < 0.1 and trans < 0.01  # the bar
        # exact data: far tighter (a forgotten +0.5 px shift costs ~0.08 deg / ~1 cm here)
        assert rot < 0.005 and trans < 1e-3
    assert report["recall"] == [1.0, 1.0, 1.0]
    summary = json.loads((tmp_path / "poses.txt_summary.json").read_text())
    assert summary["num_localized"] == 2 and summary["failed"] == {}
    with open(tmp_path / "poses.txt_logs.pkl", "rb") as f:
        logs = pickle.load(f)
    log = logs["loc"][views[QUERIES[0]].name]
    assert log["status"] == "localized" and log["PnP_ret"]["num_inliers"] > 50


def _empty_matches(d, views, path):
    """A matches file where every query-db pair is empty (every query fails)."""
    db = [i for i in range(len(views)) if i not in QUERIES]
    for q in QUERIES:
        n = len(h5.read_keypoints(d / "feats.h5", views[q].name))
        for i in db:
            h5.write_matches(path, views[q].name, views[i].name, np.full(n, -1, np.int32),
                             np.zeros(n, np.float32))
    return path


def test_failed_queries_get_a_counted_fallback_line(setup, tmp_path):
    d, views, sfm, queries, gt = setup
    empty = _empty_matches(d, views, tmp_path / "empty.h5")
    results = localize_sfm.main(sfm, queries, d / "pairs-loc.txt", d / "feats.h5", empty,
                                tmp_path / "poses.txt")
    poses = read_poses(results)
    names = [views[q].name for q in QUERIES]
    assert sorted(poses) == sorted(names)  # one line per query
    summary = json.loads((tmp_path / "poses.txt_summary.json").read_text())
    assert summary["num_localized"] == 0 and summary["status_counts"]["no_matches"] == 2
    assert summary["num_fallback"] == 2 and sorted(summary["fallback"]) == sorted(names)
    assert summary["num_without_pose"] == 0
    # no matches anywhere: the fallback is the first retrieved database image's pose
    model = colmap.read_model(sfm)
    first = {}
    for line in (d / "pairs-loc.txt").read_text().splitlines():
        q, r = line.split()
        first.setdefault(q, r)
    for q in names:
        im = model.image_by_name(first[q])
        assert summary["fallback"][q].startswith(first[q])
        np.testing.assert_allclose(poses[q][0], rotmat_to_qvec(im.R), atol=1e-9)
        np.testing.assert_allclose(poses[q][1], im.t, atol=1e-9)
    with open(tmp_path / "poses.txt_logs.pkl", "rb") as f:
        log = pickle.load(f)["loc"][names[0]]
    assert log["status"] == "no_matches" and log["fallback"]["db"] == first[names[0]]
    # the evaluation sees the fallback poses (as a benchmark server would), not as missing
    report = evaluate.evaluate(results, gt, "aachen")
    assert report["num_localized"] == 2 and report["missing"] == []
    # turned off: failed queries have no line, and that is counted too
    off = localize_sfm.main(sfm, queries, d / "pairs-loc.txt", d / "feats.h5", empty,
                            tmp_path / "off.txt", fallback=False)
    assert read_poses(off) == {}
    s_off = json.loads((tmp_path / "off.txt_summary.json").read_text())
    assert s_off["num_fallback"] == 0 and s_off["num_without_pose"] == 2
    assert s_off["conf"]["fallback"] is False


def test_min_inlier_rule_and_missing_retrieval(setup, tmp_path):
    d, views, sfm, queries, gt = setup
    retrieval = tmp_path / "ret.txt"
    db = [i for i in range(len(views)) if i not in QUERIES]
    retrieval.write_text("".join(f"{views[QUERIES[0]].name} {views[i].name}\n" for i in db))
    # the second query is absent from the retrieval
    results = localize_sfm.main(sfm, queries, retrieval, d / "feats.h5", d / "matches.h5",
                                tmp_path / "poses.txt", min_num_inliers=100000)
    summary = json.loads((tmp_path / "poses.txt_summary.json").read_text())
    assert summary["status_counts"]["too_few_inliers"] == 1
    assert summary["status_counts"]["no_retrieval"] == 1
    assert summary["num_localized"] == 0 and summary["num_fallback"] == 2
    poses = read_poses(results)
    model = colmap.read_model(sfm)
    # too few inliers: the retrieved image with the most matches to the query
    q0 = views[QUERIES[0]].name
    counts = {views[i].name: len(h5.get_matches(d / "matches.h5", q0, views[i].name)[0])
              for i in db}
    best = max(counts, key=counts.get)
    assert summary["fallback"][q0] == f"{best} ({counts[best]} matches)"
    np.testing.assert_allclose(poses[q0][1], model.image_by_name(best).t, atol=1e-9)
    # nothing retrieved: the model image with the most 3D points
    q1 = views[QUERIES[1]].name
    most = max(model.images.values(), key=lambda im: int((im.point3D_ids >= 0).sum()))
    assert summary["fallback"][q1].startswith(most.name)
    np.testing.assert_allclose(poses[q1][1], most.t, atol=1e-9)
    # a changed conf over an existing result needs overwrite
    with pytest.raises(ValueError, match="overwrite"):
        localize_sfm.main(sfm, queries, retrieval, d / "feats.h5", d / "matches.h5",
                          tmp_path / "poses.txt")


def test_cli(setup, tmp_path):
    d, views, sfm, queries, gt = setup
    r = subprocess.run([sys.executable, "-m", "casp_hloc.localize_sfm", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--covisibility_clustering" in r.stdout
    assert "--no_fallback" in r.stdout
    # hloc's way: a glob of the day and night lists
    lines = queries.read_text().splitlines(keepends=True)
    (tmp_path / "day_time_queries.txt").write_text(lines[0])
    (tmp_path / "night_time_queries.txt").write_text("".join(lines[1:]))
    out = localize_sfm.cli(["--reference_sfm", str(sfm), "--queries", str(tmp_path / "*_time_queries.txt"),
                            "--retrieval", str(d / "pairs-loc.txt"), "--features",
                            str(d / "feats.h5"), "--matches", str(d / "matches.h5"),
                            "--results", str(tmp_path / "p.txt"), "ransac.max_error=4.0"])
    assert len(read_poses(out)) == 2
    s = json.loads((tmp_path / "p.txt_summary.json").read_text())
    assert s["conf"]["ransac"]["max_error"] == 4.0
    empty = _empty_matches(d, views, tmp_path / "empty.h5")
    out = localize_sfm.cli(["--reference_sfm", str(sfm), "--queries", str(queries),
                            "--retrieval", str(d / "pairs-loc.txt"), "--features",
                            str(d / "feats.h5"), "--matches", str(empty),
                            "--results", str(tmp_path / "n.txt"), "--no_fallback"])
    assert read_poses(out) == {}
    assert json.loads((tmp_path / "n.txt_summary.json").read_text())["conf"]["fallback"] is False


@pytest.mark.slow
@pytest.mark.shared
def test_strecha_triangulate_and_localize_with_sift(shared_dir, tmp_path):
    """Real data, the hloc route end to end with OpenCV SIFT h5 files: triangulate
    fountain-P11 from its ground-truth poses without two images, then localize them."""
    scene = shared_dir / "data" / "multiview_strecha" / "fountain-P11"
    if not scene.exists():
        pytest.skip(f"{scene} not available")
    from bench_sfm import sift_h5  # benchmarks/ is on pytest's pythonpath

    gt = colmap.read_model(scene / "colmap_text")
    by_name = {im.name: im for im in gt.images.values()}
    queries = ["0003.jpg", "0007.jpg"]
    db = sorted(n for n in by_name if n not in queries)
    ref = colmap.write_model(tmp_path / "ref", gt.cameras,
                             [(by_name[n].image_id, n, by_name[n].camera_id, by_name[n].R,
                               by_name[n].t) for n in db])
    pairs_db = [(a, b) for i, a in enumerate(db) for b in db[i + 1:]]
    pairs_loc = [(q, n) for q in queries for n in db]
    feats, matches = sift_h5(scene / "images", tmp_path, sorted(by_name), pairs_db + pairs_loc,
                             num_features=4096)
    (tmp_path / "pairs-db.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs_db))
    (tmp_path / "pairs-loc.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs_loc))
    sfm = triangulation.main(tmp_path / "sfm", ref, None, tmp_path / "pairs-db.txt", feats,
                             matches, conf={"num_threads": 2})
    assert colmap.model_stats(sfm)["num_points3D"] > 2000
    qlist = [(q, gt.cameras[by_name[q].camera_id]) for q in queries]
    results = localize_sfm.main(sfm, qlist, tmp_path / "pairs-loc.txt", feats, matches,
                                tmp_path / "poses.txt")
    gt_poses = write_poses(tmp_path / "gt.txt", {q: (rotmat_to_qvec(by_name[q].R), by_name[q].t)
                                                 for q in queries})
    report = evaluate.evaluate(results, gt_poses, "aachen")
    assert report["num_localized"] == 2
    for rot, trans in report["errors"].values():
        assert rot < 0.5 and trans < 0.05


def test_pnp_threshold_is_checked_against_the_image_size(caplog):
    from casp_hloc.localize_common import log_pnp_threshold
    with caplog.at_level("INFO", logger="casp_hloc"):
        log_pnp_threshold(12.0, [1600, 1600, 1200], 10)  # hloc's Aachen threshold: fine
    assert "0.75% of the median query size" in caplog.text and "WARNING" not in caplog.text
    caplog.clear()
    with caplog.at_level("INFO", logger="casp_hloc"):
        log_pnp_threshold(48.0, [320], 10)  # InLoc's 48 px on small images
    assert "is large for 320 px queries" in caplog.text


def test_estimate_pose_status_ladder():
    from casp_hloc.synthetic import intrinsics, look_at
    from casp_hloc.localize_common import estimate_pose
    from casp_hloc.utils.pixels import colmap_to_hloc

    rng = np.random.default_rng(0)
    K = intrinsics(320, 240, 60.0)
    R, t = look_at(np.array([0.0, -5.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    p3d = rng.uniform([-1, -1, 0], [1, 1, 2], (60, 3))
    cam_pts = p3d @ R.T + t
    p2d = colmap_to_hloc(cam_pts[:, :2] / cam_pts[:, 2:] * K[0, 0] + K[:2, 2])
    camera = {"model": "PINHOLE", "width": 320, "height": 240,
              "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    conf = {**localize_sfm.confs["default"], "seed": 0}
    status, ret = estimate_pose(p2d, p3d, camera, len(p2d), conf)
    assert status == "localized" and ret["num_inliers"] == len(p2d)
    np.testing.assert_allclose(ret["R"], R, atol=1e-6)
    assert estimate_pose(p2d[:0], p3d[:0], camera, 0, conf) == ("no_matches", None)
    assert estimate_pose(p2d[:0], p3d[:0], camera, 12, conf) == ("no_3d_points", None)
    status, ret = estimate_pose(p2d, p3d, camera, len(p2d), {**conf, "min_num_inliers": 61})
    assert status == "too_few_inliers" and ret["num_inliers"] == 60


def test_a_model_that_does_not_fit_the_features_file_is_refused(setup, tmp_path):
    """The features file grew after triangulation (e.g. match_pairs with extend_keypoints): the
    matches no longer index the model's 2D points; say so and what to do."""
    d, views, sfm, queries, _ = setup
    feats = tmp_path / "feats.h5"
    feats.write_bytes((d / "feats.h5").read_bytes())
    db_name = views[0].name
    kp = h5.read_keypoints(feats, db_name)
    h5.write_features(feats, db_name, np.concatenate([kp, [[1.0, 2.0]]]).astype(np.float32),
                      np.ones(len(kp) + 1, np.float32), (313, 471))
    with pytest.raises(ValueError) as err:
        localize_sfm.main(sfm, queries, d / "pairs-loc.txt", feats, d / "matches.h5",
                          tmp_path / "poses.txt")
    msg = str(err.value)
    assert db_name in msg and f"{len(kp) + 1} keypoints" in msg and str(len(kp)) in msg
    assert "Triangulate the model again" in msg and "extend_keypoints" in msg
    assert not (tmp_path / "poses.txt").exists()


def test_hlocs_config_and_an_in_memory_reconstruction(setup, tmp_path):
    """hloc's call: ``config=`` and the Reconstruction that triangulation.main returned (here a
    plain pycolmap one, as hloc's steps give)."""
    import pycolmap
    d, views, sfm, queries, gt = setup
    rec = pycolmap.Reconstruction(str(sfm))
    results = localize_sfm.main(rec, queries, d / "pairs-loc.txt", d / "feats.h5",
                                d / "matches.h5", tmp_path / "poses.txt",
                                config={"estimation": {"ransac": {"max_error": 6.0}}})
    report = evaluate.evaluate(results, gt, "aachen")
    assert report["num_localized"] == len(QUERIES)
    assert all(r < 0.005 and t < 1e-3 for r, t in report["errors"].values())
    summary = json.loads((tmp_path / "poses.txt_summary.json").read_text())
    assert summary["conf"]["ransac"]["max_error"] == 6.0
    with pytest.raises(ValueError, match="estimation.foo"):
        localize_sfm.main(rec, queries, d / "pairs-loc.txt", d / "feats.h5", d / "matches.h5",
                          tmp_path / "p2.txt", config={"estimation": {"foo": 1}})


def test_logs_carry_hlocs_keys(setup, tmp_path):
    """What hloc's visualization.visualize_loc and its analysis read from ``_logs.pkl``: model
    image ids in ``db``, COLMAP-pixel ``keypoints_query`` of the 2D-3D correspondences, the
    inlier mask, and per correspondence the 3D point and the database images it came from."""
    d, views, sfm, queries, gt = setup
    results = localize_sfm.main(sfm, queries, d / "pairs-loc.txt", d / "feats.h5",
                                d / "matches.h5", tmp_path / "poses.txt")
    with open(str(results) + "_logs.pkl", "rb") as f:
        logs = pickle.load(f)
    assert {"features", "matches", "retrieval", "loc"} <= set(logs)
    model = colmap.read_model(sfm)
    qname = views[QUERIES[0]].name
    log = logs["loc"][qname]
    assert all(model.images[i].name == n for i, n in zip(log["db"], log["db_names"]))
    kp_idxs, kp_to_3d_to_db = log["keypoint_index_to_db"]
    n = len(log["points3D_ids"])
    assert n == len(kp_idxs) == len(kp_to_3d_to_db) == len(log["PnP_ret"]["inlier_mask"]) > 50
    kpq = h5.read_keypoints(d / "feats.h5", qname)
    np.testing.assert_allclose(log["keypoints_query"], kpq[kp_idxs] + 0.5)
    for p3d, db_positions in kp_to_3d_to_db:
        assert db_positions and all(p3d in model.images[log["db"][k]].point3D_ids
                                    for k in db_positions)
    assert log["num_matches"] >= n and log["num_matches_2d2d"] >= log["num_matches"]
    assert "cam_from_world" in log["PnP_ret"] and log["PnP_ret"]["num_inliers"] > 50


def _copy_features(src, dst, skip=(), truncate=None):
    for name in h5.list_h5_names(src):
        if name in skip:
            continue
        kp, sc = h5.read_keypoints(src, name), h5.read_scores(src, name)
        if truncate and name in truncate:
            kp, sc = kp[:truncate[name]], sc[:truncate[name]]
        h5.write_features(dst, name, kp, sc, h5.read_image_size(src, name))
    return dst


def test_inputs_that_do_not_belong_together_are_refused(setup, tmp_path):
    """#24 item 6: a wrong matches file (or a features file without the queries) gave every
    query a fallback pose and exit 0; now one error names the files."""
    d, views, sfm, queries, _ = setup
    qnames = [views[q].name for q in QUERIES]
    run = lambda feats, matches: localize_sfm.main(  # noqa: E731
        sfm, queries, d / "pairs-loc.txt", feats, matches, tmp_path / "poses.txt")
    no_queries = _copy_features(d / "feats.h5", tmp_path / "noq.h5", skip=qnames)
    with pytest.raises(ValueError, match=r"noq.h5 holds none of the 2 queries of .*pairs-loc.txt"):
        run(no_queries, d / "matches.h5")
    other = tmp_path / "other.h5"  # a matches file of other pairs
    n0 = len(h5.read_keypoints(d / "feats.h5", views[0].name))
    h5.write_matches(other, views[0].name, views[1].name, np.full(n0, -1, np.int32),
                     np.zeros(n0, np.float32))
    with pytest.raises(ValueError, match=r"other.h5 holds none of the 12 query pairs"):
        run(d / "feats.h5", other)
    # the matches index query keypoints that this features file does not have
    short = _copy_features(d / "feats.h5", tmp_path / "short.h5", truncate={qnames[0]: 10})
    with pytest.raises(ValueError, match=r"matches.h5 does not index the keypoints of .*short.h5"):
        run(short, d / "matches.h5")
    assert not (tmp_path / "poses.txt").exists()
    # indices beyond a database image's keypoints (what localize_inloc, which has no model to
    # compare with, relies on)
    db_short = _copy_features(d / "feats.h5", tmp_path / "dbshort.h5", truncate={views[0].name: 5})
    retrieval = {q: [views[0].name] for q in qnames}
    with pytest.raises(ValueError, match=r"indices up to \d+ for 5 keypoints of view000"):
        check_inputs_fit(retrieval, db_short, d / "matches.h5", db_short, d / "matches.h5",
                         d / "pairs-loc.txt")
    check_inputs_fit(retrieval, d / "feats.h5", d / "matches.h5", d / "feats.h5",
                     d / "matches.h5", d / "pairs-loc.txt")  # the right files pass
    # same counts, other points: caught by the keypoint sets a matches file of ours records
    recorded = tmp_path / "recorded.h5"
    recorded.write_bytes((d / "matches.h5").read_bytes())
    h5.write_provenance(recorded, {keypoint_sets.KEYPOINT_SETS: keypoint_sets.keypoint_sets(d / "feats.h5", qnames)})
    moved = _copy_features(d / "feats.h5", tmp_path / "moved.h5")
    kp = h5.read_keypoints(moved, qnames[0])
    h5.write_features(moved, qnames[0], kp + 3.0, np.ones(len(kp)), (313, 471))
    with pytest.raises(ValueError, match=rf"recorded.h5 indexes other keypoints of {qnames[0]}"):
        run(moved, recorded)
