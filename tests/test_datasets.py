"""The embedded mini-dataset generators write exactly the documented Aachen v1.1 / InLoc layouts,
with ground truth consistent with the synthetic scene, and their layout checkers name what is
missing."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from casp_hloc import colmap
from casp_hloc.datasets import MANIFEST, aachen, inloc, mini_aachen, mini_inloc, read_manifest
from casp_hloc.datasets.common import build_cached
from casp_hloc.synthetic import project
from casp_hloc.utils.parsers import parse_image_list, parse_pairs
from casp_hloc.utils.poses import qvec_to_rotmat, read_poses

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("datasets")
    mini_aachen.main(dataset_root=root, variant="small")
    mini_inloc.main(dataset_root=root, variant="small")
    return root


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


# ----------------------------------------------------------------------------- Aachen
def test_aachen_layout_is_exactly_the_documented_one(root):
    ds = root / "mini_aachen_small"
    v = mini_aachen.VARIANTS["small"]
    _, db, day, night = mini_aachen.build_views(v)
    expected = {f"images_upright/{x.name}" for x in db + day + night}
    expected |= {f"3D-models/aachen_v_1_1/{f}.bin" for f in ("cameras", "images", "points3D")}
    expected |= {"queries/day_time_queries_with_intrinsics.txt",
                 "queries/night_time_queries_with_intrinsics.txt",
                 f"pairs/pairs-query-gt{v.num_retrieved}.txt", "ground_truth/poses_day.txt",
                 "ground_truth/poses_night.txt", MANIFEST}
    assert _files(ds) == expected
    names = [x.name for x in db]
    n_db = sum(n.startswith("db/") and n.endswith(".jpg") for n in names)
    assert n_db == v.num_db - v.num_sequence
    assert sum(n.startswith("sequences/nexus4_sequences/") for n in names) == v.num_sequence
    assert all(x.name.startswith("query/day/") for x in day)
    assert all(x.name.startswith("query/night/") for x in night)
    paths = aachen.check_layout(ds)
    assert paths["images"] == ds / "images_upright"
    manifest = read_manifest(ds)
    assert manifest["variant"] == "small" and manifest["generator"] == "casp_hloc.datasets.aachen"


def test_aachen_reference_model_and_ground_truth(root):
    ds = root / "mini_aachen_small"
    _, db, day, night = mini_aachen.build_views(mini_aachen.VARIANTS["small"])
    model = colmap.read_model(ds / aachen.MODEL_DIR, with_xys=True)
    assert sorted(im.name for im in model.images.values()) == sorted(x.name for x in db)
    assert len(model.point3D_ids) > 100
    for view in db:
        im = model.image_by_name(view.name)
        np.testing.assert_allclose(im.R, view.R, atol=1e-9)
        np.testing.assert_allclose(im.t, view.t, atol=1e-9)
        cam = model.cameras[im.camera_id]
        assert cam["model"] == "SIMPLE_RADIAL"
        assert (cam["width"], cam["height"]) == (view.width, view.height)
        np.testing.assert_allclose(cam["params"], [view.K[0, 0], view.K[0, 2], view.K[1, 2], 0.0])
        # the model's 2D points are the projections of its 3D points (0.3 px noise), hloc convention
        ok = im.point3D_ids >= 0
        xy, _ = project(model.lookup_xyz(im.point3D_ids[ok]), view.K, view.R, view.t)
        err = np.linalg.norm(xy - im.xys[ok], axis=1)
        assert np.median(err) < 0.6 and err.max() < 2.5
    for group, views in (("day", day), ("night", night)):
        lst = dict(parse_image_list(ds / aachen.QUERY_LISTS[group]))
        gt = read_poses(ds / "ground_truth" / f"poses_{group}.txt")
        assert sorted(lst) == sorted(x.name for x in views)
        for x in views:
            cam = lst[x.name]
            assert (cam["model"], cam["width"], cam["height"]) == ("SIMPLE_RADIAL", x.width,
                                                                   x.height)
            np.testing.assert_allclose(cam["params"][:3], [x.K[0, 0], x.K[0, 2], x.K[1, 2]],
                                       atol=1e-5)
            q, t = gt[Path(x.name).name]
            np.testing.assert_allclose(qvec_to_rotmat(q), x.R, atol=1e-8)
            np.testing.assert_allclose(t, x.t, atol=1e-8)
    # retrieval-style pairs: query first, database second, every query listed, top-1 first
    pairs = parse_pairs(ds / read_manifest(ds)["query_pairs"])
    dbn = {x.name for x in db}
    assert {q for q, _ in pairs} == {x.name for x in day + night}
    assert all(r in dbn for _, r in pairs)


def test_aachen_v1_0_layout_and_nvm_model(tmp_path):
    """The v1.0 mini dataset: exactly hloc's datasets/aachen layout (images/images_upright, the
    NVM model and database_intrinsics.txt, no sequence frames), and an NVM whose cameras are
    the views and whose measurements are the model points' projections, centred."""
    from casp_hloc.datasets import nvm

    ds = mini_aachen.main(dataset_root=tmp_path, variant="small_v1_0")
    v = mini_aachen.VARIANTS["small_v1_0"]
    _, db, day, night = mini_aachen.build_views(v)
    expected = {f"images/images_upright/{x.name}" for x in db + day + night}
    expected |= {aachen.NVM_MODEL, aachen.NVM_INTRINSICS,
                 "queries/day_time_queries_with_intrinsics.txt",
                 "queries/night_time_queries_with_intrinsics.txt",
                 f"pairs/pairs-query-gt{v.num_retrieved}.txt", "ground_truth/poses_day.txt",
                 "ground_truth/poses_night.txt", MANIFEST}
    assert _files(ds) == expected
    assert all(x.name.startswith("db/") for x in db)
    layout = aachen.check_layout(ds, version="1.0")
    assert layout["images"] == ds / "images/images_upright" and layout["model"] is None
    model = nvm.read_nvm(ds / aachen.NVM_MODEL)
    assert layout["num_points3D"] == model.num_points == read_manifest(ds)["num_points3D"] > 100
    assert [c.name for c in model.cameras] == [x.name for x in db]
    intr = dict(parse_image_list(ds / aachen.NVM_INTRINSICS))
    for i, (c, x) in enumerate(zip(model.cameras, db)):
        np.testing.assert_allclose(c.R, x.R, atol=1e-12)
        np.testing.assert_allclose(c.t, x.t, atol=1e-12)
        assert c.focal == x.K[0, 0] and c.radial == 0.0
        np.testing.assert_allclose(intr[x.name]["params"], [x.K[0, 0], x.K[0, 2], x.K[1, 2], 0])
        sel = model.obs_image == i
        xy, _ = project(model.xyz[model.obs_point[sel]], x.K, x.R, x.t)  # hloc convention
        centred = xy + 0.5 - np.array([x.width, x.height]) / 2
        err = np.linalg.norm(centred - model.obs_xy[sel], axis=1)
        assert np.median(err) < 0.6 and err.max() < 2.5  # the 0.3 px noise of the tracks
    # the checker names what v1.0 misses
    (ds / aachen.NVM_MODEL).unlink()
    with pytest.raises(FileNotFoundError, match="aachen_cvpr2018_db.nvm"):
        aachen.check_layout(ds, version="1.0")
    with pytest.raises(ValueError, match="Unknown Aachen version"):
        aachen.check_layout(ds, version="2.0")


