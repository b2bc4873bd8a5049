"""casp_hloc.viz_3d: the self-contained HTML view of a model, its cameras and queries."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from casp_hloc import colmap, viz_3d
from casp_hloc.synthetic import look_at
from casp_hloc.utils.poses import rotmat_to_qvec, write_poses

CAM = {"model": "PINHOLE", "width": 320, "height": 240, "params": np.array([300.0, 300, 160, 120])}


def _model(num_points=500) -> colmap.SfMModel:
    rng = np.random.default_rng(0)
    images = {}
    for k, x in enumerate([-1.0, 0.0, 1.0]):
        R, t = look_at(np.array([x, -5.0, 0.0]), np.zeros(3))
        images[k + 1] = colmap.ImageData(k + 1, f"db{k}.jpg", 1, R, t, np.zeros((0, 2)),
                                         np.zeros(0, np.int64))
    images[4] = colmap.ImageData(4, "unregistered.jpg", 1, None, None, np.zeros((0, 2)),
                                 np.zeros(0, np.int64))
    xyz = rng.normal(size=(num_points, 3))
    return colmap.SfMModel(None, {1: CAM}, images, np.arange(num_points), xyz,
                           np.zeros(num_points), np.full(num_points, 3),
                           rng.integers(0, 255, (num_points, 3)).astype(np.uint8))


def _page_data(html: str) -> dict:
    return json.loads(html.split("const D = ", 1)[1].split(";\n", 1)[0])


def test_page_embeds_points_cameras_and_queries(tmp_path):
    model = _model()
    R, t = look_at(np.array([0.0, -4.0, 2.0]), np.zeros(3))
    poses = write_poses(tmp_path / "poses.txt", {"query.jpg": (rotmat_to_qvec(R), t)})
    out = viz_3d.main(model, tmp_path / "view.html", poses=poses, title="a <test>")
    html = out.read_text()
    assert "<script src" not in html and "http" not in html  # self-contained, no network
    assert "a &lt;test>" in html
    data = _page_data(html)
    assert len(data["points"]) == 500 and data["num_points_model"] == 500
    np.testing.assert_allclose(np.array(data["points"])[:, :3], model.xyz, atol=1e-4)
    cams = {c["name"]: c for c in data["cameras"]}
    assert sorted(cams) == ["db0.jpg", "db1.jpg", "db2.jpg", "query.jpg"]  # no unregistered
    np.testing.assert_allclose(cams["db2.jpg"]["center"], [1.0, -5.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(cams["query.jpg"]["center"], [0.0, -4.0, 2.0], atol=1e-6)
    assert cams["query.jpg"]["query"] and not cams["db0.jpg"]["query"]
    # the stored rotation maps the camera's optical axis to its viewing direction (towards 0)
    axis = np.array(cams["db0.jpg"]["R"]) @ [0, 0, 1]
    np.testing.assert_allclose(axis, -np.array(cams["db0.jpg"]["center"]) / np.linalg.norm(
        cams["db0.jpg"]["center"]), atol=1e-6)


def test_many_points_are_subsampled_reproducibly(tmp_path):
    model = _model(num_points=3000)
    a = _page_data(viz_3d.main(model, tmp_path / "a.html", max_points=1000).read_text())
    b = _page_data(viz_3d.main(model, tmp_path / "b.html", max_points=1000).read_text())
    assert len(a["points"]) == 1000 and a == b and a["num_points_model"] == 3000
    with pytest.raises(ValueError, match="max_points"):
        viz_3d.main(model, tmp_path / "c.html", max_points=0)


def test_cli_on_a_model_directory(tmp_path):
    R, t = look_at(np.array([0.0, -5.0, 0.0]), np.zeros(3))
    model = colmap.write_model(tmp_path / "m", {1: CAM}, [(1, "a.jpg", 1, R, t)])  # no points
    r = subprocess.run([sys.executable, "-m", "casp_hloc.viz_3d", "--help"], capture_output=True,
                       text=True)
    assert r.returncode == 0 and "--poses" in r.stdout
    out = viz_3d.cli(["--model", str(model), "--output", str(tmp_path / "v.html")])
    data = _page_data(out.read_text())
    assert data["points"] == [] and [c["name"] for c in data["cameras"]] == ["a.jpg"]


@pytest.mark.slow
def test_the_page_renders_in_a_headless_browser(tmp_path):
    """A real browser draws the page: a screenshot that holds the points and a red query."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no chromium (Debian: apt-get install chromium)")
    import cv2
    model = _model(num_points=4000)
    R, t = look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3))
    poses = write_poses(tmp_path / "poses.txt", {"query.jpg": (rotmat_to_qvec(R), t)})
    page = viz_3d.main(model, tmp_path / "view.html", poses=poses)
    shot = tmp_path / "shot.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--screenshot={shot}", "--window-size=800,600", page.as_uri()],
                   capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (600, 800)
    background = np.all(np.abs(img.astype(int) - 0x11) <= 2, axis=2)
    assert (~background).mean() > 0.01            # not blank: points were drawn
    red = (img[:, :, 2] > 200) & (img[:, :, 1] < 80) & (img[:, :, 0] < 80)
    assert red.sum() > 20                          # the query's frustum
