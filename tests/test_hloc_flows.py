"""hloc's own flows with our steps, as plain scripts (no main guard), on real photos.

demo.ipynb's order: map (match the database pairs, triangulate from known poses), *then* match
the queries into the same features file and localize them against the model made before; then
the query step again with ``overwrite=True``, which must leave the mapping untouched. The SfM
notebook's last step: ``reconstruction.main`` in hloc's argument order on the same matches.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r'''
import json, sys
from pathlib import Path
from casp_hloc import colmap, evaluate, localize_sfm, match_pairs, reconstruction, triangulation
from casp_hloc.conf import merge
from casp_hloc.utils import h5
from casp_hloc.utils.poses import rotmat_to_qvec, write_poses

scene, out = Path(sys.argv[1]), Path(sys.argv[2])
images = scene / "images"
gt = colmap.read_model(scene / "colmap_text")
by_name = {im.name: im for im in gt.images.values()}
queries = ["0003.jpg", "0007.jpg"]
db = sorted(n for n in by_name if n not in queries)
ref = colmap.write_model(out / "ref", gt.cameras, [(by_name[n].image_id, n, by_name[n].camera_id,
                                                   by_name[n].R, by_name[n].t) for n in db])
sfm_pairs, loc_pairs = out / "pairs-db.txt", out / "pairs-loc.txt"
sfm_pairs.write_text("".join(f"{a} {b}\n" for i, a in enumerate(db) for b in db[i + 1:]))
loc_pairs.write_text("".join(f"{q} {n}\n" for q in queries for n in db))
qlist = [(q, gt.cameras[by_name[q].camera_id]) for q in queries]
gt_poses = write_poses(out / "gt.txt", {q: (rotmat_to_qvec(by_name[q].R), by_name[q].t)
                                        for q in queries})
conf = merge(match_pairs.confs["casp_sfm"], {"model": {"resize_max": 480}})

# 1. map: match the database pairs, triangulate from the known poses
feats, sfm_matches = match_pairs.main(conf, sfm_pairs, images, export_dir=out)
sfm = triangulation.main(out / "sfm", ref, images, sfm_pairs, feats, sfm_matches)
mapping = {n: h5.read_keypoints(feats, n).tobytes() for n in db}
sfm_bytes = sfm_matches.read_bytes()
report = {"points": colmap.model_stats(sfm)["num_points3D"], "runs": []}
# 2. then the queries, into the same features file; 3. the query step again with overwrite
for overwrite in (False, True):
    feats2, loc_matches = match_pairs.main(conf, loc_pairs, images, export_dir=out,
                                           overwrite=overwrite)
    results = localize_sfm.main(sfm, qlist, loc_pairs, feats2, loc_matches,
                                out / "poses.txt", overwrite=True)
    ev = evaluate.evaluate(results, gt_poses, "aachen")
    report["runs"].append({
        "overwrite": overwrite, "same_features": feats2 == feats,
        "num_localized": ev["num_localized"], "errors": ev["errors"],
        "mapping_kept": all(h5.read_keypoints(feats2, n).tobytes() == kp
                            for n, kp in mapping.items()),
        "sfm_matches_kept": sfm_matches.read_bytes() == sfm_bytes})
# 4. SfM from scratch, hloc's reconstruction.main(sfm_dir, image_dir, pairs, features, matches)
rec = reconstruction.main(out / "sfm_scratch", images, sfm_pairs, feats, sfm_matches,
                          image_list=db, conf={"num_threads": 1})
report["scratch"] = {"registered": sum(im.has_pose for im in rec.images.values()),
                     "points": rec.num_points3D()}
print("REPORT " + json.dumps(report), flush=True)
'''


@pytest.mark.slow
@pytest.mark.shared
def test_demo_flow_map_then_queries_as_a_plain_script(shared_dir, tmp_path):
    scene = shared_dir / "data" / "multiview_strecha" / "fountain-P11"
    if not scene.exists():
        pytest.skip(f"{scene} not available")
    script = tmp_path / "demo_flow.py"
    script.write_text(SCRIPT)
    out = tmp_path / "outputs"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, str(script), str(scene), str(out)], env=env,
                          capture_output=True, text=True, timeout=1800)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "RuntimeWarning" not in log
    report = json.loads(log.split("REPORT ", 1)[1].splitlines()[0])
    assert report["points"] > 1000
    for run in report["runs"]:
        assert run["same_features"] and run["mapping_kept"] and run["sfm_matches_kept"], run
        assert run["num_localized"] == 2, run
        for rot, trans in run["errors"].values():
            assert rot < 1.0 and trans < 0.05, run  # the bar: 5 cm / 1 deg
    assert report["scratch"]["registered"] >= 8 and report["scratch"]["points"] > 1000, report
