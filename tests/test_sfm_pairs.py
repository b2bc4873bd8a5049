"""casp_hloc.sfm_pairs: the pairs reconstruct matches when none are given (retrieval pairs:
tests/test_reconstruct.py, which runs them end to end)."""
import pytest

from casp_hloc import sfm_pairs


def test_pairs_strategy():
    names = [f"{i:03d}.jpg" for i in range(100)]
    small = sfm_pairs.pairs_for_images(names[:10])
    assert len(small) == 45
    big = sfm_pairs.pairs_for_images(names, exhaustive_max_images=50, window=5)
    assert len(set(big)) == len(big) and all(a < b for a, b in big)
    # window neighbours + power-of-two links (8, 16, 32, 64) for every image that has them
    expected = sum(100 - k for k in (1, 2, 3, 4, 5, 8, 16, 32, 64))
    assert len(big) == expected
    assert ("000.jpg", "064.jpg") in big and ("000.jpg", "006.jpg") not in big


def test_bad_settings_are_refused(tmp_path):
    names = [f"{i:03d}.jpg" for i in range(20)]
    with pytest.raises(ValueError, match="pairs.window"):
        sfm_pairs.pairs_for_images(names, exhaustive_max_images=5, window=0)
    with pytest.raises(ValueError, match="pairs.retrieval"):
        sfm_pairs.retrieval_pairs(tmp_path, names, tmp_path, 0)
