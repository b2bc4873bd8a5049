"""Top-k retrieval pairs from global descriptors (an hloc global-features h5) -> a pairs file.

    python -m casp_hloc.pairs_from_retrieval --descriptors global-feats.h5 --output pairs.txt \\
        --num_matched 20 [--query_prefix query/ --db_prefix db/ | --db_model sfm/]

hloc's step of the same name, same keywords and meaning: every query image gets its
``num_matched`` most similar database images (dot product of the ``global_descriptor``s, best
first, the image itself never, similarities below ``min_score`` dropped, so a query may get fewer).
Queries: ``query_list`` (a file or a list of names), else names starting with ``query_prefix``,
else every image. Database: ``db_list`` / ``db_prefix`` / the images of the COLMAP model
``db_model``, else every image; ``db_descriptors`` reads the database from another file. Works
with hloc's NetVLAD / OpenIBL files and with ours (:mod:`casp_hloc.extract_global`).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from .utils import h5
from .utils.cli import print_main, run as run_cli_main
from .utils.parsers import parse_image_list, write_pairs

logger = logging.getLogger("casp_hloc")


def _select(names: list[str], listed, prefix, what: str) -> list[str]:
    if listed is not None:
        wanted = (parse_image_list(listed, with_intrinsics=False)
                  if isinstance(listed, (str, Path)) else [str(n) for n in listed])
        have = set(names)
        missing = [n for n in wanted if n not in have]
        if missing:
            raise ValueError(f"{len(missing)} {what} image(s) have no global descriptor, e.g. "
                             f"{missing[0]!r}")
        return list(wanted)
    if prefix is not None:
        prefixes = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        picked = [n for n in names if n.startswith(prefixes)]
        if not picked:
            raise ValueError(f"No {what} image name starts with {prefix!r}")
        return picked
    return list(names)


def _model_names(db_model: Path) -> list[str]:
    from . import colmap

    return sorted(im.name for im in colmap.read_model(db_model, with_points2D=False).images.values())


def top_k(sim: np.ndarray, k: int, invalid: np.ndarray, min_score: float) -> list[list[int]]:
    """Per row, the indices of the ``k`` largest entries (best first) that are not ``invalid``
    and not below ``min_score``."""
    sim = np.where(invalid, -np.inf, sim)
    k = min(k, sim.shape[1])
    idx = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    return [[int(j) for j in row if sim[i, j] >= min_score] for i, row in enumerate(idx)]


def main(descriptors: Path, output: Path, num_matched: int,
         query_prefix: str | Sequence[str] | None = None,
         query_list: Path | Sequence[str] | None = None,
         db_prefix: str | Sequence[str] | None = None,
         db_list: Path | Sequence[str] | None = None, db_model: Path | None = None,
         db_descriptors: Path | None = None, min_score: float = 0.0) -> Path:
    """Write the retrieval pairs (query first, best match first); returns ``output``."""
    if int(num_matched) < 1:
        raise ValueError(f"num_matched must be >= 1, got {num_matched}")
    names, desc = h5.read_global_descriptors(descriptors)
    if not names:
        raise ValueError(f"{descriptors} holds no global_descriptor")
    db_names, db_desc = (names, desc) if db_descriptors is None else \
        h5.read_global_descriptors(db_descriptors)
    queries = _select(names, query_list, query_prefix, "query")
    if db_model is not None:
        db_list = [n for n in _model_names(Path(db_model)) if n in set(db_names)]
    database = _select(db_names, db_list, db_prefix, "database")
    if desc.shape[1] != db_desc.shape[1]:
        raise ValueError(f"descriptor lengths differ: {descriptors} {desc.shape[1]}, "
                         f"{db_descriptors} {db_desc.shape[1]}")
    q_row = {n: i for i, n in enumerate(names)}
    d_row = {n: i for i, n in enumerate(db_names)}
    q = desc[[q_row[n] for n in queries]]
    d = db_desc[[d_row[n] for n in database]]
    sim = q.astype(np.float64) @ d.astype(np.float64).T
    invalid = np.array(queries)[:, None] == np.array(database)[None, :]
    picks = top_k(sim, int(num_matched), invalid, min_score)
    pairs = [(qn, database[j]) for qn, row in zip(queries, picks) for j in row]
    logger.info("Retrieval: %d queries x %d database images -> %d pairs (top %d).",
                len(queries), len(database), len(pairs), num_matched)
    return write_pairs(Path(output), pairs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m casp_hloc.pairs_from_retrieval",
                                description=__doc__.split("\n")[0])
    p.add_argument("--descriptors", type=Path, required=True, help="global-features h5")
    p.add_argument("--output", type=Path, required=True, help="pairs file to write")
    p.add_argument("--num_matched", type=int, required=True, help="database images per query")
    p.add_argument("--query_prefix", nargs="+", default=None, help="query names start with this")
    p.add_argument("--query_list", type=Path, default=None, help="file of query names")
    p.add_argument("--db_prefix", nargs="+", default=None, help="database names start with this")
    p.add_argument("--db_list", type=Path, default=None, help="file of database names")
    p.add_argument("--db_model", type=Path, default=None, help="database = images of this model")
    p.add_argument("--db_descriptors", type=Path, default=None, help="database descriptors file")
    p.add_argument("--min_score", type=float, default=0.0, help="drop less similar pairs")
    return p


def cli(argv=None) -> Path:
    return print_main(build_parser, main, argv)


if __name__ == "__main__":
    run_cli_main(cli)
