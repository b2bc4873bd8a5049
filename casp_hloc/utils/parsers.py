"""Readers (and the pairs writer) for hloc's text formats: pairs files, retrieval lists, image
lists with intrinsics.

Image names are POSIX paths relative to the image root; no coordinates are read here (camera
parameters are passed through in COLMAP's own order and convention).
"""
from __future__ import annotations

import logging
import posixpath
from collections import OrderedDict
from pathlib import Path

import numpy as np

from . import io

logger = logging.getLogger("casp_hloc")


def _read_lines(path) -> list[str]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"File does not exist: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"Expected a text file, got a directory: {path}")
    io.check_regular(path, "text file")
    try:
        # utf-8-sig: a byte-order mark at the start (some editors write one) is not a name
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is not a UTF-8 text file: {err}") from err


def _pair_lines(path):
    """Yield (line_number, name0, name1) of a pairs file; blank and '#' lines are skipped."""
    for lineno, line in enumerate(_read_lines(path), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        tokens = text.split()
        if len(tokens) != 2:
            raise ValueError(
                f"{path}:{lineno}: expected 'name0 name1' (2 names separated by whitespace), got "
                f"{len(tokens)} fields: {text!r} (image names may not contain spaces)"
            )
        yield lineno, image_name(tokens[0], path, lineno), image_name(tokens[1], path, lineno)


def image_name(name: str, path=None, lineno: int | None = None) -> str:
    """The one spelling of an image name: a POSIX path relative to the image root, normalised
    (``./a.jpg`` and ``a//b.jpg`` are ``a.jpg`` and ``a/b.jpg``), so that every spelling of one
    image forms the same h5 key. Absolute names and names that leave the root (``..``) are
    refused, naming ``path:lineno`` when given."""
    norm = posixpath.normpath(name)
    if norm.startswith("/") or norm == ".." or norm.startswith("../") or norm == ".":
        where = f"{path}:{lineno}: " if path is not None else ""
        raise ValueError(f"{where}image name {name!r} is not a path inside the image folder "
                         "(absolute, or leaves it with '..')")
    return norm


def parse_pairs(path, allow_empty: bool = False) -> list[tuple[str, str]]:
    """Pairs of a pairs file in file order, one orientation per unordered pair.

    Duplicates (``a b`` twice, or ``b a`` after ``a b``) and self pairs (``a a``) are dropped with a
    warning; the first occurrence wins (so the query-first order of the file is kept). An empty
    file raises ValueError unless ``allow_empty``. Malformed lines raise naming file and line.
    """
    pairs: list[tuple[str, str]] = []
    seen: set[tuple[str, str]] = set()
    n_dup = n_self = 0
    first_dup = first_self = None
    for lineno, name0, name1 in _pair_lines(path):
        if name0 == name1:
            n_self += 1
            first_self = first_self or f"line {lineno}: {name0} {name1}"
            continue
        key = (name0, name1) if name0 < name1 else (name1, name0)
        if key in seen:
            n_dup += 1
            first_dup = first_dup or f"line {lineno}: {name0} {name1}"
            continue
        seen.add(key)
        pairs.append((name0, name1))
    if n_dup:
        logger.warning("%s: dropped %d duplicate pair(s) (same or reversed order), first at %s",
                       path, n_dup, first_dup)
    if n_self:
        logger.warning("%s: dropped %d self pair(s), first at %s", path, n_self, first_self)
    if not pairs and not allow_empty:
        raise ValueError(f"Pairs file {path} contains no pairs")
    return pairs


def parse_retrieval(path) -> dict[str, list[str]]:
    """Ordered ``query -> [db, ...]`` (file order kept; repeated lines dropped)."""
    retrieval: dict[str, list[str]] = OrderedDict()
    seen: set[tuple[str, str]] = set()
    for _, query, db in _pair_lines(path):
        if (query, db) in seen:
            continue
        seen.add((query, db))
        retrieval.setdefault(query, []).append(db)
    return dict(retrieval)


def parse_image_list(path, with_intrinsics: bool = True, allow_empty: bool = False):
    """Image list, one image per line (``#`` and blank lines skipped).

    ``with_intrinsics=True``: lines ``name MODEL WIDTH HEIGHT p1 p2 ...`` -> list of
    ``(name, {"model": str, "width": int, "height": int, "params": float64 array})``; the
    parameters are COLMAP's, in COLMAP's order and pixel convention. Otherwise a list of names
    (the first field of each line). At least one image is required unless ``allow_empty``.
    """
    images = []
    for lineno, line in enumerate(_read_lines(path), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        tokens = text.split()
        tokens[0] = image_name(tokens[0], path, lineno)
        if not with_intrinsics:
            images.append(tokens[0])
            continue
        if len(tokens) < 5:
            raise ValueError(f"{path}:{lineno}: expected 'name MODEL WIDTH HEIGHT params...', got "
                             f"{text!r}")
        name, model = tokens[0], tokens[1]
        try:
            width, height = int(tokens[2]), int(tokens[3])
            params = np.array([float(t) for t in tokens[4:]], dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"{path}:{lineno}: non-numeric camera field in {text!r}") from err
        if width <= 0 or height <= 0:
            raise ValueError(f"{path}:{lineno}: image size must be positive, got {width}x{height}")
        images.append((name, {"model": model, "width": width, "height": height,
                              "params": params}))
    if not images and not allow_empty:
        raise ValueError(f"Image list {path} contains no images")
    return images


def parse_image_lists(pattern, with_intrinsics: bool = True):
    """One image list, or the concatenation of every list matching a glob ``pattern`` in
    sorted order (hloc's ``queries/*_time_queries_with_intrinsics.txt`` = day + night)."""
    pattern = Path(pattern)
    if pattern.is_file():
        return parse_image_list(pattern, with_intrinsics=with_intrinsics)
    files = sorted(f for f in pattern.parent.glob(pattern.name) if f.is_file())
    if not files:
        raise FileNotFoundError(f"No image list matches {pattern}")
    images, seen = [], {}
    for f in files:
        for item in parse_image_list(f, with_intrinsics=with_intrinsics):
            name = item[0] if with_intrinsics else item
            if name in seen:
                raise ValueError(f"Image {name} is listed in both {seen[name]} and {f}")
            seen[name] = f
            images.append(item)
    return images


def shown(name: str) -> str:
    """An image name as error messages print it: as is, or escaped (``ascii``) when it holds
    characters that would not show (a byte-order mark, a zero-width space, control codes)."""
    return name if name.isprintable() else ascii(name)


def check_pair_names(names) -> None:
    """Refuse image names that a pairs file cannot hold (hloc splits its lines on whitespace),
    before any work is done with them."""
    spaced = sorted({n for n in names if any(c.isspace() for c in n)})
    if spaced:
        raise ValueError(f"{len(spaced)} image name(s) contain whitespace, which pairs files "
                         "cannot hold (hloc splits their lines on whitespace): "
                         + ", ".join(repr(n) for n in spaced[:10]) + "; rename them")


def write_pairs(path: Path, pairs) -> Path:
    """Write a pairs file (``name0 name1`` per line) atomically and durably (:mod:`.io`);
    names with whitespace are refused (:func:`check_pair_names`)."""
    pairs = list(pairs)
    check_pair_names({n for p in pairs for n in p})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_text(path, "".join(f"{a} {b}\n" for a, b in pairs))
    return path
