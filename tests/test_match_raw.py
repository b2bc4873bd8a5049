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
