"""reconstruct.main end to end on rendered synthetic images with exact matches, and
pairs_from_covisibility."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from casp_hloc import colmap, evaluate, pairs_from_covisibility, reconstruct
from casp_hloc.synthetic import make_scene, orbit_views, write_images, write_tracks
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs

FAST = {"num_threads": 1}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    scene = make_scene(seed=3)
    views = orbit_views(6, width=320, height_px=240, arc_deg=90, seed=3, jitter=0.1)
    write_images(scene, views, d / "images", supersample=1)
    tracks = scene.make_tracks(views, num_points=2500, seed=3)
    write_tracks(tracks, views, d / "feats.h5", d / "matches.h5")
    K = views[0].K
    params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    return d, views, tracks, params


def _gt_poses(views):
    return {v.name: (v.R, v.t) for v in views}


def test_reconstruct_registers_every_view(setup, tmp_path):
    d, views, tracks, params = setup
    out = reconstruct.main(d / "images", tmp_path / "out", conf=FAST, camera_model="PINHOLE",
                           camera_params=params, features=d / "feats.h5", matches=d / "matches.h5")
    assert out == tmp_path / "out" / "sfm"
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["num_reg_images"] == len(views) and s["unregistered"] == []
    assert s["num_points3D"] > 300 and s["mean_track_length"] > 2.5
    assert s["mean_reprojection_error"] < 0.01
    assert len(parse_pairs(tmp_path / "out" / "pairs-sfm.txt")) == 15
    model = colmap.read_model(out)
    est = {im.name: (im.R, im.t) for im in model.images.values() if im.registered}
    acc = evaluate.sfm_accuracy(est, _gt_poses(views))
    assert acc["max_rotation_error_deg"] < 0.01 and acc["max_center_error"] < 1e-3
    img = cv2.imread(str(out / "reconstruction.png"))
    assert img is not None and img.shape == (800, 800, 3) and (img < 250).any()
    html = (out / "model.html").read_text()  # the 3D view: every point, every camera
    data = json.loads(html.split("const D = ", 1)[1].split(";\n", 1)[0])
    assert len(data["points"]) == s["num_points3D"] and len(data["cameras"]) == len(views)
    # resume: same call returns immediately; other conf refuses
    stamp = (out / "summary.json").stat().st_mtime_ns
    reconstruct.main(d / "images", tmp_path / "out", conf=FAST, camera_model="PINHOLE",
                     camera_params=params, features=d / "feats.h5", matches=d / "matches.h5")
    assert (out / "summary.json").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="overwrite"):
        reconstruct.main(d / "images", tmp_path / "out", conf={**FAST, "seed": 1},
                         camera_model="PINHOLE", camera_params=params, features=d / "feats.h5",
                         matches=d / "matches.h5")


def test_reconstruct_unknown_intrinsics(setup, tmp_path):
    d, views, tracks, params = setup
    out = reconstruct.main(d / "images", tmp_path / "out", conf=FAST, camera_mode="single",
                           features=d / "feats.h5", matches=d / "matches.h5")
    s = json.loads((out / "summary.json").read_text())
    assert s["num_reg_images"] == len(views) and s["num_cameras"] == 1
    model = colmap.read_model(out)
    cam = next(iter(model.cameras.values()))
    assert cam["model"] == "SIMPLE_RADIAL"
    assert cam["params"][0] == pytest.approx(views[0].K[0, 0], rel=0.01)  # focal recovered


def test_pairs_from_covisibility(setup, tmp_path):
    d, views, tracks, params = setup
    sfm = reconstruct.main(d / "images", tmp_path / "out", conf=FAST, camera_model="PINHOLE",
                           camera_params=params, features=d / "feats.h5", matches=d / "matches.h5")
    out = pairs_from_covisibility.main(sfm, tmp_path / "covis.txt", num_matched=2)
    lines = [ln.split() for ln in out.read_text().splitlines()]
    assert len(lines) == 2 * len(views)
    model = colmap.read_model(sfm)
    covis = colmap.covisibility(model)
    ids = model.name_to_id()
    for a, b in lines[:2]:  # the top-2 of the first image are its most covisible ones
        top = sorted(covis[ids[a]].values(), reverse=True)[:2]
        assert covis[ids[a]][ids[b]] in top
    r = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_covisibility", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--num_matched" in r.stdout
    with pytest.raises(ValueError):
        pairs_from_covisibility.main(sfm, tmp_path / "x.txt", num_matched=0)


def test_degenerate_inputs(setup, tmp_path):
    d, views, tracks, params = setup
    one = tmp_path / "one"
    one.mkdir()
    (one / views[0].name).write_bytes((d / "images" / views[0].name).read_bytes())
    with pytest.raises(ValueError, match="at least 2 images"):
        reconstruct.main(one, tmp_path / "o1", conf=FAST, features=d / "feats.h5",
                         matches=d / "matches.h5")
    with pytest.raises(ValueError, match="both"):
        reconstruct.main(d / "images", tmp_path / "o2", features=d / "feats.h5")
    # no matches at all: a clear failure, with the reason in summary.json
    empty = tmp_path / "empty.h5"
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            n = len(tracks.keypoints[i])
            h5.write_matches(empty, views[i].name, views[j].name, np.full(n, -1, np.int32),
                             np.zeros(n, np.float32))
    with pytest.raises(reconstruct.ReconstructionError, match="no model"):
        reconstruct.main(d / "images", tmp_path / "o3", conf=FAST, camera_model="PINHOLE",
                         camera_params=params, features=d / "feats.h5", matches=empty)
    s = json.loads((tmp_path / "o3" / "sfm" / "summary.json").read_text())
    assert s["status"] == "failed" and s["database"]["num_inlier_matches"] == 0
    # #24 item 14: refused before any work, in our words (were COLMAP's check failure after
    # the matching, and a pairs file written with a spaced name that then failed to parse)
    with pytest.raises(ValueError, match="PINHOLE takes 4 values"):
        reconstruct.main(d / "images", tmp_path / "o4", camera_model="PINHOLE",
                         camera_params="1,2,3", weights="random")
    spaced = tmp_path / "spaced"
    spaced.mkdir()
    for k, v in enumerate(views[:2]):
        (spaced / f"view {k}.png").write_bytes((d / "images" / v.name).read_bytes())
    with pytest.raises(ValueError, match="contain whitespace.*'view 0.png'"):
        reconstruct.main(spaced, tmp_path / "o5", weights="random")
    assert not (tmp_path / "o4").exists() or not any((tmp_path / "o4").rglob("*.h5"))
    assert not (tmp_path / "o5" / "pairs-sfm.txt").exists()


def _two_views(d, views, tmp_path):
    lst = tmp_path / "two.txt"
    lst.write_text(f"{views[0].name}\n{views[1].name}\n")
    return lst


def test_two_view_scene_builds_a_model(setup, tmp_path):
    """Two images: every track is a two-view track, which COLMAP's first attempt ignores; the
    retry keeps them and builds the model."""
    d, views, tracks, params = setup
    out = reconstruct.main(d / "images", tmp_path / "o", conf=FAST, camera_model="PINHOLE",
                           camera_params=params, image_list=_two_views(d, views, tmp_path),
                           features=d / "feats.h5", matches=d / "matches.h5")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["num_reg_images"] == 2 and s["num_points3D"] > 100
    assert s["attempts"][0]["models"] == [] and "bad initial pair" in s["attempts"][0]["reason"]
    assert len(s["attempts"]) == 2 and s["attempts"][1]["models"][0][0] == 2
    model = colmap.read_model(out)
    a, b = (model.image_by_name(v.name) for v in views[:2])
    rel_est, rel_gt = b.R @ a.R.T, views[1].R @ views[0].R.T  # relative rotation is exact
    assert evaluate.rotation_error(rel_est, rel_gt) < 0.05


def test_failure_gives_colmaps_reason_without_verbose(setup, tmp_path, capfd):
    d, views, tracks, params = setup
    with pytest.raises(reconstruct.ReconstructionError) as err:
        reconstruct.main(d / "images", tmp_path / "o", conf={**FAST, "retries": []},
                         camera_model="PINHOLE", camera_params=params,
                         image_list=_two_views(d, views, tmp_path),
                         features=d / "feats.h5", matches=d / "matches.h5")
    msg = str(err.value)
    assert "bad initial pair" in msg and "abs_pose_min_num_inliers=30" in msg
    assert "ignore_two_view_tracks" in msg and "Try:" in msg
    log = tmp_path / "o" / "sfm" / "models" / "attempt1" / "colmap.log"
    assert str(log) in msg and "Discarding reconstruction due to bad initial pair" in log.read_text()
    assert "Discarding reconstruction" not in capfd.readouterr().err  # COLMAP's log stays quiet
    s = json.loads((tmp_path / "o" / "sfm" / "summary.json").read_text())
    assert s["status"] == "failed" and s["attempts"][0]["colmap"]["bad_initial_pair"] > 0


def test_relaxed_retry_after_a_failed_first_attempt(setup, tmp_path):
    d, views, tracks, params = setup
    conf = {**FAST, "mapper": {"mapper": {"init_min_num_inliers": 10 ** 6}}}
    out = reconstruct.main(d / "images", tmp_path / "o", conf=conf, camera_model="PINHOLE",
                           camera_params=params, features=d / "feats.h5",
                           matches=d / "matches.h5")
    s = json.loads((out / "summary.json").read_text())
    assert s["num_reg_images"] == len(views)
    first, second = s["attempts"]
    assert first["models"] == [] and "init_min_num_inliers=1000000" in first["reason"]
    assert second["seed"] == 1 and second["models"][0][0] == len(views)
    assert "reason" not in second


def test_same_seed_same_model(setup, tmp_path):
    d, views, tracks, params = setup
    models = []
    for k in range(2):
        out = reconstruct.main(d / "images", tmp_path / f"o{k}", conf=FAST, camera_mode="single",
                               features=d / "feats.h5", matches=d / "matches.h5")
        models.append(colmap.read_model(out))
    a, b = models
    assert sorted(a.name_to_id()) == sorted(b.name_to_id())
    for name in a.name_to_id():
        ia, ib = a.image_by_name(name), b.image_by_name(name)
        np.testing.assert_array_equal(ia.R, ib.R)
        np.testing.assert_array_equal(ia.t, ib.t)
    np.testing.assert_array_equal(a.xyz[np.argsort(a.point3D_ids)], b.xyz[np.argsort(b.point3D_ids)])


def test_cli(setup, tmp_path):
    d, views, tracks, params = setup
    r = subprocess.run([sys.executable, "-m", "casp_hloc.reconstruct", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--camera_mode" in r.stdout and "--features" in r.stdout
    out = reconstruct.cli(["--image_dir", str(d / "images"), "--outputs", str(tmp_path / "o"),
                           "--features", str(d / "feats.h5"), "--matches", str(d / "matches.h5"),
                           "--conf", "casp_sfm_fixed_intrinsics", "--camera_model", "PINHOLE",
                           "--camera_params", params, "num_threads=1"])
    s = json.loads((out / "summary.json").read_text())
    assert s["num_reg_images"] == len(views)
    assert s["conf"]["mapper"]["ba_refine_focal_length"] is False


def _matcher_conf(**model):
    from casp_hloc import match_pairs
    from casp_hloc.conf import merge
    return merge(match_pairs.confs["casp_sfm"], {"model": model, "batch_size": 1, "num_workers": 0})


def test_reconstruct_runs_match_pairs(setup, tmp_path):
    """The matching step is wired to casp_hloc.match_pairs (random weights: only the plumbing
    is checked: files written, the outcome is a model or a clear ReconstructionError)."""
    d, views, tracks, params = setup
    lst = tmp_path / "list.txt"
    lst.write_text("".join(v.name + "\n" for v in views[:2]))
    conf = {**FAST, "matcher": _matcher_conf(threshold=0.0, resize_max=128)}
    try:
        out = reconstruct.main(d / "images", tmp_path / "o", conf=conf, image_list=lst,
                               camera_model="PINHOLE", camera_params=params, weights="random")
        assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    except reconstruct.ReconstructionError:
        s = json.loads((tmp_path / "o" / "sfm" / "summary.json").read_text())
        assert s["status"] == "failed"
    s = json.loads((tmp_path / "o" / "sfm" / "summary.json").read_text())
    assert s["num_pairs"] == 1 and s["import"]["num_keypoints"] > 0
    assert h5.list_h5_names(s["features"]) == sorted(v.name for v in views[:2])


@pytest.mark.slow
def test_reconstruct_with_shipped_weights(setup, tmp_path):
    from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights
    try:
        resolve_weights(DEFAULT_WEIGHTS)
    except Exception as e:  # weights not shipped yet
        pytest.skip(f"no shipped weights: {e}")
    d, views, tracks, params = setup
    out = reconstruct.main(d / "images", tmp_path / "o",
                           conf={**FAST, "matcher": _matcher_conf(resize_max=320)},
                           camera_model="PINHOLE", camera_params=params)
    s = json.loads((out / "summary.json").read_text())
    assert s["num_reg_images"] == len(views)


def test_retrieval_pairs_for_a_larger_folder(setup, tmp_path):
    """Beyond exhaustive_max_images, pairs.retrieval=k matches each image's k most similar
    images (casp_hloc.extract_global descriptors) instead of the sequential scheme."""
    d, views, tracks, params = setup
    conf = {**FAST, "pairs": {"exhaustive_max_images": 3, "retrieval": 2}}
    out = reconstruct.main(d / "images", tmp_path / "o", conf=conf, camera_model="PINHOLE",
                           camera_params=params, features=d / "feats.h5", matches=d / "matches.h5")
    pairs = parse_pairs(tmp_path / "o" / "pairs-sfm.txt")
    assert len({frozenset(p) for p in pairs}) == len(pairs) <= 2 * len(views) < 15
    ranked = (tmp_path / "o" / "pairs-retrieval.txt").read_text().split("\n")[:-1]
    assert len(ranked) == 2 * len(views)  # every image's top 2
    assert {frozenset(r.split()) for r in ranked} == {frozenset(p) for p in pairs}
    assert (tmp_path / "o" / "global-feats-casp_gem.h5").exists()
    assert colmap.model_stats(out)["num_reg_images"] == len(views)


def test_a_killed_overwrite_is_redone_not_skipped(setup, tmp_path, monkeypatch):
    """#24 item 9: killing ``reconstruct --overwrite`` while it wrote the model left sfm/
    without points3D.bin, and the next plain run said "already done; skipping"."""
    from casp_hloc.utils import io

    d, views, tracks, params = setup
    kwargs = dict(conf=FAST, camera_model="PINHOLE", camera_params=params,
                  features=d / "feats.h5", matches=d / "matches.h5")
    out = reconstruct.main(d / "images", tmp_path / "out", **kwargs)
    before = {f: (out / f).read_bytes() for f in ("cameras.bin", "images.bin", "points3D.bin")}
    real = io.publish

    def killed(tmp, final):  # the kill lands after the first model file was replaced
        if str(final).endswith("images.bin"):
            raise KeyboardInterrupt
        real(tmp, final)

    monkeypatch.setattr(io, "publish", killed)
    with pytest.raises(KeyboardInterrupt):
        reconstruct.main(d / "images", tmp_path / "out", overwrite=True, **kwargs)
    monkeypatch.setattr(io, "publish", real)
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    assert (out / "points3D.bin").read_bytes() == before["points3D.bin"]  # nothing deleted first
    out = reconstruct.main(d / "images", tmp_path / "out", **kwargs)  # plain rerun: redone
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["num_reg_images"] == len(views)
    assert colmap.model_stats(out)["num_points3D"] == s["num_points3D"] > 300
