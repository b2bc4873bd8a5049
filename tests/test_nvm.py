"""VisualSfM NVM files: round trip of the writer and the reader, the conventions (centre,
measurement distortion) against exact synthetic projections, and malformed files refused
naming file and line."""
from __future__ import annotations

import numpy as np
import pytest

from casp_hloc.datasets import nvm
from casp_hloc.synthetic import look_at


def synthetic_nvm(num_cams: int = 4, num_points: int = 60, radial: float = -0.08,
                  size=(400, 300), seed: int = 0) -> tuple[nvm.NVMModel, tuple[int, int]]:
    """Cameras on an arc looking at a cloud of points, every point measured in every camera
    where it is in front and inside the image, exactly under the NVM model (distortion
    ``radial``); returns the model and the image size."""
    rng = np.random.default_rng(seed)
    w, h = size
    xyz = rng.uniform([-2, -2, -1], [2, 2, 1], (num_points, 3))
    cams = []
    for i in range(num_cams):
        a = np.deg2rad(-30 + 60 * i / max(1, num_cams - 1))
        R, t = look_at(np.array([8 * np.sin(a), -8 * np.cos(a), 1.0]), np.zeros(3))
        cams.append(nvm.NVMCamera(f"db/{100 + i}.jpg", 350.0 + 10 * i, R, -R.T @ t, radial))
    obs = []
    for i, c in enumerate(cams):
        m, z = nvm.project(c, xyz)
        inside = (z > 0) & (np.abs(m[:, 0]) < w / 2) & (np.abs(m[:, 1]) < h / 2)
        for p in np.flatnonzero(inside):
            obs.append((p, i, 1000 + p, m[p, 0], m[p, 1]))
    o = np.array(obs)
    rgb = rng.integers(0, 256, (num_points, 3)).astype(np.uint8)
    model = nvm.NVMModel(cams, xyz, rgb, o[:, 0].astype(int), o[:, 1].astype(int),
                         o[:, 2].astype(int), o[:, 3:5])
    return model, size


def test_round_trip(tmp_path):
    model, _ = synthetic_nvm()
    path = nvm.write_nvm(tmp_path / "m.nvm", model)
    back = nvm.read_nvm(path)
    assert [c.name for c in back.cameras] == [c.name for c in model.cameras]
    for a, b in zip(back.cameras, model.cameras):
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.center, b.center, atol=1e-12)
        assert a.focal == b.focal and a.radial == b.radial
    np.testing.assert_allclose(back.xyz, model.xyz, atol=0)
    np.testing.assert_array_equal(back.rgb, model.rgb)
    # observations come back grouped by point, in the written order
    order = np.argsort(model.obs_point, kind="stable")
    for k in ("obs_point", "obs_image", "obs_feature"):
        np.testing.assert_array_equal(getattr(back, k), getattr(model, k)[order])
    np.testing.assert_allclose(back.obs_xy, model.obs_xy[order], atol=0)
    assert nvm.read_nvm(path, skip_points=True).num_points == 0


def test_conventions_centre_and_distortion():
    """The centre is a camera centre (t = -R C) and the distortion undistorts measurements:
    projecting, then undistorting, gives the pinhole projection f X/Z."""
    model, _ = synthetic_nvm(num_cams=2, radial=-0.1)
    c = model.cameras[0]
    X = model.xyz[:10]
    Xc = X @ c.R.T + c.t
    np.testing.assert_allclose(c.R @ c.center + c.t, 0, atol=1e-12)
    m, z = nvm.project(c, X)
    np.testing.assert_allclose(nvm.undistort_measurements(m, c.focal, c.radial),
                               c.focal * Xc[:, :2] / Xc[:, 2:], atol=1e-9)
    assert np.all(z > 0)


@pytest.mark.parametrize("radial,model", [(0.0, "SIMPLE_RADIAL"), (-0.01, "SIMPLE_RADIAL"),
                                          (0.01, "SIMPLE_RADIAL"), (-0.04, "RADIAL"),
                                          (0.03, "RADIAL"), (-0.2, "RADIAL")])
