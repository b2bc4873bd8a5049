"""Real data: COLMAP SIFT written as hloc files (casp_hloc.match_sift) fed to ``reconstruct
--features --matches`` on the 10 sacre_coeur photos and on a Strecha scene, and ``reconstruct``
with the shipped CasP weights on sacre_coeur."""
from __future__ import annotations

import json

import numpy as np
import pytest

from casp_hloc import colmap, evaluate, match_sift, reconstruct
from casp_hloc.utils import h5

# COLMAP's own pipeline, a benchmark baseline (benchmarks/ is on pytest's pythonpath)
from colmap_sift import sift_reconstruct

pytestmark = [pytest.mark.slow, pytest.mark.shared]


@pytest.fixture(scope="module")
def sacre_coeur(shared_dir, tmp_path_factory):
    images = shared_dir / "datasets" / "sacre_coeur" / "mapping"
    if not images.is_dir():
        pytest.skip(f"{images} not available")
    d = tmp_path_factory.mktemp("sacre_coeur_sift")
    matches = match_sift.main(images, d / "feats-sift.h5", d / "matches-sift.h5")
    return images, d / "feats-sift.h5", matches


def _model_arrays(sfm):
    m = colmap.read_model(sfm)
    poses = {im.name: np.concatenate([im.R.ravel(), im.t]) for im in m.images.values()
             if im.registered}
    cams = {i: c["params"] for i, c in m.cameras.items()}
    return poses, cams, m.xyz[np.argsort(m.point3D_ids)]


def test_sacre_coeur_every_seed_registers_all_and_repeats(sacre_coeur, tmp_path):
    images, feats, matches = sacre_coeur
    assert len(h5.list_h5_names(feats)) == 10
    for seed in range(5):
        runs = []
        for rep in range(2):
            sfm = reconstruct.main(images, tmp_path / f"s{seed}_{rep}", conf={"seed": seed},
                                   features=feats, matches=matches)
            s = json.loads((sfm / "summary.json").read_text())
            assert s["num_reg_images"] == 10, (seed, rep, s["attempts"])
            assert s["mean_reprojection_error"] < 1.5
            runs.append(_model_arrays(sfm))
        (p0, c0, x0), (p1, c1, x1) = runs
        assert p0.keys() == p1.keys()
        for name in p0:  # the same seed gives the same model, bit for bit
            np.testing.assert_array_equal(p0[name], p1[name])
        for cid in c0:
            np.testing.assert_array_equal(c0[cid], c1[cid])
        np.testing.assert_array_equal(x0, x1)


def test_sacre_coeur_two_photos_build_a_model(sacre_coeur, tmp_path):
    images, feats, matches = sacre_coeur
    lst = tmp_path / "two.txt"
    lst.write_text("17295357_9106075285.jpg\n71295362_4051449754.jpg\n")
    sfm = reconstruct.main(images, tmp_path / "o", image_list=lst, features=feats,
                           matches=matches)
    s = json.loads((sfm / "summary.json").read_text())
    assert s["num_reg_images"] == 2 and s["num_points3D"] >= 50
    assert s["database"]["num_inlier_matches"] >= 100


def test_strecha_fountain_sift_matches_ground_truth(shared_dir, tmp_path):
    scene = shared_dir / "data" / "multiview_strecha" / "fountain-P11"
    if not scene.is_dir():
        pytest.skip(f"{scene} not available")
    gt = colmap.read_model(scene / "colmap_text", with_points2D=False)
    cam = next(iter(gt.cameras.values()))
    feats, matches = tmp_path / "feats.h5", tmp_path / "matches.h5"
    match_sift.main(scene / "images", feats, matches)
    sfm = reconstruct.main(scene / "images", tmp_path / "o",
                           conf=reconstruct.confs["casp_sfm_fixed_intrinsics"],
                           camera_model=cam["model"],
                           camera_params=",".join(map(str, cam["params"])),
                           features=feats, matches=matches)
    s = json.loads((sfm / "summary.json").read_text())
    assert s["num_reg_images"] == len(gt.images) == 11
    model = colmap.read_model(sfm, with_points2D=False)
    acc = evaluate.sfm_accuracy(
        {im.name: (im.R, im.t) for im in model.images.values() if im.registered},
        {im.name: (im.R, im.t) for im in gt.images.values()})
    assert acc["max_rotation_error_deg"] < 0.5 and acc["max_center_error"] < 0.1  # metres


def test_sift_baseline_on_sacre_coeur(shared_dir, tmp_path):
    images = shared_dir / "datasets" / "sacre_coeur" / "mapping"
    if not images.exists():
        pytest.skip(f"{images} not available")
    res = sift_reconstruct(images, tmp_path, num_threads=2)
    best = res["models"][0][1]
    assert best["num_reg_images"] >= 9 and best["mean_reprojection_error"] < 1.0
    assert set(res["timings"]) == {"extract", "match", "mapping"}


def test_sacre_coeur_with_the_shipped_weights_registers_nine_or_more(shared_dir, tmp_path):
    """The shipped weights run with the positional rule they were trained with (train_size 256):
    ``reconstruct`` with the default conf and no overrides maps the 10 real photos (with the
    official 832 rule it registered 2)."""
    from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights

    images = shared_dir / "datasets" / "sacre_coeur" / "mapping"
    if not images.is_dir():
        pytest.skip(f"{images} not available")
    try:
        resolve_weights(DEFAULT_WEIGHTS)
    except FileNotFoundError as e:
        pytest.skip(f"no shipped weights: {e}")
    sfm = reconstruct.main(images, tmp_path / "o")
    s = json.loads((sfm / "summary.json").read_text())
    assert s["num_reg_images"] >= 9, s
    assert s["num_points3D"] >= 1000 and s["mean_reprojection_error"] < 1.5


def test_a_photo_of_another_place_is_left_out(shared_dir, tmp_path):
    """#24 item 1: 4 fountain-P11 photos + 1 sacre_coeur photo gave "Registered 5 / 5": a
    relaxed retry registered the stranger without the model's structure and that model
    replaced the correct one. Now the stranger is left out (named in the summary) and the
    kept model is the fountain's."""
    from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights

    fountain = shared_dir / "data" / "multiview_strecha" / "fountain-P11" / "images"
    sacre = shared_dir / "datasets" / "sacre_coeur" / "mapping"
    if not fountain.is_dir() or not sacre.is_dir():
        pytest.skip("fountain-P11 / sacre_coeur not available")
    try:
        resolve_weights(DEFAULT_WEIGHTS)
    except FileNotFoundError as e:
        pytest.skip(f"no shipped weights: {e}")
    images = tmp_path / "images"
    images.mkdir()
    for name in ("0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg"):
        (images / name).symlink_to(fountain / name)
    stranger = sorted(p for p in sacre.iterdir() if p.suffix.lower() == ".jpg")[0]
    (images / "stranger.jpg").symlink_to(stranger)
    sfm = reconstruct.main(images, tmp_path / "o")
    s = json.loads((sfm / "summary.json").read_text())
    assert "stranger.jpg" not in s["registered"] and "stranger.jpg" in s["unregistered"], s
    assert s["num_reg_images"] == 4 and s["num_points3D"] >= 500
