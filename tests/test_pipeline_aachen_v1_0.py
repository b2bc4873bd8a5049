"""End to end: the Aachen v1.0 pipeline (NVM reference model) on the small embedded datasets.

* the NVM model (with or without database_intrinsics.txt) is converted to a COLMAP model that
  reprojects its own observations; with exact ground-truth matches every day and night query
  is localized within (0.25 m, 2 deg); a second run skips the conversion;
* a v1.1 dataset, a missing or a malformed NVM fail naming the file before any matching.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from casp_hloc import colmap, colmap_from_nvm, match_pairs
from casp_hloc.conf import merge
from casp_hloc.datasets import aachen as aachen_ds, mini_aachen, read_manifest
from casp_hloc.pipelines import aachen, aachen_v1_0 as pipeline

from test_pipeline_aachen import _write_ground_truth_matches

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("datasets")
    for v in ("small_v1_0", "small_v1_0_nvm_only", "small"):
        mini_aachen.main(dataset_root=root, variant=v)
    return root


@pytest.mark.parametrize("variant", ["small_v1_0", "small_v1_0_nvm_only"])
def test_ground_truth_matches_localize_every_query(root, tmp_path, variant):
    dataset = root / f"mini_aachen_{variant}"
    layout = aachen_ds.check_layout(dataset, version="1.0")
    assert (layout["intrinsics"] is None) == (variant == "small_v1_0_nvm_only")
    outputs = tmp_path / "out"
    _write_ground_truth_matches(dataset, outputs, num_covis=3, variant=variant)
    _, conf = aachen.resolve_conf(None, mini=True)
    kwargs = dict(outputs=outputs, dataset=dataset, num_covis=3, weights="random",
                  conf=merge(conf, {"matcher": {"num_workers": 0}}))
    results = pipeline.main(**kwargs)
    assert results.name.startswith("Aachen-v1.0_casp_hloc_")
    ev = json.loads((outputs / "eval.json").read_text())
    assert ev["day"] == [1.0, 1.0, 1.0] and ev["night"] == [1.0, 1.0, 1.0]
    # the converted reference: NVM poses and points, reprojecting within the 0.3 px noise of
    # the generated observations
    ref = outputs / "sfm_sift"
    stats = json.loads((ref / colmap_from_nvm.CONVERSION_RECORD).read_text())
    assert stats["reprojection_median_px"] < 1.0
    assert stats["num_points3D"] == read_manifest(dataset)["num_points3D"]
    _, db, _, _ = mini_aachen.build_views(mini_aachen.VARIANTS[variant])
    model = colmap.read_model(ref)
    for v in db:
        im = model.image_by_name(v.name)
        assert abs(im.R - v.R).max() < 1e-9 and abs(im.t - v.t).max() < 1e-9
    timings = json.loads((outputs / "timings.json").read_text())
    assert "convert_nvm" in timings and "convert_nvm" not in timings.get("skipped_steps", [])
    stamp = (ref / "images.bin").stat().st_mtime_ns
    pipeline.main(**kwargs)  # resume: the conversion is not redone
    assert (ref / "images.bin").stat().st_mtime_ns == stamp
    assert "convert_nvm" in json.loads((outputs / "timings.json").read_text())["skipped_steps"]


@pytest.fixture
def no_matching(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("matching started before the dataset was checked")
    monkeypatch.setattr(match_pairs, "main", fail)


def test_wrong_version_or_bad_nvm_fails_before_matching(root, tmp_path, no_matching):
    with pytest.raises(ValueError, match="not a v1.0 one"):
        pipeline.main(outputs=tmp_path / "a", dataset=root / "mini_aachen_small", weights="random")
    with pytest.raises(ValueError, match="not an Aachen v1.0 one"):
        pipeline.main(outputs=tmp_path / "a", dataset_root=root, variant="small", weights="random")
    with pytest.raises(FileNotFoundError, match="aachen_cvpr2018_db.nvm"):  # v1.1 layout
        aachen_ds.check_layout(root / "mini_aachen_small", version="1.0")
    ds = tmp_path / "aachen"
    shutil.copytree(root / "mini_aachen_small_v1_0", ds)
    nvm = ds / aachen_ds.NVM_MODEL
    lines = nvm.read_text().splitlines()
    nvm.write_text("\n".join(lines[:-6]) + "\n")  # the last points are cut off
    with pytest.raises(ValueError, match=rf"{nvm}: the file ends before point"):
        pipeline.main(outputs=tmp_path / "b", dataset=ds, weights="random")
    assert not (tmp_path / "b" / "sfm_sift").exists()
    nvm.unlink()
    with pytest.raises(FileNotFoundError, match=str(nvm)):
        pipeline.main(outputs=tmp_path / "c", dataset=ds, weights="random")
    # intrinsics of other image sizes: the conversion refuses, naming the files
    shutil.copytree(root / "mini_aachen_small_v1_0", ds, dirs_exist_ok=True)
    intr = ds / aachen_ds.NVM_INTRINSICS
    wrong = []
    for line in intr.read_text().splitlines():
        name, model, w, h, f, cx, cy, k = line.split()
        wrong.append(" ".join([name, model, str(2 * int(w)), str(2 * int(h)), str(2 * float(f)),
                               str(2 * float(cx)), str(2 * float(cy)), k]))
    intr.write_text("\n".join(wrong) + "\n")
    with pytest.raises(ValueError, match="does not reproject"):
        pipeline.main(outputs=tmp_path / "d", dataset=ds, weights="random")


def test_cli_help():
    out = subprocess.run([sys.executable, "-m", "casp_hloc.pipelines.aachen_v1_0", "--help"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ("--dataset", "--outputs", "--num_covis", "--query_pairs", "--conf", "--weights",
                 "--overwrite", "--dataset_root", "--variant", "aachen_cvpr2018_db.nvm"):
        assert flag in out.stdout
    assert "v1_0" in out.stdout and "small_poses_only" not in out.stdout