def test_night_queries_are_darker(root):
    import cv2
    images = root / "mini_aachen_small" / "images_upright"
    day = [cv2.imread(str(p)).mean() for p in (images / "query/day").rglob("*.jpg")]
    night = [cv2.imread(str(p)).mean() for p in (images / "query/night").rglob("*.jpg")]
    assert max(night) < 0.6 * min(day)


def test_aachen_check_layout_names_what_is_missing(root, tmp_path):
    ds = tmp_path / "aachen"
    shutil.copytree(root / "mini_aachen_small", ds)
    (ds / "queries/night_time_queries_with_intrinsics.txt").unlink()
    (ds / "3D-models/aachen_v_1_1/points3D.bin").unlink()
    with pytest.raises(FileNotFoundError) as err:
        aachen.check_layout(ds)
    assert "night_time_queries_with_intrinsics.txt" in str(err.value)
    assert "points3D.bin" in str(err.value)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        aachen.check_layout(tmp_path / "nowhere")
    # the two zips unpacked at different levels: sequences/ at the root, db/ + query/ under images/
    split = tmp_path / "split"
    shutil.copytree(root / "mini_aachen_small", split)
    (split / "images").mkdir()
    shutil.move(str(split / "images_upright"), str(split / "images" / "images_upright"))
    (split / "images_upright" / "sequences").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="must be under one images_upright/ root") as err:
        aachen.check_layout(split)
    assert str(split / "images" / "images_upright" / "db") in str(err.value)


