"""Which pairs ``reconstruct`` matches when no pairs file is given.

* up to ``exhaustive_max_images`` images: every pair;
* beyond, :func:`pairs_for_images`: a retrieval-free *sequential + logarithmic* scheme in name
  order (each image with its next ``window`` images and the images 2^k positions ahead), about
  ``n * (window + log2 n)`` pairs, for captures whose names follow the capture order;
* or :func:`retrieval_pairs`: each image's ``k`` most similar images by the global descriptors of
  :mod:`casp_hloc.extract_global` (no download), for unordered collections.
"""
from __future__ import annotations

from pathlib import Path

from .utils.parsers import parse_pairs


def pairs_for_images(names: list[str], exhaustive_max_images: int = 50, window: int = 10
                     ) -> list[tuple[str, str]]:
    """Exhaustive pairs for small sets, sequential window + logarithmic links otherwise
    (see the module docstring). Names keep their given order."""
    n = len(names)
    if n <= exhaustive_max_images:
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    if window < 1:
        raise ValueError(f"pairs.window must be >= 1, got {window}")
    offsets = list(range(1, window + 1))
    k = 1
    while 2 ** k < n:
        if 2 ** k > window:
            offsets.append(2 ** k)
        k += 1
    return [(names[i], names[i + d]) for i in range(n) for d in offsets if i + d < n]


def retrieval_pairs(images: Path, names: list[str], outputs: Path, k: int,
                    overwrite: bool = False) -> list[tuple[str, str]]:
    """Each image's ``k`` most similar images (descriptors and the ranked pairs written into
    ``outputs``: ``global-feats-casp_gem.h5``, ``pairs-retrieval.txt``) as unordered pairs, the
    first occurrence kept."""
    from . import extract_global, pairs_from_retrieval  # lazily: pulls in torch and the model
    if k < 1:
        raise ValueError(f"pairs.retrieval must be >= 1 (top-k), got {k}")
    descriptors = extract_global.main({}, images, export_dir=outputs, image_list=names,
                                      overwrite=overwrite)
    ranked = pairs_from_retrieval.main(descriptors, Path(outputs) / "pairs-retrieval.txt", k)
    seen, pairs = set(), []
    for a, b in parse_pairs(ranked):
        if frozenset((a, b)) not in seen:
            seen.add(frozenset((a, b)))
            pairs.append((a, b))
    return pairs
