"""THE module that owns the hloc h5 layout (features and matches files), both directions.

Every coordinate stored in or returned from these files is in hloc's convention: original image
resolution, pixel centres at integer coordinates (see :mod:`casp_hloc.utils.pixels`).

Features file: one group per image, keyed by its POSIX path relative to the image root (``/``
makes nested groups), with ``keypoints`` (K, 2) float32, ``scores`` (K,) float32 and
``image_size`` (2,) int64 = (width, height). hloc's own files are read too (float16 keypoints,
``score`` instead of ``scores``, no ``image_size``).

Matches file: one group per pair, key :func:`names_to_pair` (``a-b.jpg/c.jpg``: a nested group per
first image), with ``matches0`` (K0,) int32 over ALL keypoints of the first image (-1 =
unmatched) and ``matching_scores0`` (K0,) float32 (gzip-compressed when long; every HDF5 reader
decompresses transparently). hloc's files are read too (int16 ``matches0``,
float16 scores, old flat ``a_b`` keys, pairs stored in the reverse order).

Every function accepts either a path (the file is opened and closed) or an open ``h5py.File``
(used as is, so a stage can keep one handle open, which is much faster with many groups).
"""
from __future__ import annotations

import json
from typing import Iterable, Mapping, Sequence

import h5py
import numpy as np

from .h5_files import file_name as _file_name
from .h5_files import open_h5  # noqa: F401 (every reader and writer of the layout opens through it)

KEYPOINTS = "keypoints"
IMAGE_DIGEST = "image_sha1"  # group attribute: SHA-1 of the image file the keypoints came from
SCORES = "scores"
IMAGE_SIZE = "image_size"
MATCHES0 = "matches0"
MATCHING_SCORES0 = "matching_scores0"
_COMPRESS_MIN = 256  # matches0 at least this long are stored gzip-compressed
_PROVENANCE_ATTR = "casp_hloc"  # root attribute: JSON with the conf/weights fingerprint
_NAMES_ATTR = "names"  # pair group attribute: JSON [name0, name1] (the unflattened names)


class PairKeyCollision(ValueError):
    """Two different pairs of image names map to the same matches key (hloc's ``/`` -> ``-``)."""


# ------------------------------------------------------------------------------------ pair keys
def flat_name(name: str) -> str:
    """An image name as it stands in a pair key: hloc flattens ``/`` to ``-``."""
    return name.replace("/", "-")


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: both names with ``/`` flattened to ``-``, joined by ``separator``."""
    return separator.join((flat_name(name0), flat_name(name1)))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's old (flat) pair key, read but never written."""
    return names_to_pair(name0, name1, separator="_")


def stored_pair_names(hfile: h5py.File, key: str) -> tuple[str, str] | None:
    """The (name0, name1) recorded in the group of ``key`` by :func:`write_matches`, or None
    (files written by hloc or by older versions do not record them)."""
    raw = hfile[key].attrs.get(_NAMES_ATTR)
    if raw is None:
        return None
    if isinstance(raw, bytes):
        raw = raw.decode()
    names = json.loads(raw)
    return str(names[0]), str(names[1])


