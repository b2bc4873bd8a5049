"""casp_hloc.matchers.feature_cache: entries are found only under the key they were made with."""
from __future__ import annotations

import numpy as np
import pytest

from casp_hloc.matchers import CasPMatcher
from casp_hloc.matchers.feature_cache import FeatureCache, feature_nbytes
from conftest import textured_image


@pytest.fixture(scope="module")
def encoded():
    m = CasPMatcher("random", resize_max=128, threshold=0.0)
    image, _ = m.prepare(textured_image(96, 128, seed=1))
    return m, image, m.encode_prepared(image)


def test_hit_only_for_the_same_image_size_weights_and_mode(encoded):
    m, image, feats = encoded
    cache = FeatureCache()
    cache.put(m, "a.jpg", (128, 96), feats)
    assert cache.get(m, "a.jpg", (128, 96)) is feats
    assert cache.get(m, "b.jpg", (128, 96)) is None            # another image
    assert cache.get(m, "a.jpg", (96, 64)) is None             # another network size
    other_weights = CasPMatcher("random", resize_max=128, threshold=0.0, seed=1)
    assert cache.get(other_weights, "a.jpg", (128, 96)) is None
    other_conf = CasPMatcher("random", resize_max=256, threshold=0.0)
    assert cache.get(other_conf, "a.jpg", (128, 96)) is None   # a setting that changes results
    same = CasPMatcher("random", resize_max=128, threshold=0.0)
    assert cache.get(same, "a.jpg", (128, 96)) is feats        # same weights and settings
    same.model.fast(bf16=False)                                # another execution mode
    assert cache.get(same, "a.jpg", (128, 96)) is None
    same.model.fast(False)
    assert cache.get(same, "a.jpg", (128, 96)) is feats
    assert (cache.hits, cache.misses) == (3, 5)


def test_bytes_are_counted_and_dropped(encoded):
    m, image, feats = encoded
    cache = FeatureCache()
    size = feature_nbytes(feats)
    assert size == m.feature_bytes((image.shape[1], image.shape[0]))
    cache.put(m, "a", (128, 96), feats)
    cache.put(m, "b", (128, 96), feats)
    cache.put(m, "b", (128, 96), feats)  # replaced, not counted twice
    assert (len(cache), cache.nbytes, cache.peak_bytes) == (2, 2 * size, 2 * size)
    cache.drop(m, "a", (128, 96))
    cache.drop(m, "a", (128, 96))        # absent: nothing happens
    assert (len(cache), cache.nbytes, cache.peak_bytes) == (1, size, 2 * size)


def test_encoded_features_are_the_forwards_own(encoded):
    """Matching cached features twice gives the same result (nothing in them is consumed)."""
    m, image, feats = encoded
    scale = np.ones(2, np.float32)
    other, _ = m.prepare(textured_image(96, 128, seed=2))
    f1 = m.encode_prepared(other)
    first = m.match_encoded([(feats, scale, f1, scale)])[0]
    again = m.match_encoded([(feats, scale, f1, scale)])[0]
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    assert len(first["scores"]) > 0
