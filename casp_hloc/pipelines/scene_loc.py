"""The flow the Cambridge Landmarks and 7-Scenes pipelines share (hloc's ``pipelines/Cambridge``
and ``pipelines/7Scenes`` recipe): per scene, a reference model of the database images + a list
of test images + retrieval pairs, then the median pose errors.

Per scene (``<outputs>/<scene>/``; every step resumes, another conf refuses unless overwrite):

1. ``reference``: the test images' intrinsics from the ground-truth model
   -> ``query_list_with_intrinsics.txt``, and the database images' poses (the reference model
   without the test images) -> ``sfm_reference/``, every camera rescaled to its image's size
   (:func:`casp_hloc.datasets.common.cameras_at_image_size`: Cambridge's "1024px" models;
   a no-op for 7-Scenes);
2. ``retrieval`` (only without retrieval pairs): global descriptors of the test and database
   images (:mod:`casp_hloc.extract_global`, CasP's own, no downloaded network) and the top
   ``num_loc`` database images per test image (:mod:`casp_hloc.pairs_from_retrieval`)
   -> ``pairs-query-casp_gem<num_loc>.txt``;
3. ``covisibility_pairs``: top-``num_covis`` covisible database pairs of the dataset's reference
   model, the test images left out (:mod:`casp_hloc.pairs_from_covisibility`)
   -> ``pairs-db-covis<num_covis>.txt``;
4. ``match_database``: :mod:`casp_hloc.match_pairs` (mapping mode) -> ``feats_<output>.h5``,
   ``<output>_pairs-db-covis<n>.h5``;
5. ``triangulation``: :mod:`casp_hloc.triangulation` with the poses of ``sfm_reference``
   -> ``sfm_casp/``;
6. ``match_queries``: :mod:`casp_hloc.match_pairs` over the query pairs, database keypoints fixed
   (``features_ref``), query keypoints raw -> ``feats_<output>_query.h5``,
   ``<output>_<pairs stem>.h5``;
7. ``localization``: :mod:`casp_hloc.localize_sfm` (no covisibility clustering, as hloc)
   -> ``results.txt`` (hloc's format: ``seq2/frame00001.png qw qx qy qz tx ty tz``,
   cam_from_world, the name relative to the scene folder); a test image that cannot be
   localized gets localize_sfm's fallback pose (hloc: its top retrieved image's).

Then ``evaluate`` (every dataset: the ground truth is part of it): per scene the median
translation (m) and rotation (deg) errors over the test list (a test image without a pose
counts as 180 deg / infinite error, as hloc's) and the fraction within each threshold of
:data:`casp_hloc.evaluate.THRESHOLDS` ``cambridge`` / ``7scenes`` -> ``<outputs>/eval.json``
(per-query errors: ``eval_details.json``), also logged and printed as a table.

Wall times go to ``<outputs>/timings.json`` (steps named ``<scene>/<step>``); each scene's
resolved conf and inputs to ``<outputs>/<scene>/pipeline.json``. Keypoints are hloc-convention
pixels (centres at integers); camera parameters COLMAP's.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

from .. import (colmap, extract_global, localize_sfm, match_pairs, pairs_from_covisibility,
                pairs_from_retrieval, triangulation)
from ..conf import merge
from ..datasets.common import cameras_at_image_size
from ..evaluate import THRESHOLDS, evaluate
from ..utils import io
from ..utils.parsers import parse_pairs, write_pairs
from ..utils.poses import rotmat_to_qvec
from .common import StepTimer, check_run_record, write_json

logger = logging.getLogger("casp_hloc")


@dataclass(frozen=True)
class Benchmark:
    """What differs between the benchmarks using this flow."""
    title: str          # "Cambridge Landmarks"
    kind: str           # its THRESHOLDS preset: "cambridge" | "7scenes"
    readme: str         # its documentation, named in errors
    check_layout: Callable[..., dict]  # (dataset, scenes | None) -> {scene: info}


def scene_conf(output: str, num_covis: int) -> dict:
    """The real-dataset preset: match_pairs' ``casp_aachen`` settings (1024 px, 2x2-node cells,
    8192 keypoints per database image) under another output name, hloc's triangulation, PnP
    with hloc's 12 px and no covisibility clustering, CasP global descriptors for a scene
    without retrieval pairs (``num_loc`` = hloc's 10)."""
    return {
        "matcher": merge(match_pairs.confs["casp_aachen"], {"output": output}),
        "triangulation": triangulation.confs["default"],
        "localization": merge(localize_sfm.confs["default"], {"covisibility_clustering": False}),
        "retrieval": extract_global.confs["casp_gem"],
        "num_covis": int(num_covis),
        "num_loc": 10,
    }


def mini_overrides(output: str) -> dict:
    """Overrides of :func:`scene_conf` for the embedded mini datasets (320 px images): one
    keypoint per lattice node, no cap, PnP threshold scaled to the image size, few covisible
    pairs (12 database images)."""
    return {"matcher": {"output": output, "model": {"resize_max": 640},
                        "merge": {"cell_size": 1, "max_error": 1.0}, "max_kps": None},
            "localization": {"ransac": {"max_error": 6.0}},
            "num_covis": 4, "num_loc": 4}


# ----------------------------------------------------------------------------- inputs
def resolve_query_pairs(spec: Path | str, scene: str, num_scenes: int) -> Path:
    """The query pairs file of ``scene`` from ``spec``: a path with ``{scene}`` in it (filled
    in), a file (one scene only), or a folder holding exactly one of ``<scene>_*.txt``,
    ``<scene>.txt``, ``<scene>/pairs-query*.txt`` (e.g. hloc's
    ``7scenes_densevlad_retrieval_top_10/``)."""
    text = str(spec)
    if "{scene}" in text:
        path = Path(text.format(scene=scene))
        if not path.is_file():
            raise FileNotFoundError(f"Query pairs file of scene {scene} does not exist: {path} "
                                    f"(from the pattern {text})")
        return path
    path = Path(spec)
    if path.is_file():
        if num_scenes > 1:
            raise ValueError(f"One query pairs file ({path}) for {num_scenes} scenes: pass a "
                             "folder or a pattern with {scene} (e.g. "
                             "pairs/{scene}/pairs-query-netvlad10.txt), or one scene (--scenes)")
        return path
    if path.is_dir():
        found = sorted(set(path.glob(f"{scene}_*.txt")) | set(path.glob(f"{scene}.txt"))
                       | set((path / scene).glob("pairs-query*.txt")))
        found = [f for f in found if f.is_file()]
        if len(found) == 1:
            return found[0]
        what = ("none of" if not found else
                f"several ({', '.join(f.name for f in found)}) of")
        raise FileNotFoundError(f"Query pairs folder {path} holds {what} {scene}_*.txt, "
                                f"{scene}.txt, {scene}/pairs-query*.txt for scene {scene}: "
                                "exactly one is needed (or pass a pattern with {scene})")
    raise FileNotFoundError(f"Query pairs file or folder does not exist: {path}")


def _checked_pairs(info: dict, pairs_path: Path, out_dir: Path) -> Path:
    """The query pairs of a scene restricted to (test image, database image) pairs: pairs of
    other images are dropped with a warning (written to ``<stem>_listed.txt``), none left is an
    error; malformed lines raise naming the file and line."""
    tests, db = set(info["test_names"]), set(info["db_names"])
    pairs = parse_pairs(pairs_path)
    kept = [p for p in pairs if p[0] in tests and p[1] in db]
    if not kept:
        raise ValueError(f"No pair of {pairs_path} is (test image of {info['test_list']}, "
                         f"database image of {info['reference']}), e.g. "
                         f"{' '.join(pairs[0])}: pairs of another scene?")
    if len(kept) < len(pairs):
        bad = [p for p in pairs if p not in kept]
        logger.warning("%s: %d of %d pairs are not (test image, database image) of scene %s and "
                       "are skipped, e.g. %s", pairs_path, len(bad), len(pairs), info["scene"],
                       " ".join(bad[0]))
        pairs_path = write_pairs(out_dir / f"{Path(pairs_path).stem}_listed.txt", kept)
    lonely = sorted(tests - {q for q, _ in kept})
    if lonely:
        logger.warning("%d test image(s) of scene %s have no query pair in %s (they get "
                       "localize_sfm's fallback pose), e.g. %s", len(lonely), info["scene"],
                       pairs_path, lonely[0])
    return Path(pairs_path)


def output_paths(outputs: Path, scene: str, conf: Mapping, query_pairs: Path | None
                 ) -> dict[str, Path]:
    """Every file the flow writes for ``scene`` (``query_pairs`` None: the retrieval step's)."""
    d = Path(outputs) / scene
    out = conf["matcher"]["output"]
    n = conf["num_covis"]
    gtag = conf["retrieval"]["output"].replace("global-feats-", "")
    retrieval = d / f"pairs-query-{gtag}{conf['num_loc']}.txt"
    loc_pairs = Path(query_pairs) if query_pairs is not None else retrieval
    return {
        "dir": d,
        "query_list": d / "query_list_with_intrinsics.txt",
        "reference": d / "sfm_reference",
        "global_features": d / f"{conf['retrieval']['output']}.h5",
        "retrieval_pairs": retrieval,
        "sfm_pairs": d / f"pairs-db-covis{n}.txt",
        "features": d / f"feats_{out}.h5",
        "sfm_matches": d / f"{out}_pairs-db-covis{n}.h5",
        "sfm": d / "sfm_casp",
        "query_features": d / f"feats_{out}_query.h5",
        "loc_matches": d / f"{out}_{loc_pairs.stem}.h5",
        "results": d / "results.txt",
        "record": d / "pipeline.json",
    }


def root_paths(outputs: Path) -> dict[str, Path]:
    outputs = Path(outputs)
    return {"eval": outputs / "eval.json", "eval_details": outputs / "eval_details.json",
            "timings": outputs / "timings.json"}


# ----------------------------------------------------------------------------- steps
def write_reference(info: Mapping, query_list: Path, reference: Path) -> None:
    """Step ``reference``: the query list with intrinsics (test images, from the ground-truth
    model) and the poses-only reference model of the database images, cameras at the image
    size (written into a temporary folder, then moved into place)."""
    gt = colmap.read_model(info["gt_model"], with_points2D=False)
    cams = cameras_at_image_size(gt, info["images"], info["test_names"])
    by_name = gt.name_to_id()
    lines = []
    for name in info["test_names"]:
        cam = cams[gt.images[by_name[name]].camera_id]
        lines.append(" ".join([name, cam["model"], str(cam["width"]), str(cam["height"])]
                              + [repr(float(v)) for v in cam["params"]]))
    ref = colmap.read_model(info["reference"], with_points2D=False)
    rcams = cameras_at_image_size(ref, info["images"], info["db_names"])
    by_name = ref.name_to_id()
    rows = []
    for name in info["db_names"]:
        im = ref.images[by_name[name]]
        rows.append((im.image_id, im.name, im.camera_id, im.R, im.t))
    tmp = reference.with_name(f"{reference.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    colmap.write_model(tmp, rcams, rows)
    if reference.exists():
        shutil.rmtree(reference)
    io.replace(tmp, reference)
    io.write_text(query_list, "".join(line + "\n" for line in lines))
    logger.info("Scene %s: %d test images, %d database images (%d cameras rescaled to the image "
                "size).", info["scene"], len(lines), len(rows),
                sum(1 for c, cam in rcams.items()
                    if (cam["width"], cam["height"]) != (ref.cameras[c]["width"],
                                                         ref.cameras[c]["height"])))


def run_retrieval(info: Mapping, paths: Mapping, conf: Mapping, weights: str | None,
                  overwrite: bool) -> Path:
    """Step ``retrieval``: CasP global descriptors + top-``num_loc`` database images per test
    image."""
    rconf = merge(conf["retrieval"], {"weights": weights}) if weights else conf["retrieval"]
    extract_global.main(conf=rconf, image_dir=info["images"],
                        image_list=list(info["test_names"]) + list(info["db_names"]),
                        features_path=paths["global_features"], overwrite=overwrite)
    return pairs_from_retrieval.main(paths["global_features"], paths["retrieval_pairs"],
                                     conf["num_loc"], query_list=list(info["test_names"]),
                                     db_list=list(info["db_names"]))


def covisibility_pairs(info: Mapping, output: Path, num_covis: int) -> Path:
    """Step ``covisibility_pairs`` (the test images excluded from the reference model)."""
    pairs_from_covisibility.main(model=info["reference"], output=output, num_matched=num_covis,
                                 exclude=info["test_names"])
    if not parse_pairs(output, allow_empty=True):
        raise ValueError(f"No two database images of {info['reference']} share a 3D point: "
                         "the reference model gives no covisibility pairs")
    return output


def run_scene(info: dict, paths: Mapping, conf: Mapping, weights: str | None, overwrite: bool,
              timer: StepTimer) -> Path:
    """Every step of one scene (module docstring); returns its results file."""
    s = info["scene"]
    images = info["images"]
    if paths["query_list"].exists() and (paths["reference"] / "images.bin").exists() \
            and not overwrite:
        timer.skip(f"{s}/reference")
    else:
        with timer.step(f"{s}/reference"):
            write_reference(info, paths["query_list"], paths["reference"])
    loc_pairs = info.get("loc_pairs")
    if loc_pairs is None:
        if paths["retrieval_pairs"].exists() and not overwrite:
            timer.skip(f"{s}/retrieval")
        else:
            with timer.step(f"{s}/retrieval"):
                run_retrieval(info, paths, conf, weights, overwrite)
        loc_pairs = _checked_pairs(info, paths["retrieval_pairs"], paths["dir"])
    if paths["sfm_pairs"].exists() and not overwrite:
        timer.skip(f"{s}/covisibility_pairs")
    else:
        with timer.step(f"{s}/covisibility_pairs"):
            covisibility_pairs(info, paths["sfm_pairs"], conf["num_covis"])
    with timer.step(f"{s}/match_database"):
        match_pairs.main(conf=conf["matcher"], pairs=paths["sfm_pairs"], image_dir=images,
                         features=paths["features"], matches=paths["sfm_matches"],
                         overwrite=overwrite, weights=weights)
    with timer.step(f"{s}/triangulation"):
        triangulation.main(sfm_dir=paths["sfm"], reference_model=paths["reference"],
                           image_dir=images, pairs=paths["sfm_pairs"], features=paths["features"],
                           matches=paths["sfm_matches"], conf=conf["triangulation"],
                           overwrite=overwrite)
    with timer.step(f"{s}/match_queries"):
        match_pairs.main(conf=conf["matcher"], pairs=loc_pairs, image_dir=images,
                         features=paths["query_features"], matches=paths["loc_matches"],
                         features_ref=paths["features"], max_kps=0, overwrite=overwrite,
                         weights=weights)
    with timer.step(f"{s}/localization"):
        localize_sfm.main(reference_sfm=paths["sfm"], queries=paths["query_list"],
                          retrieval=loc_pairs, features=paths["query_features"],
                          matches=paths["loc_matches"], results=paths["results"],
                          conf=conf["localization"], prepend_camera_name=True,
                          overwrite=overwrite)
    return paths["results"]


# ----------------------------------------------------------------------------- evaluation
def ground_truth(info: Mapping) -> dict:
    """``{test name: (qvec, t)}`` cam_from_world from the scene's ground-truth model."""
    gt = colmap.read_model(info["gt_model"], with_points2D=False)
    by_name = gt.name_to_id()
    return {n: (rotmat_to_qvec(gt.images[by_name[n]].R), gt.images[by_name[n]].t)
            for n in info["test_names"]}


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def evaluate_scenes(layout: Mapping[str, Mapping], results: Mapping[str, Path], kind: str,
                    paths: Mapping[str, Path]) -> dict:
    """Median errors and threshold fractions per scene (module docstring); writes
    ``eval.json`` ({"thresholds", "scenes": {scene: {"median_translation_m" (null if
    infinite), "median_rotation_deg", "recall", "num_queries", "num_results",
    "num_fallback", "missing"}}}) and ``eval_details.json``; returns the first's content."""
    scenes, details = {}, {}
    for scene, res in results.items():
        report = evaluate(res, ground_truth(layout[scene]), kind, exact_names=True,
                          missing_in_medians=True)
        summary = Path(f"{res}_summary.json")
        num_fallback = (json.loads(summary.read_text()).get("num_fallback")
                        if summary.exists() else None)
        scenes[scene] = {"median_translation_m": _finite(report["median_translation_m"]),
                         "median_rotation_deg": _finite(report["median_rotation_deg"]),
                         "recall": report["recall"], "num_queries": report["num_queries"],
                         "num_results": report["num_localized"], "num_fallback": num_fallback,
                         "missing": report["missing"]}
        details[scene] = {n: [float(r), float(t)] for n, (r, t) in report["errors"].items()}
        details[scene].update({n: [180.0, None] for n in report["missing"]})
    out = {"thresholds": [list(t) for t in THRESHOLDS[kind]], "scenes": scenes}
    write_json(paths["eval"], out)
    write_json(paths["eval_details"], details)
    return out


def results_table(ev: Mapping) -> str:
    """``eval.json`` as a text table: per scene the median errors (cm, deg) and the percentage
    of test images within each threshold."""
    heads = [f"{100 * t:g}cm,{r:g}deg" if t < 1 else f"{t:g}m,{r:g}deg"
             for t, r in ev["thresholds"]]
    rows = [f"{'scene':14}{'median cm / deg':>18}" + "".join(f"{h:>11}" for h in heads)]
    for scene, e in ev["scenes"].items():
        t = e["median_translation_m"]
        med = f"{'inf' if t is None else f'{100 * t:.1f}'} / {e['median_rotation_deg']:.2f}"
        rows.append(f"{scene:14}{med:>18}" + "".join(f"{100 * v:>10.1f}%" for v in e["recall"]))
    return "\n".join(rows)


def print_summary(results: Mapping[str, Path], outputs: Path) -> None:
    """CLI summary: the results files, the error table, the wall time per step."""
    for scene, path in results.items():
        print(f"Results ({scene}): {path}")
    p = root_paths(outputs)
    if p["eval"].exists():
        print("Median errors and percentage of test images within (translation, rotation):")
        print(results_table(json.loads(p["eval"].read_text())))
    if p["timings"].exists():
        print("Wall time per step (s): " + ", ".join(
            f"{k} {v:.1f}" for k, v in json.loads(p["timings"].read_text()).items()
            if isinstance(v, (int, float))))


# ----------------------------------------------------------------------------- the flow
def run(benchmark: Benchmark, outputs: Path, dataset: Path, manifest: Mapping | None,
        scenes: list[str] | None, query_pairs: Path | str | None, num_covis: int | None,
        num_loc: int | None, preset: str, conf: dict, weights: str | None, overwrite: bool,
        timer: StepTimer) -> dict[str, Path]:
    """The whole flow over ``scenes`` (None: the mini dataset's, else every scene the dataset
    holds); returns ``{scene: results file}``. ``query_pairs``: :func:`resolve_query_pairs`'s
    spec (None: the mini dataset's pairs, else the dataset's own, else retrieval)."""
    outputs = Path(outputs)
    if num_covis is not None:
        conf["num_covis"] = int(num_covis)
    if num_loc is not None:
        conf["num_loc"] = int(num_loc)
    for key in ("num_covis", "num_loc"):
        if int(conf[key]) < 1:
            raise ValueError(f"{key} must be >= 1, got {conf[key]}")
    if scenes is None and manifest is not None:
        scenes = list(manifest["scenes"])
    if query_pairs is None and manifest is not None and manifest.get("query_pairs"):
        query_pairs = Path(dataset) / manifest["query_pairs"]

    with timer.step("check_dataset"):
        layout = benchmark.check_layout(dataset, None if scenes is None else list(scenes))
        for scene, info in layout.items():
            pairs = (resolve_query_pairs(query_pairs, scene, len(layout))
                     if query_pairs is not None else info["query_pairs"])
            info["query_pairs"] = pairs
            info["loc_pairs"] = (None if pairs is None else
                                 _checked_pairs(info, pairs, outputs / scene))
            if pairs is None:
                logger.info("Scene %s has no retrieval pairs (pass --query_pairs to give some): "
                            "they are computed with CasP global descriptors "
                            "(casp_hloc.extract_global, top %d).", scene, conf["num_loc"])
    all_paths = {s: output_paths(outputs, s, conf, info["query_pairs"])
                 for s, info in layout.items()}
    for scene, info in layout.items():
        check_run_record(all_paths[scene]["record"],
                         {"conf": conf, "preset": preset, "dataset": str(dataset),
                          "scene": scene, "weights": weights,
                          "query_pairs": str(info["query_pairs"] or "retrieval")}, overwrite)
    logger.info("%s pipeline (conf %s) on %s, scenes %s -> %s", benchmark.title, preset, dataset,
                ", ".join(layout), outputs)
    results = {}
    for scene, info in layout.items():
        logger.info("Scene %s.", scene)
        results[scene] = run_scene(info, all_paths[scene], conf, weights, overwrite, timer)
    with timer.step("evaluate"):
        ev = evaluate_scenes(layout, results, benchmark.kind, root_paths(outputs))
    logger.info("%s: median errors and test images within the thresholds:\n%s",
                benchmark.title, results_table(ev))
    timer.write()
    return results
