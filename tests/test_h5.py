import h5py
import numpy as np
import pytest

from casp_hloc.utils import h5
from hloc_reader import get_keypoints as hloc_get_keypoints
from hloc_reader import get_matches as hloc_get_matches
from hloc_reader import inloc_style_matches
from hloc_reader import list_h5_names as hloc_list_names


def test_pair_keys():
    assert h5.names_to_pair("db/1.jpg", "q/a/2.jpg") == "db-1.jpg/q-a-2.jpg"
    assert h5.names_to_pair_old("db/1.jpg", "q/2.jpg") == "db-1.jpg_q-2.jpg"


def test_features_round_trip_and_layout(tmp_path):
    path = tmp_path / "feats.h5"
    rng = np.random.default_rng(0)
    kpts = rng.uniform(0, 470, (7, 2)).astype(np.float64)  # float64 in -> float32 on disk
    scores = rng.uniform(size=7)
    h5.write_features(path, "db/sub/1.jpg", kpts, scores, (313, 471))
    h5.write_features(path, "2.png", np.zeros((0, 2)), np.zeros(0), (20, 10))
    with h5py.File(path, "r") as f:
        group = f["db"]["sub"]["1.jpg"]  # nested groups
        assert group["keypoints"].dtype == np.float32 and group["keypoints"].shape == (7, 2)
        assert group["scores"].dtype == np.float32 and group["scores"].shape == (7,)
        assert group["image_size"][()].tolist() == [313, 471]
        assert f["2.png"]["keypoints"].shape == (0, 2)
    out = h5.read_keypoints(path, "db/sub/1.jpg")
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, kpts.astype(np.float32))
    assert h5.read_image_size(path, "db/sub/1.jpg") == (313, 471)
    assert h5.read_keypoints(path, "2.png").shape == (0, 2)
    assert h5.list_h5_names(path) == ["2.png", "db/sub/1.jpg"]
    assert sorted(hloc_list_names(path)) == ["2.png", "db/sub/1.jpg"]
    np.testing.assert_array_equal(hloc_get_keypoints(path, "db/sub/1.jpg"), out)
    # overwrite replaces the group
    h5.write_features(path, "2.png", np.ones((3, 2)), np.ones(3), (20, 10))
    assert h5.read_keypoints(path, "2.png").shape == (3, 2)
    with pytest.raises(KeyError, match="3.png"):
        h5.read_keypoints(path, "3.png")
    with pytest.raises(ValueError, match="must be \\(K, 2\\)"):
        h5.write_features(path, "x", np.zeros((3, 3)), np.zeros(3), (4, 4))
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        h5.read_keypoints(tmp_path / "missing.h5", "x")


def test_read_hloc_written_features(tmp_path):
    # hloc extract_features writes float16 keypoints; match_dense writes "score" and no image_size.
    path = tmp_path / "hloc.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("a/1.jpg/keypoints", data=np.array([[1.5, 2.25]], np.float16))
        f.create_dataset("a/1.jpg/score", data=np.array([3.0]))
    kp = h5.read_keypoints(path, "a/1.jpg")
    assert kp.dtype == np.float32 and kp.tolist() == [[1.5, 2.25]]
    assert h5.read_image_size(path, "a/1.jpg") is None
    assert h5.read_scores(path, "a/1.jpg").tolist() == [3.0]


@pytest.mark.parametrize("data", [np.zeros((2, 5), np.float32), np.zeros(10, np.float32),
                                  np.zeros((5, 2, 1), np.float32), np.array([[b"a", b"b"]])])
def test_keypoints_of_another_layout_are_refused(tmp_path, data):
    """#24 item 5: (2, K) keypoints of another tool were reshaped into garbage points."""
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("a.jpg/keypoints", data=data)
    for read in (h5.read_keypoints, h5.num_keypoints):
        with pytest.raises(ValueError, match=r"other.h5: keypoints of image 'a.jpg' have shape"):
            read(path, "a.jpg")
    with pytest.raises(ValueError, match="other.h5"):
        h5.find_features([path], {"a.jpg"})


