"""pairs_from_retrieval: hloc's top-k retrieval pairs from global descriptors, exact cases."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import pairs_from_retrieval
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_retrieval


def _write(path, vectors: dict[str, list[float]]):
    for name, v in vectors.items():
        v = np.asarray(v, np.float32)
        h5.write_global_descriptor(path, name, v / np.linalg.norm(v))
    return path


@pytest.fixture
def descriptors(tmp_path):
    # on a circle: angle in degrees -> (cos, sin); similarity = cos(angle difference)
    angles = {"db/a.jpg": 0, "db/b.jpg": 10, "db/c.jpg": 40, "db/d.jpg": 170,
              "query/q1.jpg": 3, "query/q2.jpg": 100}
    return _write(tmp_path / "g.h5", {n: [np.cos(np.radians(a)), np.sin(np.radians(a))]
                                      for n, a in angles.items()})


def test_top_k_best_first_queries_by_prefix(descriptors, tmp_path):
    out = pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 2, query_prefix="query/",
                                    db_prefix="db/")
    assert parse_retrieval(out) == {"query/q1.jpg": ["db/a.jpg", "db/b.jpg"],
                                    "query/q2.jpg": ["db/c.jpg", "db/d.jpg"]}


def test_min_score_drops_dissimilar_images_and_self_pairs_never_appear(descriptors, tmp_path):
    # q2 at 100 deg: c 60 deg away (cos 0.50), d 70 (0.34), b 90 (0.0), a 100 (< 0)
    out = pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 10,
                                    query_list=["query/q2.jpg"], db_prefix="db/", min_score=0.3)
    assert parse_retrieval(out) == {"query/q2.jpg": ["db/c.jpg", "db/d.jpg"]}
    # every image against every other: no image retrieves itself
    out = pairs_from_retrieval.main(descriptors, tmp_path / "all.txt", 3)
    got = parse_retrieval(out)
    assert set(got) == set(h5.read_global_descriptors(descriptors)[0])
    assert all(q not in dbs and len(dbs) <= 3 for q, dbs in got.items())
    assert got["db/a.jpg"][0] == "query/q1.jpg"  # 3 deg away, the nearest


def test_database_from_a_list_another_file_or_a_model(descriptors, tmp_path):
    (tmp_path / "db.txt").write_text("db/c.jpg\ndb/d.jpg\n")
    out = pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 1, query_prefix="query/",
                                    db_list=tmp_path / "db.txt")
    assert parse_retrieval(out) == {"query/q1.jpg": ["db/c.jpg"], "query/q2.jpg": ["db/c.jpg"]}
    other = _write(tmp_path / "db.h5", {"x.jpg": [1, 0], "y.jpg": [0, 1]})
    out = pairs_from_retrieval.main(descriptors, tmp_path / "p2.txt", 1, query_prefix="query/",
                                    db_descriptors=other)
    assert parse_retrieval(out) == {"query/q1.jpg": ["x.jpg"], "query/q2.jpg": ["y.jpg"]}


def test_bad_inputs_say_what_is_wrong(descriptors, tmp_path):
    with pytest.raises(ValueError, match="no global descriptor.*nope.jpg"):
        pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 2, query_list=["nope.jpg"])
    with pytest.raises(ValueError, match="starts with"):
        pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 2, query_prefix="night/")
    with pytest.raises(ValueError, match="num_matched"):
        pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 0)
    other = _write(tmp_path / "db3.h5", {"x.jpg": [1, 0, 0]})
    with pytest.raises(ValueError, match="lengths differ"):
        pairs_from_retrieval.main(descriptors, tmp_path / "p.txt", 1, db_descriptors=other)
    assert not (tmp_path / "p.txt").exists()


def test_cli_matches_main(descriptors, tmp_path):
    r = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_retrieval", "--descriptors",
                        str(descriptors), "--output", str(tmp_path / "c.txt"), "--num_matched", "1",
                        "--query_prefix", "query/", "--db_prefix", "db/"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert parse_retrieval(tmp_path / "c.txt") == {"query/q1.jpg": ["db/a.jpg"],
                                                   "query/q2.jpg": ["db/c.jpg"]}
    r = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_retrieval", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--num_matched" in r.stdout and "--db_model" in r.stdout
