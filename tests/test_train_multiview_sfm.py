"""casp_hloc.train.multiview_sfm: a folder of rendered views becomes a multi-view training set
(a SIFT model whose tracks give TrackPairs their pairs), reused on a second call, refused with
a clear message for folders that cannot make one."""
from __future__ import annotations

import subprocess
import sys

import pytest

from casp_hloc.synthetic import make_scene, orbit_views, write_images
from casp_hloc.train import multiview_sfm
from casp_hloc.train.multiview import TrackPairs


@pytest.fixture(scope="module")
def views_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mv_sfm")
    views = orbit_views(5, width=320, height_px=240, arc_deg=40, seed=4, jitter=0.1)
    write_images(make_scene(seed=4), views, d / "images", supersample=1)
    return d / "images", views


def test_builds_a_set_that_trains_and_reuses_it(views_dir, tmp_path):
    images, views = views_dir
    sfm = multiview_sfm.main(images, tmp_path / "set")
    assert sfm == tmp_path / "set" / "sfm" and (tmp_path / "set" / "pairs.txt").exists()
    entry = multiview_sfm.set_entry(tmp_path / "set", images)
    ds = TrackPairs({"sets": [entry], "min_shared": 20, "long_side": (320, 320)}, size=(256, 256))
    assert len(ds.pairs) >= 4  # most of the 10 view pairs share 20 SIFT tracks
    item = ds[0]
    assert item["kind"] == "sparse" and len(item["pts0"]) == len(item["pts1"]) >= 16
    stamp = (sfm / "points3D.bin").stat().st_mtime_ns
    assert multiview_sfm.main(images, tmp_path / "set") == sfm  # reused, not rebuilt
    assert (sfm / "points3D.bin").stat().st_mtime_ns == stamp


def test_folders_that_cannot_make_a_set(views_dir, tmp_path):
    images, views = views_dir
    with pytest.raises(ValueError, match="not a folder"):
        multiview_sfm.main(tmp_path / "missing", tmp_path / "a")
    one = tmp_path / "one"
    one.mkdir()
    (one / views[0].name).write_bytes((images / views[0].name).read_bytes())
    with pytest.raises(ValueError, match="1 images"):
        multiview_sfm.main(one, tmp_path / "b")
    assert not (tmp_path / "b").exists()  # nothing half-made


def test_cli_help_and_error_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "casp_hloc.train.multiview_sfm", "--help"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "--outputs" in out.stdout and "--overwrite" in out.stdout
    out = subprocess.run([sys.executable, "-m", "casp_hloc.train.multiview_sfm", "--image_dir",
                          str(tmp_path / "nope"), "--outputs", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert out.returncode == 1 and out.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "nope" in out.stderr and "Traceback" not in out.stderr
