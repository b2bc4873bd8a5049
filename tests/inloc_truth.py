"""Exact matches for the small mini InLoc dataset (shared by the InLoc tests)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from casp_hloc.datasets import mini_inloc, read_manifest
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs


def write_ground_truth_matches(dataset: Path, features: Path, matches: Path) -> None:
    """Exact tracks per floor (cutouts + queries) as hloc files; pairs across floors get an
    empty (all -1) matches0, as a matcher finding nothing would write."""
    floors = mini_inloc.build_floors(mini_inloc.VARIANTS["small"])
    index = {}
    for fl in floors.values():
        views = fl["cutouts"] + fl["queries"]
        tracks = fl["scene"].make_tracks(views, num_points=2000, seed=5)
        for i, v in enumerate(views):
            kp = tracks.keypoints[i]
            h5.write_features(features, v.name, kp, np.ones(len(kp), np.float32),
                              (v.width, v.height))
            index[v.name] = (tracks, i)
    for k, (q, r) in enumerate(parse_pairs(dataset / read_manifest(dataset)["pairs"])):
        (tq, iq), (tr, ir) = index[q], index[r]
        m0 = np.full(len(tq.keypoints[iq]), -1, np.int32)
        if tq is tr:
            m = tq.matches(iq, ir)
            m0[m[:, 0]] = m[:, 1]
        # stored as (cutout, query) for one pair in two: the reader must find either order
        if k % 2 and tq is tr:
            m1 = np.full(len(tr.keypoints[ir]), -1, np.int32)
            m1[m0[m0 >= 0]] = np.flatnonzero(m0 >= 0)
            h5.write_matches(matches, r, q, m1, (m1 >= 0).astype(np.float32))
        else:
            h5.write_matches(matches, q, r, m0, (m0 >= 0).astype(np.float32))
