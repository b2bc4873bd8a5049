"""Exact features and matches for the Cambridge / 7-Scenes pipeline tests: the synthetic scene's
tracks written where the matching steps put their outputs (they then find every pair done)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from casp_hloc.utils import h5


def write_ground_truth_matches(scene, db: Sequence, queries: Sequence, paths: Mapping[str, Path],
                               num_points: int = 3000) -> None:
    """Database features + every database pair (mapping files), database + query features +
    every query-database pair (localization files), from exact tracks of ``db + queries``
    (hloc-convention keypoints at the image size)."""
    views = list(db) + list(queries)
    tracks = scene.make_tracks(views, num_points=num_points, seed=3)
    Path(paths["features"]).parent.mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(views):
        kp = tracks.keypoints[i]
        files = [paths["query_features"]] + ([paths["features"]] if i < len(db) else [])
        for f in files:
            h5.write_features(f, v.name, kp, np.ones(len(kp), np.float32), (v.width, v.height))

    def write(path, i, j):
        m = tracks.matches(i, j)
        m0 = np.full(len(tracks.keypoints[i]), -1, np.int32)
        m0[m[:, 0]] = m[:, 1]
        h5.write_matches(path, views[i].name, views[j].name, m0, (m0 >= 0).astype(np.float32))

    for i in range(len(db)):
        for j in range(i + 1, len(db)):
            write(paths["sfm_matches"], i, j)
    for i in range(len(db), len(views)):
        for j in range(len(db)):
            write(paths["loc_matches"], i, j)