def _has_pair_group(hfile: h5py.File, key: str) -> bool:
    # A pair exists when its group holds matches0 (a bare parent group of a nested key does not count
    # as a pair; raw casp_hloc groups never live in a matches file).
    try:
        obj = hfile.get(key)
    except (KeyError, ValueError):
        return False
    return isinstance(obj, h5py.Group) and MATCHES0 in obj


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of pair (name0, name1) and whether it is stored reversed, searching like hloc.

    Order: new key (0, 1), new key (1, 0), old key (0, 1), old key (1, 0).
    Raises ValueError naming the pair and the file when absent.
    """
    candidates = (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    )
    for key, reverse in candidates:
        if _has_pair_group(hfile, key):
            stored = stored_pair_names(hfile, key)
            expected = (name1, name0) if reverse else (name0, name1)
            if stored is not None and stored != expected:
                raise PairKeyCollision(
                    f"Pair {(name0, name1)} and the pair {stored} stored in "
                    f"{_file_name(hfile)} share the matches key {key!r} (hloc flattens '/' to "
                    "'-' in pair keys): rename one of the images")
            return key, reverse
    raise ValueError(
        f"Could not find pair {(name0, name1)} in {_file_name(hfile)} under any of the keys "
        f"{[k for k, _ in candidates]}. Maybe you matched with a different list of pairs?"
    )


def check_pair_keys(pairs: Sequence[tuple[str, str]], source) -> None:
    """Refuse two pairs that share a matches key (hloc's pair keys flatten ``/`` to ``-``, so
    ``a.jpg sub/x.jpg`` and ``a.jpg sub-x.jpg`` would overwrite each other), naming both."""
    owner: dict[str, tuple[str, str]] = {}
    for a, b in pairs:
        keys = {names_to_pair(a, b), names_to_pair(b, a)}
        if len(keys) == 1:
            raise ValueError(f"{source}: the names of pair '{a} {b}' flatten to the same key "
                             f"{next(iter(keys))!r} in both orders (hloc flattens '/' to '-' in "
                             "pair keys), so its orientation would be lost: rename one image")
        for key in keys:
            other = owner.get(key)
            if other is not None and other != (a, b):
                raise ValueError(
                    f"{source}: pairs '{other[0]} {other[1]}' and '{a} {b}' map to the same "
                    f"matches key {key!r} (hloc flattens '/' to '-' in pair keys); rename one "
                    "of the images")
            owner[key] = (a, b)


def has_groups(path) -> bool:
    """Whether the file holds anything at all (a group or a dataset at its root)."""
    with open_h5(path) as hfile:
        return len(hfile.keys()) > 0


def list_h5_names(path) -> list[str]:
    """Sorted names of the parents of every dataset (image names or pair keys), as hloc."""
    names: set[str] = set()

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            names.add(name.rsplit("/", 1)[0] if "/" in name else "")

    with open_h5(path) as hfile:
        hfile.visititems(visit)
    names.discard("")
    return sorted(names)


# ------------------------------------------------------------------------------------ features
def _replace_group(hfile: h5py.File, name: str) -> h5py.Group:
    if name in hfile:
        del hfile[name]
    return hfile.create_group(name)


def write_features(path, name: str, keypoints: np.ndarray, scores: np.ndarray,
                   image_size: tuple[int, int], uncertainty: float | None = None,
                   image_digest: str | None = None) -> None:
    """Write (overwrite) the group of image ``name``.

    ``keypoints`` (K, 2) are x, y in original-image pixels with pixel centres at integers (hloc);
    stored float32. ``scores`` (K,) float32. ``image_size`` = (width, height). ``image_digest``
    (the image file's SHA-1, hex) is stored as the group attribute ``image_sha1`` (hloc's readers
    ignore it).
    """
    keypoints = np.asarray(keypoints)
    scores = np.asarray(scores)
    if keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise ValueError(f"keypoints of {name!r} must be (K, 2), got {keypoints.shape=}")
    if scores.shape != (len(keypoints),):
        raise ValueError(f"scores of {name!r} must be ({len(keypoints)},), got {scores.shape=}")
    if not np.all(np.isfinite(keypoints)):
        raise ValueError(f"keypoints of {name!r} contain NaN or inf")
    size = np.asarray(image_size, dtype=np.int64).reshape(-1)
    if size.shape != (2,) or np.any(size <= 0):
        raise ValueError(f"image_size of {name!r} must be (width, height) > 0, got {image_size}")
    with open_h5(path, "a") as hfile:
        group = _replace_group(hfile, name)
        dset = group.create_dataset(KEYPOINTS, data=keypoints.astype(np.float32, copy=False))
        if uncertainty is not None:
            dset.attrs["uncertainty"] = float(uncertainty)
        group.create_dataset(SCORES, data=scores.astype(np.float32, copy=False))
        group.create_dataset(IMAGE_SIZE, data=size)
        if image_digest is not None:
            group.attrs[IMAGE_DIGEST] = str(image_digest)


def read_image_digest(path, name: str) -> str | None:
    """The image file's SHA-1 stored with the keypoints of ``name`` (None when not recorded)."""
    with open_h5(path) as hfile:
        group = hfile.get(name)
        if not isinstance(group, h5py.Group):
            return None
        value = group.attrs.get(IMAGE_DIGEST)
    return None if value is None else str(value)