def test_aachen_check_layout_malformed_files(root, tmp_path):
    ds = tmp_path / "aachen"
    shutil.copytree(root / "mini_aachen_small", ds)
    lst = ds / "queries/day_time_queries_with_intrinsics.txt"
    lst.write_text(lst.read_text() + "query/day/nexus5x/x.jpg SIMPLE_RADIAL abc 10 1 2 3 0\n")
    with pytest.raises(ValueError, match=r"day_time_queries_with_intrinsics.txt:3"):
        aachen.check_layout(ds)
    lst.write_text("query/day/nexus5x/missing.jpg SIMPLE_RADIAL 10 10 10 5 5 0\n")
    with pytest.raises(FileNotFoundError, match="missing.jpg"):
        aachen.check_layout(ds)
    shutil.rmtree(ds / "images_upright")
    with pytest.raises(FileNotFoundError, match="images_upright"):
        aachen.check_layout(ds)


def test_generation_is_cached_and_never_deletes_foreign_folders(root, tmp_path):
    ds = root / "mini_aachen_small"
    stamp = (ds / MANIFEST).stat().st_mtime_ns
    assert mini_aachen.main(dataset_root=root, variant="small") == ds
    assert (ds / MANIFEST).stat().st_mtime_ns == stamp  # reused, not regenerated
    foreign = tmp_path / "mini_aachen_small"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("user data")
    with pytest.raises(FileExistsError, match="not a casp_hloc mini dataset"):
        mini_aachen.main(dataset_root=tmp_path, variant="small")
    assert (foreign / "mine.txt").exists()


def test_interrupted_generation_leaves_no_dataset(tmp_path):
    def boom(out):
        (out / "partial.txt").write_text("x")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        build_cached(tmp_path / "ds", {"generator": "test", "version": 1}, boom)
    assert not (tmp_path / "ds").exists()
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- InLoc
def test_inloc_layout_is_exactly_the_documented_one(root):
    ds = root / "mini_inloc_small"
    v = mini_inloc.VARIANTS["small"]
    floors = mini_inloc.build_floors(v)
    expected = {MANIFEST, f"pairs/pairs-query-gt{v.num_retrieved}.txt"}
    for floor, fl in floors.items():
        expected.add(f"ground_truth/poses_{floor}.txt")
        expected |= {f"database/alignments/{floor}/transformations/DUC_trans_{s}.txt"
                     for s in fl["scans"]}
        for c in fl["cutouts"]:
            info = inloc.parse_cutout_name(c.name)
            assert info["floor"] == floor and info["building"] == "DUC"
            expected |= {c.name, c.name + ".mat"}
        expected |= {q.name for q in fl["queries"]}
    assert _files(ds) == expected
    assert all(n.startswith("query/iphone7/IMG_") and n.endswith(".JPG")
               for n in expected if n.startswith("query/"))
    pairs = parse_pairs(ds / read_manifest(ds)["pairs"])
    assert inloc.check_layout(ds, pairs)["cutouts"] == ds / "database/cutouts"


