"""casp_hloc.match_raw (stage 1 of match_pairs): image checks and batching; the matching itself
runs end to end in test_match_pairs.py (resume, kills) and test_distributed.py (ranks)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from casp_hloc.match_raw import check_images, make_batches
from casp_hloc.utils.distributed import Dist


def test_batches_group_equal_network_sizes_in_file_order():
    pairs = [("a", "b"), ("a", "c"), ("b", "a"), ("c", "b"), ("b", "b2")]
    net = {"a": (64, 64), "b": (64, 64), "b2": (64, 64), "c": (96, 64)}
    # groups sorted by (size0, size1); file order inside a group; batches cut per group
    assert make_batches(pairs, net, 2) == [[0, 2], [4], [1], [3]]
    assert make_batches(pairs, net, 1) == [[0], [2], [4], [1], [3]]


def image_sizes(names, image_dir, dist, num_workers):
    return check_images(names, image_dir, dist, num_workers)[0]


def test_image_sizes_list_missing_then_unreadable_images(tmp_path, monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 60), np.uint8))
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "sub" / "b.png"), np.zeros((30, 20), np.uint8))
    assert image_sizes(["a.png", "sub/b.png"], tmp_path, Dist(), 0) == {
        "a.png": (60, 40), "sub/b.png": (20, 30)}
    with pytest.raises(FileNotFoundError, match=r"1 image\(s\) of the pairs are missing"):
        image_sizes(["a.png", "x.png"], tmp_path, Dist(), 0)
    (tmp_path / "bad.png").write_bytes(b"no image")
    with pytest.raises(ValueError, match=r"1 image\(s\) cannot be read:\n  .*bad.png"):
        image_sizes(["a.png", "bad.png"], tmp_path, Dist(), 0)


def test_image_digests_are_the_files_sha1(tmp_path, monkeypatch):
    import hashlib

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 60), np.uint8))
    cv2.imwrite(str(tmp_path / "sub" / "b.png"), np.full((30, 20), 7, np.uint8))
    sizes, digests = check_images(["a.png", "sub/b.png"], tmp_path, Dist(), 0)
    assert sizes == {"a.png": (60, 40), "sub/b.png": (20, 30)}
    assert digests == {n: hashlib.sha1((tmp_path / n).read_bytes()).hexdigest()
                       for n in ("a.png", "sub/b.png")}


# ----------------------------------------------------------------------------- encoder cache
def _crops(root, n=6):
    """n overlapping 128x96 crops of one texture (pairs between them match)."""
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur((rng.random((200, 260)) * 255).astype(np.uint8), (0, 0), 2)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    root.mkdir(parents=True, exist_ok=True)
    names = [f"v{i}.png" for i in range(n)]
    for i, name in enumerate(names):
        assert cv2.imwrite(str(root / name), base[4 * i:4 * i + 96, 5 * i:5 * i + 128])
    return names


def _run(root, pairs, out, caplog, **conf):
    import logging

    from casp_hloc import match_pairs
    from casp_hloc.conf import merge

    caplog.clear()
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        conf = merge(match_pairs.confs["casp_sfm"],
                     {"model": {"threshold": 0.0, "resize_max": 160}, "batch_size": 1,
                      "num_workers": 0, "num_threads": 1, **conf})
        return match_pairs.main(conf, pairs, root, out, weights="random"), caplog.text
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)


def _correspondences(feats, matches):
    import h5py

    out = {}
    with h5py.File(feats, "r") as ff, h5py.File(matches, "r") as fm:
        for a in fm:
            for b in fm[a]:
                m = fm[a][b]["matches0"][()]
                out[(a, b)] = np.concatenate([ff[a]["keypoints"][()][m >= 0],
                                              ff[b]["keypoints"][()][m[m >= 0]]], axis=1)
    return out


def test_eviction_keeps_results_identical_and_the_cache_off_path_agrees(tmp_path, caplog):
    import itertools
    import re

    names = _crops(tmp_path / "images")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in itertools.combinations(names, 2)))
    (fa, ma), log_all = _run(tmp_path / "images", pairs, tmp_path / "all", caplog)
    # about two images' features (1.1 MB each at 128x96): images leave and come back
    (fe, me), log_evict = _run(tmp_path / "images", pairs, tmp_path / "evict", caplog,
                               encoder_cache_mb=2.5)
    (fo, mo), _ = _run(tmp_path / "images", pairs, tmp_path / "off", caplog, encoder_cache_mb=0)
    encoded = [int(re.search(r"(\d+) images encoded (\d+) times", t).group(2))
               for t in (log_all, log_evict)]
    assert encoded[0] == 6 < encoded[1] < 2 * 15
    peak = float(re.search(r"encoder cache peak (\d+) MB", log_evict).group(1))
    assert peak <= 2.5
    # every image encoded alone and every pair matched alone: the bits do not depend on order
    assert fe.read_bytes() == fa.read_bytes() and me.read_bytes() == ma.read_bytes()
    # the uncached path encodes both images of a pair as one batch: float rounding only
    ref, off = _correspondences(fa, ma), _correspondences(fo, mo)
    assert ref.keys() == off.keys() and sum(len(c) for c in ref.values()) > 100
    for pair, c in ref.items():
        assert abs(len(off[pair]) - len(c)) <= max(2, 0.02 * len(c))
        same = {tuple(np.round(r, 3)) for r in c} & {tuple(np.round(r, 3)) for r in off[pair]}
        assert len(same) >= 0.97 * len(c)


def test_cache_budget_is_checked(tmp_path):
    from casp_hloc import match_pairs

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    for bad in (-1, "1GB", None):
        with pytest.raises(ValueError, match="encoder_cache_mb"):
            match_pairs.main({"encoder_cache_mb": bad}, pairs, tmp_path, tmp_path / "out")