def has_keypoints(path, name: str) -> bool:
    """Whether ``path`` (a path or an open file) holds a group ``name`` with keypoints."""
    with open_h5(path) as hfile:
        obj = hfile.get(name)
        return isinstance(obj, h5py.Group) and KEYPOINTS in obj


def num_keypoints(path, name: str) -> int | None:
    """Number of keypoints of ``name`` in ``path`` (None when it has none), without reading them."""
    with open_h5(path) as hfile:
        obj = hfile.get(name)
        if not isinstance(obj, h5py.Group) or KEYPOINTS not in obj:
            return None
        _check_keypoints_shape(obj[KEYPOINTS], hfile, name)
        return int(obj[KEYPOINTS].shape[0])


def _check_keypoints_shape(dataset: h5py.Dataset, hfile, name: str) -> None:
    """hloc stores keypoints as (K, 2) x, y rows; anything else (e.g. (2, K) of another tool)
    is refused, never reshaped into other points."""
    shape, dtype = dataset.shape, dataset.dtype
    if len(shape) != 2 or shape[1] != 2 or dtype.kind not in "fiu":
        raise ValueError(f"{_file_name(hfile)}: keypoints of image {name!r} have shape "
                         f"{tuple(shape)} and dtype {dtype}; hloc's layout is (K, 2) numbers "
                         "(x, y per row)")


def read_keypoints(path, name: str) -> np.ndarray:
    """(K, 2) float32 keypoints of ``name`` (hloc convention; float16 files are upcast)."""
    with open_h5(path) as hfile:
        obj = hfile.get(name)
        if not isinstance(obj, h5py.Group) or KEYPOINTS not in obj:
            raise KeyError(f"No keypoints for image {name!r} in {_file_name(hfile)}")
        _check_keypoints_shape(obj[KEYPOINTS], hfile, name)
        kpts = obj[KEYPOINTS][()]
    return kpts.astype(np.float32, copy=False)


def read_scores(path, name: str) -> np.ndarray | None:
    """(K,) float32 keypoint scores (``scores`` or hloc match_dense's ``score``), None if absent."""
    with open_h5(path) as hfile:
        group = hfile[name]
        for key in (SCORES, "score"):
            if key in group:
                return group[key][()].astype(np.float32, copy=False)
    return None


def read_image_size(path, name: str) -> tuple[int, int] | None:
    """(width, height) stored for ``name``, or None when the file has no ``image_size``."""
    with open_h5(path) as hfile:
        group = hfile.get(name)
        if not isinstance(group, h5py.Group) or IMAGE_SIZE not in group:
            return None
        w, h = (int(v) for v in np.asarray(group[IMAGE_SIZE][()]).reshape(-1)[:2])
    return w, h


def find_features(paths: Iterable, names: set[str]) -> dict[str, tuple]:
    """(keypoints, scores, image_size) of the images of ``names`` found in the features files
    ``paths`` (the first file that has an image wins)."""
    found: dict[str, tuple] = {}
    for path in paths:
        with open_h5(path) as hfile:
            for name in sorted(names - set(found)):
                if has_keypoints(hfile, name):
                    found[name] = (read_keypoints(hfile, name), read_scores(hfile, name),
                                   read_image_size(hfile, name))
    return found