def test_inloc_scans_and_alignments_reproduce_the_scene(root):
    ds = root / "mini_inloc_small"
    floors = mini_inloc.build_floors(mini_inloc.VARIANTS["small"])
    for floor, fl in floors.items():
        for scan, P in fl["scans"].items():
            P_read = inloc.read_alignment(
                ds / f"database/alignments/{floor}/transformations/DUC_trans_{scan}.txt")
            np.testing.assert_allclose(P_read, P, atol=1e-9)
        for c in fl["cutouts"]:
            xyz = inloc.read_xyzcut(ds / f"{c.name}.mat")
            assert xyz.shape == (c.height, c.width, 3)
            valid = np.isfinite(xyz).all(2)
            assert 0.5 < valid.mean() < 1.0  # scanner holes and sky are NaN
            P = fl["scans"][inloc.parse_cutout_name(c.name)["scan"]]
            ys, xs = np.nonzero(valid)
            X = xyz[ys, xs] @ P[:3, :3].T + P[:3, 3]  # scan -> floor frame
            xy, z = project(X, c.K, c.R, c.t)
            assert np.all(z > 0)
            # pixel (row y, column x) of XYZcut is the point seen through hloc pixel (x, y)
            err = np.abs(xy - np.stack([xs, ys], 1))
            assert np.percentile(err, 99) < 0.05
        gt = read_poses(ds / f"ground_truth/poses_{floor}.txt")
        assert sorted(gt) == sorted(Path(q.name).name for q in fl["queries"])
        for q in fl["queries"]:
            assert np.allclose(q.K[[0, 1, 0, 1], [0, 1, 2, 2]],
                               [28 / 36 * q.width, 28 / 36 * q.width, q.width / 2, q.height / 2])


def test_inloc_readers_reject_malformed_files(root, tmp_path):
    src = next((root / "mini_inloc_small/database/alignments/DUC1/transformations").iterdir())
    bad = tmp_path / "DUC_trans_024.txt"
    lines = src.read_text().splitlines()
    lines[8] = "0.1 0.2 zero 0.4"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"DUC_trans_024.txt:9"):
        inloc.read_alignment(bad)
    bad.write_text("\n".join(lines[:9]) + "\n")
    with pytest.raises(ValueError, match="only 9 lines"):
        inloc.read_alignment(bad)
    with pytest.raises(FileNotFoundError, match="nothing.mat"):
        inloc.read_xyzcut(tmp_path / "nothing.mat")
    with pytest.raises(ValueError, match="Not an InLoc cutout name"):
        inloc.parse_cutout_name("database/cutouts/DUC1/024/photo.jpg")


def test_inloc_check_layout_names_missing_files(root, tmp_path):
    ds = tmp_path / "inloc"
    shutil.copytree(root / "mini_inloc_small", ds)
    pairs = parse_pairs(ds / read_manifest(ds)["pairs"])
    cutout = pairs[0][1]
    Path(ds / f"{cutout}.mat").unlink()
    trans = inloc.alignment_file(ds, pairs[0][1])
    trans.unlink()
    with pytest.raises(FileNotFoundError) as err:
        inloc.check_layout(ds, pairs)
    assert f"{cutout}.mat" in str(err.value) and trans.name in str(err.value)
    shutil.rmtree(ds / "database/alignments")
    with pytest.raises(FileNotFoundError, match="database/alignments"):
        inloc.check_layout(ds)


@pytest.mark.parametrize("module", ["casp_hloc.datasets.mini_aachen", "casp_hloc.datasets.mini_inloc",
                                    "casp_hloc.datasets.aachen", "casp_hloc.datasets.inloc"])
def test_generator_cli_help(module):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--dataset_root" in out.stdout and "--variant" in out.stdout
