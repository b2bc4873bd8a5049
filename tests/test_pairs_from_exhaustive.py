"""pairs_from_exhaustive: image sources (list, folder, features file), pair order, checks, CLI."""
import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import pairs_from_exhaustive
from casp_hloc.utils import h5
from casp_hloc.utils.parsers import parse_pairs


def test_pairs_from_exhaustive(tmp_path):
    img = tmp_path / "images"
    (img / "sub").mkdir(parents=True)
    for name in ["b.jpg", "a.png", "sub/c.JPG", "notes.txt"]:
        (img / name).write_bytes(b"x")
    out = pairs_from_exhaustive.main(tmp_path / "p.txt", image_dir=img)
    assert parse_pairs(out) == [("a.png", "b.jpg"), ("a.png", "sub/c.JPG"), ("b.jpg", "sub/c.JPG")]
    out = pairs_from_exhaustive.main(tmp_path / "q.txt", image_list=["q1", "a.png"], ref_dir=img)
    lines = out.read_text().split("\n")
    assert lines[:3] == ["q1 a.png", "q1 b.jpg", "q1 sub/c.JPG"] and lines[3:] == ["a.png b.jpg", "a.png sub/c.JPG", ""]
    with pytest.raises(ValueError, match="at most one"):
        pairs_from_exhaustive.main(tmp_path / "x.txt", image_list=["a"], image_dir=img)
    with pytest.raises(FileNotFoundError, match="missing"):
        pairs_from_exhaustive.main(tmp_path / "x.txt", image_dir=tmp_path / "missing")


def test_pairs_from_exhaustive_cli(tmp_path):
    lst = tmp_path / "list.txt"
    lst.write_text("x.jpg\ny.jpg\nz.jpg\n")
    out = tmp_path / "pairs.txt"
    run = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_exhaustive", "--image_list",
                          str(lst), "--output", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert out.read_text() == "x.jpg y.jpg\nx.jpg z.jpg\ny.jpg z.jpg\n"
    run = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_exhaustive", "--help"],
                         capture_output=True, text=True)
    assert run.returncode == 0 and "--image_dir" in run.stdout


def test_pairs_from_exhaustive_takes_the_images_of_a_features_file(tmp_path):
    feats = tmp_path / "feats.h5"
    for name in ["db/b.jpg", "db/a.jpg", "q.jpg"]:
        h5.write_features(feats, name, np.zeros((1, 2), np.float32), np.ones(1, np.float32),
                          (64, 48))
    out = pairs_from_exhaustive.main(tmp_path / "p.txt", features=feats)
    names = h5.list_h5_names(feats)
    assert parse_pairs(out) == [(names[i], names[j]) for i in range(3) for j in range(i + 1, 3)]
    assert sorted(names) == ["db/a.jpg", "db/b.jpg", "q.jpg"]
    # query x reference: a query that is also a reference is not paired with itself
    out = pairs_from_exhaustive.main(tmp_path / "q.txt", image_list=["q.jpg"], ref_features=feats)
    assert [b for _, b in parse_pairs(out)] == [n for n in names if n != "q.jpg"]


def test_pairs_from_exhaustive_refuses_bad_names(tmp_path):
    with pytest.raises(ValueError, match="duplicate"):
        pairs_from_exhaustive.main(tmp_path / "x.txt", image_list=["a.jpg", "b.jpg", "a.jpg"])
    with pytest.raises(ValueError, match="whitespace.*'my photo.jpg'"):
        pairs_from_exhaustive.main(tmp_path / "x.txt", image_list=["a.jpg", "my photo.jpg"])
    with pytest.raises(ValueError, match="Provide the images"):
        pairs_from_exhaustive.main(tmp_path / "x.txt")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="No images"):
        pairs_from_exhaustive.main(tmp_path / "x.txt", image_dir=empty)
    assert not (tmp_path / "x.txt").exists()
