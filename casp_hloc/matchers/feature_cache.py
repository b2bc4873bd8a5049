"""Per-image encoder outputs kept between the pairs of a run (the encoder cache).

An entry is one image's :meth:`casp_hloc.models.casp.CasP.encode_image` output, on the matcher's
device. Its key holds everything the features depend on: the matcher (weights, every setting that
changes results, the model's execution mode: :attr:`CasPMatcher.cache_key`), the image and its
network size, so features made under another size, weights or mode are never returned. Which
entries to drop and when is decided ahead by :mod:`casp_hloc.match_plan`; the cache counts its
bytes (``nbytes``, ``peak_bytes``) so that the plan's budget can be checked.
"""
from __future__ import annotations

from typing import Hashable

import torch


def feature_nbytes(feats: dict[str, torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in feats.values())


class FeatureCache:
    def __init__(self):
        self.entries: dict[tuple, dict[str, torch.Tensor]] = {}
        self.nbytes = 0
        self.peak_bytes = 0
        self.hits = self.misses = 0

    @staticmethod
    def key(matcher, image: Hashable, size: tuple[int, int]) -> tuple:
        """(matcher's cache key, image id, network (W, H))."""
        return (matcher.cache_key, image, tuple(int(v) for v in size))

    def get(self, matcher, image: Hashable, size: tuple[int, int]):
        """The cached features of ``image`` at network ``size`` for ``matcher``, or None."""
        feats = self.entries.get(self.key(matcher, image, size))
        if feats is None:
            self.misses += 1
        else:
            self.hits += 1
        return feats

    def put(self, matcher, image: Hashable, size: tuple[int, int],
            feats: dict[str, torch.Tensor]) -> None:
        key = self.key(matcher, image, size)
        self.drop_key(key)
        self.entries[key] = feats
        self.nbytes += feature_nbytes(feats)
        self.peak_bytes = max(self.peak_bytes, self.nbytes)

    def drop(self, matcher, image: Hashable, size: tuple[int, int]) -> None:
        self.drop_key(self.key(matcher, image, size))

    def drop_key(self, key: tuple) -> None:
        feats = self.entries.pop(key, None)
        if feats is not None:
            self.nbytes -= feature_nbytes(feats)

    def __len__(self) -> int:
        return len(self.entries)