# ------------------------------------------------------------------------------------ matches
def write_matches(path, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray,
                  num_keypoints1: int | None = None) -> None:
    """Write (overwrite) pair (name0, name1) under the new-format key, recording both names in
    the group's ``names`` attribute (readers check it to detect key collisions; hloc ignores it).

    ``matches0`` (K0,) must cover every keypoint of ``name0`` (-1 = unmatched); stored int32.
    ``scores0`` (K0,) stored float32. ``num_keypoints1`` (optional) validates the indices.
    """
    matches0 = np.asarray(matches0)
    scores0 = np.asarray(scores0)
    pair = (name0, name1)
    if matches0.ndim != 1 or scores0.shape != matches0.shape:
        raise ValueError(f"matches0/scores0 of {pair} must be (K0,), got {matches0.shape=} "
                         f"{scores0.shape=}")
    if not np.issubdtype(matches0.dtype, np.integer):
        raise TypeError(f"matches0 of {pair} must be integers, got {matches0.dtype}")
    if matches0.size and (matches0.min() < -1 or (
            num_keypoints1 is not None and matches0.max() >= num_keypoints1)):
        raise ValueError(f"matches0 of {pair} holds indices outside [-1, {num_keypoints1})")
    valid = matches0[matches0 > -1]
    if len(np.unique(valid)) != len(valid):
        raise ValueError(f"matches0 of {pair} is not one-to-one")
    key = names_to_pair(name0, name1)
    # Semi-dense matches0 are mostly -1: gzip (a filter every HDF5 build reads) + shuffle make
    # them ~8x smaller at ~0.6 ms per pair.
    filters = {"compression": "gzip", "compression_opts": 1, "shuffle": True} \
        if matches0.size >= _COMPRESS_MIN else {}
    with open_h5(path, "a") as hfile:
        group = _replace_group(hfile, key)
        group.create_dataset(MATCHES0, data=matches0.astype(np.int32, copy=False), **filters)
        group.create_dataset(MATCHING_SCORES0, data=scores0.astype(np.float32, copy=False),
                             **filters)
        group.attrs[_NAMES_ATTR] = json.dumps([name0, name1])


def pad_matches(path, key: str, num_keypoints0: int) -> bool:
    """Extend ``matches0`` / ``matching_scores0`` of pair group ``key`` with -1 / 0 to
    ``num_keypoints0`` entries (the first image gained keypoints); True when it changed."""
    with open_h5(path, "a") as hfile:
        group = hfile[key]
        matches0 = group[MATCHES0][()]
        if len(matches0) >= num_keypoints0:
            return False
        scores0 = (group[MATCHING_SCORES0][()] if MATCHING_SCORES0 in group
                   else np.zeros(len(matches0), np.float32))
        extra = num_keypoints0 - len(matches0)
        matches0 = np.concatenate([matches0.astype(np.int32), np.full(extra, -1, np.int32)])
        scores0 = np.concatenate([scores0.astype(np.float32), np.zeros(extra, np.float32)])
        attrs = dict(group.attrs)
        filters = {"compression": "gzip", "compression_opts": 1, "shuffle": True} \
            if matches0.size >= _COMPRESS_MIN else {}
        group = _replace_group(hfile, key)
        group.create_dataset(MATCHES0, data=matches0, **filters)
        group.create_dataset(MATCHING_SCORES0, data=scores0, **filters)
        for k, v in attrs.items():
            group.attrs[k] = v
    return True


def pad_pairs_of(path, num_keypoints0: Mapping[str, int]) -> None:
    """:func:`pad_matches` every stored pair whose first image is a name of ``num_keypoints0``
    (its new keypoint count): their ``matches0`` stay full length when that image gained
    keypoints."""
    flat = {flat_name(name): name for name in num_keypoints0}
    with open_h5(path, "a") as hfile:
        for top, name in flat.items():
            if not isinstance(hfile.get(top), h5py.Group):
                continue
            for sub in list(hfile[top].keys()):
                key = f"{top}/{sub}"
                if MATCHES0 in hfile[key]:
                    pad_matches(hfile, key, num_keypoints0[name])


def read_matches0(path, key: str) -> np.ndarray:
    """The stored ``matches0`` of pair group ``key`` (as :func:`find_pair` names it)."""
    with open_h5(path) as hfile:
        return hfile[key][MATCHES0][()]


