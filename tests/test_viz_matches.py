"""casp_hloc.viz_matches: pictures of stored matches, from the h5 files alone."""
import subprocess
import sys

import cv2
import numpy as np
import pytest

from casp_hloc import viz_matches
from casp_hloc.utils import h5


@pytest.fixture
def files(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "img" / "sub").mkdir(parents=True)
    for name in ["a.png", "sub/b.png"]:
        cv2.imwrite(str(tmp_path / "img" / name), (rng.random((60, 80)) * 255).astype(np.uint8))
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    k0 = np.array([[10.0, 10.0], [40.0, 30.0], [70.0, 50.0]], np.float32)
    h5.write_features(feats, "a.png", k0, np.ones(3, np.float32), (80, 60))
    h5.write_features(feats, "sub/b.png", k0 + 2, np.ones(3, np.float32), (80, 60))
    h5.write_matches(matches, "a.png", "sub/b.png", np.array([0, -1, 2]), np.array([1.0, 0, 0.5]))
    (tmp_path / "pairs.txt").write_text("a.png sub/b.png\n")
    return tmp_path, feats, matches


def test_one_picture_per_pair_with_the_stored_matches(files):
    root, feats, matches = files
    out = viz_matches.cli(["--image_dir", str(root / "img"), "--features", str(feats),
                           "--matches", str(matches), "--pairs", str(root / "pairs.txt"),
                           "--output_dir", str(root / "png")])
    img = cv2.imread(str(out / "a.png__sub-b.png.png")).astype(int)
    assert img.shape == (60, 80 + 10 + 80, 3)
    # the same pair with no match: only the lines differ, along the segment from keypoint 0 of
    # a (10, 10) to keypoint 0 of b (12 + 90, 12), and not where no line runs
    h5.write_matches(matches, "a.png", "sub/b.png", np.full(3, -1), np.zeros(3))
    viz_matches.main(root / "img", feats, matches, root / "pairs.txt", root / "none")
    none = cv2.imread(str(root / "none" / "a.png__sub-b.png.png")).astype(int)
    assert np.abs(img[11, 56] - none[11, 56]).sum() > 30  # the line's midpoint
    assert np.array_equal(img[32:45], none[32:45])  # between the two lines (below the title)


def test_a_matches_file_of_other_features_is_refused(files, tmp_path):
    root, feats, matches = files
    h5.write_features(feats, "sub/b.png", np.zeros((2, 2), np.float32), np.ones(2, np.float32),
                      (80, 60))
    with pytest.raises(ValueError, match="not the features file it was made with"):
        viz_matches.main(root / "img", feats, matches, root / "pairs.txt", root / "png")


def test_cli_help():
    r = subprocess.run([sys.executable, "-m", "casp_hloc.viz_matches", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--max_lines" in r.stdout
