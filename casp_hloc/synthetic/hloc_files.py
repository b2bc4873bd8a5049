"""Write exact ground-truth tracks (:class:`casp_hloc.synthetic.scene.Tracks`) as hloc files.

Keypoints are written in the hloc convention (pixel centres at integers), exactly as the
matching stage would: a features h5 (one group per view) and a matches h5 (``matches0`` over
all keypoints of the first image, -1 = unmatched), plus an optional pairs file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..utils import h5, io
from .scene import Tracks, View


def write_tracks(tracks: Tracks, views: list[View], features: Path, matches: Path | None = None,
                 pairs: list[tuple[int, int]] | None = None, pairs_file: Path | None = None,
                 min_matches: int = 0) -> list[tuple[str, str]]:
    """Write the tracks' keypoints to ``features`` and, for ``pairs`` of view indices
    (default: all i < j), their exact matches to ``matches``. Pairs with fewer than
    ``min_matches`` matches are still written (possibly empty). Returns the name pairs
    (also written to ``pairs_file`` when given)."""
    features = Path(features)
    features.parent.mkdir(parents=True, exist_ok=True)
    with h5.open_h5(features, "a") as fh:
        for v, kp in zip(views, tracks.keypoints):
            h5.write_features(fh, v.name, kp, np.ones(len(kp), np.float32), (v.width, v.height))
    if pairs is None:
        pairs = [(i, j) for i in range(len(views)) for j in range(i + 1, len(views))]
    names = []
    if matches is not None:
        with h5.open_h5(matches, "a") as fh:
            for i, j in pairs:
                m = tracks.matches(i, j)
                if len(m) < min_matches:
                    m = m[:0]
                m0 = np.full(len(tracks.keypoints[i]), -1, np.int32)
                m0[m[:, 0]] = m[:, 1]
                s0 = np.where(m0 >= 0, 1.0, 0.0).astype(np.float32)
                h5.write_matches(fh, views[i].name, views[j].name, m0, s0)
                names.append((views[i].name, views[j].name))
    else:
        names = [(views[i].name, views[j].name) for i, j in pairs]
    if pairs_file is not None:
        io.write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in names))
    return names
