"""Exact synthetic data shared by the tests of casp_hloc.colmap (test_colmap_*.py)."""
import pytest

from casp_hloc import colmap
from casp_hloc.synthetic import make_scene, orbit_views


@pytest.fixture(scope="module")
def data():
    """(scene, 5 orbit views of 320x240, exact tracks of 1500 points)."""
    scene = make_scene(seed=0)
    views = orbit_views(5, width=320, height_px=240)
    tracks = scene.make_tracks(views, num_points=1500, seed=0)
    return scene, views, tracks


def reference(tmp_path, views):
    """A model of the views' true poses (no points) in ``tmp_path/ref``."""
    cams = {i + 1: v.camera for i, v in enumerate(views)}
    rows = [(i + 1, v.name, i + 1, v.R, v.t) for i, v in enumerate(views)]
    return colmap.write_model(tmp_path / "ref", cams, rows)


def all_matches(views, tracks):
    """Exact matches of every pair of views: rows (name0, name1, (M,2))."""
    return [(views[i].name, views[j].name, tracks.matches(i, j))
            for i in range(len(views)) for j in range(i + 1, len(views))]


def database_with_keypoints(tmp_path, views, tracks):
    """A database mirroring :func:`reference`, with the exact keypoints: (ref, db, name_to_id)."""
    ref = reference(tmp_path, views)
    db = tmp_path / "db.db"
    n2i = colmap.create_database_from_model(ref, db)
    colmap.import_keypoints(db, n2i, [(v.name, k) for v, k in zip(views, tracks.keypoints)])
    return ref, db, n2i