def test_radial_fit(radial, model):
    """COLMAP's coefficients reproduce VisualSfM's distortion within the returned error over the
    image (checked on other radii than the fit's): one coefficient while it stays within 0.1
    px, else RADIAL's two, which keep lens-like distortion far below a pixel and beat the
    first-order k = -r; r = 0 gives k = 0."""
    f, w, h = 1000.0, 1600, 1200  # corners at normalised radius 1
    cam, err = nvm.colmap_camera(f, radial, w, h)
    assert cam["model"] == model
    np.testing.assert_array_equal(cam["params"][:3], [f, 800, 600])
    if radial == 0:
        assert cam["params"][3] == 0 and err == 0
        return
    d = np.linspace(0, 1, 77)  # distorted, normalised
    u = d * (1 + radial * d * d)
    k = cam["params"][3:]
    fitted = u * (1 + sum(kj * u ** (2 * j + 2) for j, kj in enumerate(k)))
    assert f * np.max(np.abs(fitted - d)) <= err * 1.01
    assert np.sign(k[0]) == -np.sign(radial)
    assert f * np.max(np.abs(u * (1 - radial * u * u) - d)) > 2 * err  # the first-order rule
    if abs(radial) <= 0.04:
        assert err <= 0.1


CAM = "db/1.jpg 500 1 0 0 0 0 0 0 0 0"


@pytest.mark.parametrize("text,message", [
    ("NVM_V2\n1\n" + CAM + "\n0\n", "first line must start with NVM_V3"),
    ("NVM_V3 FixedK 500 320 500 240\n1\n" + CAM + "\n0\n", "only plain NVM_V3"),
    ("NVM_V3\nx\n", "number of cameras"),
    ("NVM_V3\n2\n" + CAM + "\n", "ends before camera 2 of 2"),
    ("NVM_V3\n1\ndb/1.jpg 500 1 0 0 0 0 0\n0\n", "11 fields"),
    ("NVM_V3\n1\ndb/1.jpg 500 1 0 0 0 a 0 0 0 0\n0\n", "non-numeric"),
    ("NVM_V3\n1\ndb/1.jpg -5 1 0 0 0 0 0 0 0 0\n0\n", "focal length must be positive"),
    ("NVM_V3\n1\ndb/1.jpg 500 2 0 0 0 0 0 0 0 0\n0\n", "not a unit quaternion"),
    ("NVM_V3\n1\n" + CAM + "\n2\n0 0 5 1 2 3 1 0 4 1.0 2.0\n", "ends before point 2 of 2"),
    ("NVM_V3\n1\n" + CAM + "\n1\n0 0 5 1 2 3 2 0 4 1.0 2.0\n", "2 measurements announced"),
    ("NVM_V3\n1\n" + CAM + "\n1\n0 0 5 1 2 3 1 3 4 1.0 2.0\n", "has 1 cameras"),
    ("NVM_V3\n1\n" + CAM + "\n1\n0 0 5 1 2 x 1 0 4 1.0 2.0\n", "with numbers"),
    ("NVM_V3\n2\n" + CAM + "\n" + CAM + "\n0\n", "camera names repeat"),
])
def test_malformed_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.nvm"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        nvm.read_nvm(path)
    assert str(path) in str(err.value)


def test_missing_file_and_further_models(tmp_path, caplog):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        nvm.read_nvm(tmp_path / "none.nvm")
    path = tmp_path / "two.nvm"
    path.write_text("NVM_V3\n1\n" + CAM + "\n1\n0 0 5 1 2 3 1 0 4 1.0 2.0\n1\n" + CAM + "\n0\n")
    m = nvm.read_nvm(path)
    assert m.num_points == 1 and "only the first" in caplog.text
    assert m.cameras[0].name == "db/1.jpg"
