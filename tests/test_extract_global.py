"""extract_global: CasP-encoder global descriptors in hloc's global-features format."""
from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from casp_hloc import extract_global
from casp_hloc.utils import h5
from conftest import textured_image

CONF = {"weights": "random", "resize_max": 128}


@pytest.fixture
def images(tmp_path):
    d = tmp_path / "images"
    (d / "sub").mkdir(parents=True)
    a = textured_image(150, 200, seed=1)
    cv2.imwrite(str(d / "a.png"), a)
    cv2.imwrite(str(d / "sub" / "same_as_a.png"), a)
    cv2.imwrite(str(d / "c.png"), textured_image(130, 170, seed=2))  # odd size
    return d


def test_descriptors_are_unit_vectors_equal_for_equal_images(images, tmp_path):
    out = extract_global.main(CONF, images, tmp_path / "o")
    assert out == tmp_path / "o" / "global-feats-casp_gem.h5"
    names, desc = h5.read_global_descriptors(out)
    assert names == ["a.png", "c.png", "sub/same_as_a.png"]
    assert desc.shape == (3, 512) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(desc[0], desc[2])
    assert desc[0] @ desc[1] < 1 - 1e-4  # another texture: another descriptor


def test_a_growing_folder_keeps_the_described_images(images, tmp_path):
    out = extract_global.main(CONF, images, tmp_path / "o", image_list=["a.png"])
    first = h5.read_global_descriptors(out)[1]
    out = extract_global.main(CONF, images, tmp_path / "o")
    names, desc = h5.read_global_descriptors(out)
    assert names == ["a.png", "c.png", "sub/same_as_a.png"]
    np.testing.assert_array_equal(desc[0], first[0])
    with pytest.raises(ValueError, match="No images"):
        extract_global.main(CONF, images, tmp_path / "o", image_list=[])


def test_cli_help():
    r = subprocess.run([sys.executable, "-m", "casp_hloc.extract_global", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--image_dir" in r.stdout and "casp_gem" in r.stdout