def test_matches_round_trip_reversed_and_layout(tmp_path):
    path = tmp_path / "m.h5"
    m0 = np.array([2, -1, 0, -1, 1], np.int64)
    s0 = np.array([0.9, 0, 0.5, 0, 0.25])
    h5.write_matches(path, "q/a.jpg", "db/b.jpg", m0, s0, num_keypoints1=3)
    with h5py.File(path, "r") as f:
        group = f["q-a.jpg"]["db-b.jpg"]
        assert group["matches0"].dtype == np.int32 and group["matches0"].shape == (5,)
        assert group["matching_scores0"].dtype == np.float32
    matches, scores = h5.get_matches(path, "q/a.jpg", "db/b.jpg")
    assert matches.dtype == np.int64 and scores.dtype == np.float32
    assert matches.tolist() == [[0, 2], [2, 0], [4, 1]]
    assert scores.tolist() == [np.float32(0.9), 0.5, 0.25]
    rmatches, rscores = h5.get_matches(path, "db/b.jpg", "q/a.jpg")
    assert rmatches.tolist() == [[2, 0], [0, 2], [1, 4]]
    np.testing.assert_array_equal(rscores, scores)
    with h5py.File(path, "r") as f:
        assert h5.find_pair(f, "db/b.jpg", "q/a.jpg") == ("q-a.jpg/db-b.jpg", True)
        with pytest.raises(ValueError, match="different list of pairs"):
            h5.find_pair(f, "q/a.jpg", "other.jpg")
    # the hloc-style reader agrees
    hm, hs = hloc_get_matches(path, "db/b.jpg", "q/a.jpg")
    np.testing.assert_array_equal(hm, rmatches)
    np.testing.assert_array_equal(hs, rscores)
    assert h5.list_h5_names(path) == ["q-a.jpg/db-b.jpg"]
    assert h5.has_pair(path, "db/b.jpg", "q/a.jpg") and not h5.has_pair(path, "q/a.jpg", "x")


def test_matches_full_length_for_inloc_reader(tmp_path):
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    h5.write_features(feats, "q.jpg", np.arange(10).reshape(5, 2), np.ones(5), (9, 9))
    h5.write_features(feats, "d.jpg", np.arange(6).reshape(3, 2) + 100, np.ones(3), (9, 9))
    h5.write_matches(matches, "q.jpg", "d.jpg", np.array([-1, 2, -1, 0, -1]), np.ones(5))
    kq, kd = inloc_style_matches(feats, matches, "q.jpg", "d.jpg")
    assert kq.tolist() == [[2, 3], [6, 7]] and kd.tolist() == [[104, 105], [100, 101]]


def test_read_old_keys_and_int16(tmp_path):
    path = tmp_path / "old.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("a.jpg_b.jpg/matches0", data=np.array([1, -1, 0], np.int16))
        f.create_dataset("a.jpg_b.jpg/matching_scores0", data=np.array([1, 0, .5], np.float16))
    matches, scores = h5.get_matches(path, "b.jpg", "a.jpg")
    assert matches.tolist() == [[1, 0], [0, 2]] and scores.dtype == np.float32
    np.testing.assert_allclose(scores, [1.0, 0.5])


def test_write_matches_validation(tmp_path):
    path = tmp_path / "m.h5"
    with pytest.raises(ValueError, match="one-to-one"):
        h5.write_matches(path, "a", "b", np.array([1, 1]), np.ones(2))
    with pytest.raises(ValueError, match="outside"):
        h5.write_matches(path, "a", "b", np.array([3, -1]), np.ones(2), num_keypoints1=3)
    with pytest.raises(TypeError, match="integers"):
        h5.write_matches(path, "a", "b", np.array([0.5]), np.ones(1))
    h5.write_matches(path, "a", "b", np.zeros(0, np.int32), np.zeros(0))  # empty is fine
    m, s = h5.get_matches(path, "b", "a")
    assert m.shape == (0, 2) and s.shape == (0,)


def test_provenance(tmp_path):
    path = tmp_path / "f.h5"
    h5.write_features(path, "a", np.zeros((1, 2)), np.ones(1), (3, 3))
    assert h5.read_provenance(path) is None
    h5.write_provenance(path, {"fingerprint": "abc", "conf": {"x": 1}})
    assert h5.read_provenance(path) == {"conf": {"x": 1}, "fingerprint": "abc"}


