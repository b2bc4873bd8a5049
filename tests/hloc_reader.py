"""A reader that reads h5 files exactly as hloc's readers do (our own code, written from the
semantics in the interface spec): used by tests to check that hloc would accept our files.

Keypoints come back as stored (pixel centres at integers, original resolution)."""
from __future__ import annotations

import h5py
import numpy as np


def names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0, name1):
    return names_to_pair(name0, name1, separator="_")


def find_pair(hfile, name0, name1):
    # hloc: plain `key in hfile` membership, four keys in this order.
    for key, reverse in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
                         (names_to_pair_old(name0, name1), False),
                         (names_to_pair_old(name1, name0), True)):
        if key in hfile:
            return key, reverse
    raise ValueError(f"Could not find pair {(name0, name1)}")


def get_keypoints(path, name):
    with h5py.File(str(path), "r", libver="latest") as hfile:
        return hfile[name]["keypoints"].__array__()


def get_matches(path, name0, name1):
    with h5py.File(str(path), "r", libver="latest") as hfile:
        pair, reverse = find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores[idx]


def list_h5_names(path):
    names = []
    with h5py.File(str(path), "r", libver="latest") as fd:
        def visit_fn(_, obj):
            if isinstance(obj, h5py.Dataset):
                names.append(obj.parent.name.strip("/"))
        fd.visititems(visit_fn)
    return list(set(names))


def inloc_style_matches(features, matches_path, query, db):
    """localize_inloc reads the (query, db) new key directly and boolean-indexes the keypoints."""
    kq = get_keypoints(features, query)
    kd = get_keypoints(features, db)
    with h5py.File(str(matches_path), "r") as f:
        m = f[names_to_pair(query, db)]["matches0"].__array__()
    v = m > -1
    return kq[v], kd[m[v]]


def check_hloc_files(features, matches_path, pairs):
    """Read every pair as hloc's triangulation / localize_sfm / localize_inloc would; return the
    number of matches. Raises AssertionError on anything hloc would choke on."""
    names = set(list_h5_names(features))
    total = 0
    for a, b in pairs:
        assert a in names and b in names, (a, b)
        ka, kb = get_keypoints(features, a), get_keypoints(features, b)
        assert ka.ndim == 2 and ka.shape[1] == 2 and ka.dtype == np.float32
        m, s = get_matches(matches_path, a, b)
        assert m.ndim == 2 and m.shape[1] == 2 and len(s) == len(m)
        if len(m):
            assert m[:, 0].max() < len(ka) and m[:, 1].max() < len(kb) and m.min() >= 0
        kq, kd = inloc_style_matches(features, matches_path, a, b)
        assert len(kq) == len(kd) == len(m)
        total += len(m)
    return total
