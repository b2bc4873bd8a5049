"""Training-corpus builder: photos copied, packaged photos unpacked from .deb files, named,
grayscale and downscaled; resumable; clear errors."""
from __future__ import annotations

import shutil
import subprocess

import cv2
import numpy as np
import pytest

from casp_hloc.train import photos

pytestmark = pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")


def _make_deb(tmp_path, package: str, files: dict) -> None:
    root = tmp_path / "pkgroot" / package
    (root / "DEBIAN").mkdir(parents=True)
    (root / "DEBIAN" / "control").write_text(
        f"Package: {package}\nVersion: 1.0\nArchitecture: all\nMaintainer: t <t@example.org>\nDescription: test\n")
    for inner, image in files.items():
        f = root / inner.lstrip("/")
        f.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(f), image)
    (tmp_path / "debs").mkdir(exist_ok=True)
    subprocess.run(["dpkg-deb", "--root-owner-group", "-b", str(root), str(tmp_path / "debs" / f"{package}_1.0_all.deb")],
                   check=True, capture_output=True)


def test_builds_the_corpus_and_resumes(tmp_path):
    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (313, 471, 3), np.uint8)   # odd size, colour
    small = rng.integers(0, 255, (60, 80, 3), np.uint8)
    _make_deb(tmp_path, "pics", {"/usr/share/backgrounds/set/Big.png": big, "/usr/share/x/small.jpg": small})
    (tmp_path / "cc" / "images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "cc" / "images" / "a.jpg"), small)
    tsv = tmp_path / "list.tsv"
    tsv.write_text("# comment\npics\t1.0\t/usr/share/backgrounds/set/Big.png\t471\t313\t0\tCC0\n"
                   "pics\t1.0\t/usr/share/x/small.jpg\t80\t60\t0\tCC0\n")
    out = photos.main(tmp_path / "out", photos_cc=tmp_path / "cc", debian_list=tsv, deb_dir=tmp_path / "debs",
                      max_side=200)
    names = sorted(f.name for f in out.iterdir())
    assert names == ["a.jpg", "deb_share_backgrounds_set_Big_png.jpg", "deb_usr_share_x_small_jpg.jpg"]
    b = cv2.imread(str(out / "deb_share_backgrounds_set_Big_png.jpg"), cv2.IMREAD_UNCHANGED)
    assert b.ndim == 2 and b.shape == (133, 200)           # grayscale, long side 200
    s = cv2.imread(str(out / "deb_usr_share_x_small_jpg.jpg"), cv2.IMREAD_UNCHANGED)
    assert s.shape == (60, 80)                              # never upscaled
    ref = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(float)
    assert np.abs(s.astype(float) - ref).mean() < 12        # the same picture (JPEG round trip)
    # resumable: existing files are kept, nothing needs the packages again
    before = {f.name: f.stat().st_mtime_ns for f in out.iterdir()}
    shutil.rmtree(tmp_path / "debs")
    photos.main(out, photos_cc=tmp_path / "cc", debian_list=tsv, deb_dir=tmp_path / "debs")
    assert {f.name: f.stat().st_mtime_ns for f in out.iterdir()} == before


def test_clear_errors(tmp_path):
    tsv = tmp_path / "list.tsv"
    tsv.write_text("nopkg\t1.0\t/usr/share/a.jpg\t1\t1\t0\tCC0\n")
    with pytest.raises(FileNotFoundError, match="nopkg"):
        photos.main(tmp_path / "out", debian_list=tsv, deb_dir=tmp_path / "debs")
    _make_deb(tmp_path, "pics", {"/usr/share/b.png": np.zeros((8, 8, 3), np.uint8)})
    tsv.write_text("pics\t1.0\t/usr/share/a.jpg\t1\t1\t0\tCC0\n")
    with pytest.raises(FileNotFoundError, match="pics: /usr/share/a.jpg"):
        photos.main(tmp_path / "out", debian_list=tsv, deb_dir=tmp_path / "debs")
    tsv.write_text("pics only-two-columns\n")
    with pytest.raises(ValueError, match="list.tsv:1"):
        photos.main(tmp_path / "out", debian_list=tsv, deb_dir=tmp_path / "debs")
    with pytest.raises(FileNotFoundError, match="images/"):
        photos.main(tmp_path / "out", photos_cc=tmp_path / "nothing")
    assert not list((tmp_path / "out").glob("*.tmp*"))
