"""pairs_from_covisibility: ranking by shared 3D points on a hand-written model, ties, lonely
images, the CLI."""
import logging
import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import pairs_from_covisibility
from casp_hloc.datasets.common import write_colmap_binary
from casp_hloc.utils.parsers import parse_pairs

NAMES = ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"]
# points shared by each group of images (e.jpg sees only its own point)
SHARED = {("a.jpg", "b.jpg"): 5, ("a.jpg", "c.jpg"): 3, ("b.jpg", "c.jpg"): 2,
          ("a.jpg", "d.jpg"): 1, ("c.jpg", "d.jpg"): 1, ("e.jpg",): 1}


@pytest.fixture
def model(tmp_path):
    ids = {n: i + 1 for i, n in enumerate(NAMES)}
    xys = {n: [] for n in NAMES}
    pids = {n: [] for n in NAMES}
    points = []
    for group, count in SHARED.items():
        for _ in range(count):
            pid = len(points) + 1
            track = []
            for n in group:
                track.append((ids[n], len(xys[n])))
                xys[n].append((10.0 * len(xys[n]), 5.0))
                pids[n].append(pid)
            points.append({"point3D_id": pid, "xyz": np.array([0.0, 0.0, 5.0 + pid]),
                           "rgb": np.zeros(3, np.uint8), "error": 0.5, "track": track})
    images = [{"image_id": ids[n], "name": n, "camera_id": 1, "R": np.eye(3),
               "t": np.array([float(i), 0.0, 0.0]), "xys": np.array(xys[n], np.float64),
               "point3D_ids": np.array(pids[n], np.int64)} for i, n in enumerate(NAMES)]
    cameras = {1: {"model": "SIMPLE_PINHOLE", "width": 64, "height": 48,
                   "params": [50.0, 32.0, 24.0]}}
    return write_colmap_binary(tmp_path / "model", cameras, images, points)


def test_top_covisible_images_first(model, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="casp_hloc"):
        out = pairs_from_covisibility.main(model, tmp_path / "pairs.txt", num_matched=2)
    assert [tuple(line.split()) for line in out.read_text().splitlines()] == [
        ("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"),   # 5 and 3 shared points
        ("b.jpg", "a.jpg"), ("b.jpg", "c.jpg"),   # 5, 2
        ("c.jpg", "a.jpg"), ("c.jpg", "b.jpg"),   # 3, 2
        ("d.jpg", "a.jpg"), ("d.jpg", "c.jpg"),   # 1 and 1: the tie is broken by name
    ]
    assert any("1 image(s) share no 3D point" in r.getMessage() for r in caplog.records)
    everything = pairs_from_covisibility.main(model, tmp_path / "all.txt", num_matched=10)
    lines = everything.read_text().splitlines()
    assert len(lines) == 2 * 5  # each of the 5 covisible pairs once from each side
    assert len(parse_pairs(everything)) == 5  # the reader keeps one per unordered pair


def test_cli(model, tmp_path):
    out = tmp_path / "p.txt"
    r = subprocess.run([sys.executable, "-m", "casp_hloc.pairs_from_covisibility", "--model",
                        str(model), "--output", str(out), "--num_matched", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert out.read_text().splitlines() == ["a.jpg b.jpg", "b.jpg a.jpg", "c.jpg a.jpg",
                                            "d.jpg a.jpg"]
    with pytest.raises(ValueError):
        pairs_from_covisibility.main(model, tmp_path / "x.txt", num_matched=0)
