"""casp_hloc.colmap.verification: the known-pose epipolar filter (and triangulation of what it
keeps) and COLMAP's RANSAC verification, on exact synthetic matches."""
import numpy as np

from casp_hloc import colmap
from colmap_synth import all_matches, data, database_with_keypoints  # noqa: F401 (fixture)


def test_known_pose_filter_and_triangulation(tmp_path, data, capfd):
    _, views, tracks = data
    ref, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    rng = np.random.default_rng(0)
    rows, n_true = [], 0
    for n0, n1, m in all_matches(views, tracks):
        i0 = [v.name for v in views].index(n0)
        i1 = [v.name for v in views].index(n1)
        # add wrong matches between keypoints that are not matched
        free0 = np.setdiff1d(np.arange(len(tracks.keypoints[i0])), m[:, 0])
        free1 = np.setdiff1d(np.arange(len(tracks.keypoints[i1])), m[:, 1])
        k = min(40, len(free0), len(free1))
        bad = np.stack([rng.choice(free0, k, replace=False),
                        rng.choice(free1, k, replace=False)], 1)
        rows.append((n0, n1, np.concatenate([m, bad])))
        n_true += len(m)
    colmap.import_matches(db, n2i, rows)
    stats = colmap.verify_with_known_poses(db, ref, max_error=1.0)
    # streaming the pairs (here in reversed order) gives the same result
    reversed_pairs = [(b, a) for a, b, _ in rows]
    assert colmap.verify_with_known_poses(db, ref, max_error=1.0, pairs=reversed_pairs) == stats
    assert stats["inliers"] >= n_true  # every true match survives
    assert stats["inliers"] - n_true < 0.2 * (stats["matches"] - n_true)  # most outliers go
    capfd.readouterr()
    out = colmap.triangulate_points(ref, db, tmp_path / "tri", num_threads=1)
    assert capfd.readouterr().err.count("\n") < 3  # COLMAP's log is silenced
    model = colmap.read_model(out, with_xys=True)
    # COLMAP ignores two-view tracks by default: every point seen 3+ times is triangulated
    n_multi = (np.bincount(np.concatenate(tracks.point_ids)) >= 3).sum()
    assert len(model.point3D_ids) >= 0.98 * n_multi
    for i, v in enumerate(views):
        im = model.image_by_name(v.name)
        # positions come back in the hloc convention
        np.testing.assert_allclose(im.xys, tracks.keypoints[i], atol=1e-4)
        sel = im.point3D_ids >= 0
        gt = tracks.points3D[tracks.point_ids[i][sel]]
        err = np.abs(model.lookup_xyz(im.point3D_ids[sel]) - gt)
        assert err.max() < 1e-3
    covis = colmap.covisibility(model)
    assert covis[1][2] > 0


def test_verify_matches_ransac(tmp_path, data):
    _, views, tracks = data
    ref, db, n2i = database_with_keypoints(tmp_path, views, tracks)
    colmap.import_matches(db, n2i, all_matches(views, tracks))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b, _ in all_matches(views, tracks)))
    stats = colmap.verify_matches(db, pairs)
    assert stats["num_verified_pairs"] == 10
    assert stats["num_inlier_matches"] == sum(len(m) for *_, m in all_matches(views, tracks))
