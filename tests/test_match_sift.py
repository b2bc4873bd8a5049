"""casp_hloc.match_sift: COLMAP SIFT in the hloc convention and mutual-NN matches in hloc files."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from casp_hloc import colmap, match_sift
from casp_hloc.utils import h5

from conftest import textured_image


def test_sift_keypoints_are_in_the_hloc_convention():
    """A horizontal mirror maps pixel centre x to (W - 1) - x in the hloc convention (and to
    W - x in COLMAP's): the detections of the mirrored image land on the mirrored positions."""
    img = textured_image(240, 320, seed=1)
    extract = colmap.sift_extractor(2000)
    kp, scales, desc = extract(img)
    kf, _, _ = extract(np.ascontiguousarray(img[:, ::-1]))
    assert kp.dtype == np.float32 and len(kp) > 100 and desc.shape == (len(kp), 128)
    mirrored = kf.astype(np.float64)
    mirrored[:, 0] = (img.shape[1] - 1) - mirrored[:, 0]
    d, _ = cKDTree(kp).query(mirrored)
    assert np.median(d) < 0.01 and np.mean(d < 0.05) > 0.5
    with pytest.raises(ValueError, match="grey"):
        extract(np.zeros((8, 8, 3), np.uint8))


def test_mutual_nn_with_ratio_test():
    rng = np.random.default_rng(0)
    a = rng.random((50, 128)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + rng.normal(0, 0.01, (50, 128)).astype(np.float32)
    b = np.concatenate([b, b[:5] + 1e-4])  # near-duplicates: ambiguous for the ratio test
    m0, s0 = match_sift.mutual_nn(a, b, ratio=0.8)
    inv = np.argsort(perm)
    dup = set(perm[:5])
    for i in range(50):
        if i in dup:
            assert m0[i] == -1
        else:
            assert m0[i] == inv[i] and s0[i] > 0.99
    m_all, _ = match_sift.mutual_nn(a, b, ratio=1.0)  # no ratio test: mutual NN only
    assert (m_all >= 0).sum() >= 45
    assert (match_sift.mutual_nn(a[:1], b)[0] == -1).all()  # too few descriptors


def test_main_writes_hloc_files_and_resumes(tmp_path):
    import cv2
    images = tmp_path / "images"
    images.mkdir()
    base = textured_image(200, 260, seed=2)
    cv2.imwrite(str(images / "a.png"), base)
    cv2.imwrite(str(images / "b.png"), np.roll(base, (3, 5), axis=(0, 1)))
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    match_sift.main(images, feats, matches)
    m, _ = h5.get_matches(matches, "a.png", "b.png")
    ka, kb = h5.read_keypoints(feats, "a.png"), h5.read_keypoints(feats, "b.png")
    shift = kb[m[:, 1]] - ka[m[:, 0]]
    assert len(m) > 50 and np.median(np.abs(shift - [5, 3]), 0).max() < 0.05
    assert h5.read_image_size(feats, "a.png") == (260, 200)
    cv2.imwrite(str(images / "c.png"), np.roll(base, (-4, 2), axis=(0, 1)))
    match_sift.main(images, feats, matches)  # resumes: only the new image and pairs
    np.testing.assert_array_equal(h5.get_matches(matches, "a.png", "b.png")[0], m)
    assert h5.has_pair(matches, "a.png", "c.png") and h5.has_pair(matches, "b.png", "c.png")
    with pytest.raises(ValueError, match="overwrite"):
        match_sift.main(images, feats, matches, conf={"ratio": 0.9})
    with pytest.raises(ValueError, match="must be different files"):  # was written into one
        match_sift.main(images, tmp_path / "one.h5", tmp_path / "one.h5")


@pytest.mark.parametrize("module,flag", [("casp_hloc.match_sift", "--features"),
                                         ("casp_hloc.pairs_from_poses", "--max_angle"),
                                         ("casp_hloc.localize_inloc", "--no_fallback")])
def test_cli_help(module, flag):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and flag in out.stdout, out.stderr