def get_matches(path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) int64 [index in name0, index in name1] and (M,) float32 scores, either stored order."""
    with open_h5(path) as hfile:
        key, reverse = find_pair(hfile, name0, name1)
        group = hfile[key]
        matches0 = group[MATCHES0][()]
        scores0 = group[MATCHING_SCORES0][()] if MATCHING_SCORES0 in group else None
    idx = np.flatnonzero(matches0 != -1)
    matches = np.stack([idx, matches0[idx]], -1).astype(np.int64)
    scores = (np.ones(len(idx), np.float32) if scores0 is None
              else scores0[idx].astype(np.float32))
    if reverse:
        matches = np.ascontiguousarray(matches[:, ::-1])
    return matches, scores


def has_pair(path, name0: str, name1: str) -> bool:
    """True when the pair is stored in either order / key format (raises
    :class:`PairKeyCollision` when its key holds another pair)."""
    with open_h5(path) as hfile:
        try:
            find_pair(hfile, name0, name1)
        except PairKeyCollision:
            raise
        except ValueError:
            return False
    return True


def stored_pairs(path, pairs: Sequence[tuple[str, str]]) -> set[int]:
    """Indices of the ``pairs`` stored in ``path`` (:func:`has_pair`: either order or key
    format; raises :class:`PairKeyCollision` when a key holds another pair than the one asked)."""
    with open_h5(path) as hfile:
        return {i for i, (a, b) in enumerate(pairs) if has_pair(hfile, a, b)}


def list_pairs(path) -> list[tuple[str, str]] | None:
    """``(name0, name1)`` of every pair stored in ``path``, from the names each pair group records
    (:func:`write_matches`); None when a pair does not record them (hloc's files, whose flattened
    keys cannot be split back into names)."""
    pairs: list[tuple[str, str]] = []
    unknown = []

    def visit(key, obj):
        if isinstance(obj, h5py.Group) and MATCHES0 in obj:
            pair = stored_pair_names(hfile, key)
            if pair is None:
                unknown.append(key)
            else:
                pairs.append(pair)

    with open_h5(path) as hfile:
        hfile.visititems(visit)
    return None if unknown else sorted(pairs)


# ------------------------------------------------------------------------------------ provenance
def write_provenance(path, info: Mapping) -> None:
    """Record how a file was made (conf, weights fingerprint, ...) as JSON in a root attribute."""
    with open_h5(path, "a") as hfile:
        hfile.attrs[_PROVENANCE_ATTR] = json.dumps(dict(info), sort_keys=True, default=str)


def read_provenance(path) -> dict | None:
    """The dict stored by :func:`write_provenance`, or None (e.g. a file written by hloc)."""
    with open_h5(path) as hfile:
        raw = hfile.attrs.get(_PROVENANCE_ATTR)
    if raw is None:
        return None
    if isinstance(raw, bytes):
        raw = raw.decode()
    return json.loads(raw)


# ------------------------------------------------------------------------- global descriptors
GLOBAL_DESCRIPTOR = "global_descriptor"  # hloc's retrieval files: one (D,) dataset per image


def write_global_descriptor(path, name: str, descriptor: np.ndarray) -> None:
    """Write (overwrite) the ``global_descriptor`` (D,) float32 of image ``name``."""
    d = np.asarray(descriptor, np.float32)
    if d.ndim != 1 or not np.all(np.isfinite(d)):
        raise ValueError(f"global descriptor of {name!r} must be a finite (D,) vector, got {d.shape}")
    with open_h5(path, "a") as hfile:
        _replace_group(hfile, name).create_dataset(GLOBAL_DESCRIPTOR, data=d)


def read_global_descriptors(path, names: list[str] | None = None) -> tuple[list[str], np.ndarray]:
    """(names, (N, D) float32) of the images with a ``global_descriptor`` (all of them, sorted,
    or ``names`` in that order; a missing one raises naming the file)."""
    with open_h5(path) as hfile:
        if names is None:
            names = [n for n in list_h5_names(hfile)
                     if isinstance(hfile.get(f"{n}/{GLOBAL_DESCRIPTOR}"), h5py.Dataset)]
        rows = []
        for n in names:
            d = hfile.get(f"{n}/{GLOBAL_DESCRIPTOR}")
            if not isinstance(d, h5py.Dataset):
                raise KeyError(f"{_file_name(hfile)} has no global_descriptor for image {n!r}")
            rows.append(np.asarray(d[()], np.float32).reshape(-1))
    if len({len(r) for r in rows}) > 1:
        raise ValueError(f"{_file_name(hfile)}: global descriptors of different lengths")
    return list(names), (np.stack(rows) if rows else np.zeros((0, 0), np.float32))