def test_long_matches_are_compressed_and_readable(tmp_path):
    path = tmp_path / "m.h5"
    m0 = np.full(5000, -1, np.int32)
    m0[::50] = np.arange(100)
    h5.write_matches(path, "a", "b", m0, (m0 >= 0).astype(np.float32))
    with h5py.File(path, "r") as f:
        assert f["a/b/matches0"].compression == "gzip"
        np.testing.assert_array_equal(f["a/b/matches0"][()], m0)
    assert path.stat().st_size < m0.nbytes
    m, _ = hloc_get_matches(path, "b", "a")
    assert m.tolist() == [[i, 50 * i] for i in range(100)]


def test_pair_key_rules_refuse_colliding_pairs():
    assert h5.flat_name("db/sub/1.jpg") == "db-sub-1.jpg"
    h5.check_pair_keys([("a.jpg", "sub/x.jpg"), ("a.jpg", "b.jpg"), ("b.jpg", "sub/x.jpg")], "p")
    with pytest.raises(ValueError, match="'a.jpg sub/x.jpg' and 'a.jpg sub-x.jpg'"):
        h5.check_pair_keys([("a.jpg", "sub/x.jpg"), ("a.jpg", "sub-x.jpg")], "pairs.txt")
    with pytest.raises(ValueError, match="in both orders"):
        h5.check_pair_keys([("a/b", "a-b")], "pairs.txt")


def test_stored_pairs_features_and_padding_of_grown_images(tmp_path):
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    with h5py.File(matches, "w"):
        pass
    assert not h5.has_groups(matches)
    h5.write_matches(matches, "db/1.jpg", "q.jpg", np.array([1, -1]), np.array([0.5, 0.0]))
    h5.write_matches(matches, "q.jpg", "db/1.jpg", np.array([0]), np.array([0.5]))
    assert h5.has_groups(matches)
    pairs = [("q.jpg", "db/1.jpg"), ("db/1.jpg", "x.jpg"), ("db/1.jpg", "q.jpg")]
    assert h5.stored_pairs(matches, pairs) == {0, 2}
    h5.pad_pairs_of(matches, {"db/1.jpg": 4})
    m, _ = h5.get_matches(matches, "db/1.jpg", "q.jpg")
    with h5py.File(matches, "r") as f:
        assert f["db-1.jpg/q.jpg/matches0"][()].tolist() == [1, -1, -1, -1]
        assert f["q.jpg/db-1.jpg/matches0"][()].tolist() == [0]  # another first image
        assert h5.stored_pair_names(f, "db-1.jpg/q.jpg") == ("db/1.jpg", "q.jpg")
    assert m.tolist() == [[0, 1]]
    h5.write_features(feats, "db/1.jpg", np.ones((2, 2)), np.ones(2), (8, 6))
    other = tmp_path / "g.h5"
    h5.write_features(other, "db/1.jpg", np.zeros((3, 2)), np.ones(3), (8, 6))
    h5.write_features(other, "q.jpg", np.zeros((1, 2)), np.ones(1), (5, 5))
    found = h5.find_features([feats, other], {"db/1.jpg", "q.jpg", "none.jpg"})
    assert sorted(found) == ["db/1.jpg", "q.jpg"] and len(found["db/1.jpg"][0]) == 2  # first wins
    assert found["q.jpg"][2] == (5, 5)


def test_image_digest_is_recorded_with_the_keypoints(tmp_path):
    path = tmp_path / "f.h5"
    h5.write_features(path, "a.jpg", np.zeros((2, 2)), np.ones(2), (4, 4), image_digest="ab12")
    h5.write_features(path, "b.jpg", np.zeros((2, 2)), np.ones(2), (4, 4))
    assert h5.read_image_digest(path, "a.jpg") == "ab12"
    assert h5.read_image_digest(path, "b.jpg") is None and h5.read_image_digest(path, "c") is None
    assert sorted(hloc_list_names(path)) == ["a.jpg", "b.jpg"]  # hloc's reader ignores it
