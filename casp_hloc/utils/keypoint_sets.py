"""What a matches file records of the keypoints it indexes: per image the count and a digest of
the keypoint set (provenance key ``keypoint_sets``), and the check every reader of a features +
matches pair makes against it (a features file rebuilt or replaced after the matching would make
the indices point at other points)."""
from __future__ import annotations

import hashlib
from typing import Mapping

import numpy as np

from . import h5

KEYPOINT_SETS = "keypoint_sets"  # matches provenance: {image: [count, digest]} it indexes


def keypoint_digest(keypoints: np.ndarray) -> str:
    """A short digest of a keypoint set (its float32 x, y rows in order)."""
    data = np.ascontiguousarray(keypoints, np.float32).tobytes()
    return hashlib.sha1(data).hexdigest()[:16]


def keypoint_sets(features_file, names) -> dict[str, list]:
    """``{image: [count, digest]}`` of the keypoint sets of ``names`` in ``features_file``: what
    a matches file records of the keypoints its indices point at."""
    with h5.open_h5(features_file) as hfile:
        out = {}
        for name in sorted(set(names)):
            if h5.has_keypoints(hfile, name):
                kp = h5.read_keypoints(hfile, name)
                out[name] = [len(kp), keypoint_digest(kp)]
    return out


def check_indexed_keypoints(recorded: Mapping | None, name: str, keypoints: np.ndarray,
                            matches, features) -> None:
    """Refuse keypoints of ``name`` other than those the matches file recorded when it was
    written (``recorded``: its :data:`KEYPOINT_SETS`; None, e.g. a file written by hloc, or an
    image it does not record: nothing to check). Keypoints appended later (``extend_keypoints``)
    keep the recorded ones as a prefix and pass."""
    if not recorded or name not in recorded:
        return
    count, digest = recorded[name]
    if len(keypoints) < count or keypoint_digest(keypoints[:count]) != digest:
        raise ValueError(
            f"{matches} indexes other keypoints of {name} than {features} holds ({count} "
            f"recorded when the matches were written, {len(keypoints)} now, not the same "
            "points): the features file was rebuilt or replaced after the matches were made. "
            "Use the features file that matching wrote with these matches, or match again.")


def recorded_keypoint_sets(matches) -> dict | None:
    """The keypoint sets a matches file of ours records (None for other files)."""
    return (h5.read_provenance(matches) or {}).get(KEYPOINT_SETS)
