"""Match the pairs of a pairs file with CasP and write hloc features + matches files.

    python -m casp_hloc.match_pairs --image_dir IMAGES --pairs pairs.txt --export_dir outputs/
    torchrun --nproc_per_node=4 -m casp_hloc.match_pairs --image_dir ... (see pipelines/DISTRIBUTED.md)

Outputs (hloc-compatible, see :mod:`casp_hloc.utils.h5`): ``feats_<output>.h5`` (per image
``keypoints`` (K, 2) float32 in original pixels with pixel centres at integers, ``scores``,
``image_size``) and ``<output>_<pairs stem>.h5`` (``matches0`` int32 of full length, -1 padded,
``matching_scores0``), pair keys in the pairs file's order.

Steps: :func:`main` plans one :class:`~casp_hloc.match_job.MatchJob` (pairs, fed order, images,
outputs) after checking the existing outputs and that every image exists and decodes (all
problems listed before any matching); :func:`run` then calls the two stages:
(1) :mod:`casp_hloc.match_raw`, pairs -> raw store: deterministic batches of pairs whose network
sizes agree, each image encoded once while its pairs run (the encoder cache, in an order planned
by :mod:`casp_hloc.match_plan`), images decoded and resized by DataLoader workers, raw results
appended to a crash-safe store next to the matches file (``<matches>.raw/``) and fsync'ed per
batch, so a rerun skips finished batches; (2) :mod:`casp_hloc.match_write`, raw store -> outputs:
the raw matches merged into per-image keypoints (:mod:`casp_hloc.merge_keypoints`) in temporary
files that replace the outputs (:func:`casp_hloc.utils.io.commit`) only when complete.

One run owns an output set (features + matches file) from its first read of existing outputs to
its final rename: ``<output>.lock`` files (``flock``) refuse a second run at once. Existing
outputs are extended: images with keypoints keep them (or, with ``extend_keypoints``, gain
appended ones); see ``main`` and :mod:`casp_hloc.match_job`.

Refined view: CasP refines only its second input. Pairs are fed in the pairs file's order, except
that an image with fixed keypoints (``features_ref`` or already in the output features file) is
always fed first, so that its observations lie on its lattice (where its keypoints were merged)
and the query side gets the sub-pixel points.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from . import match_raw, match_write
from . import merge_keypoints as mk
from .conf import fingerprint, merge, parse_overrides
from .match_job import (MatchJob, check_provenance, fed_order, pairs_to_match, ref_paths,
                        registry_after, renewed_images)
from .match_raw import make_batches as _make_batches  # noqa: F401 (benchmarks import it here)
from .matchers import CasPMatcher
from .utils import cpu, h5, io
from .utils.cli import add_image_dir, parse_args, run as run_cli_main
from .utils.distributed import Dist, own_outputs
from .utils.h5 import check_pair_keys  # noqa: F401 (public here since the first release)
from .utils.parsers import parse_pairs
from .utils.workers import die_with_parent, worker_context  # noqa: F401 (public here)

logger = logging.getLogger("casp_hloc")

_MATCHER_CONF = {k: v for k, v in CasPMatcher.default_conf.items() if k not in ("batch_size",)}

default_conf: dict[str, Any] = {
    "output": "matches-casp",     # names the outputs: feats_<output>.h5, <output>_<pairs>.h5
    "model": _MATCHER_CONF,       # CasPMatcher conf (model, resize_max, threshold, ...)
    "merge": dict(mk.default_conf),  # cell_size (lattice nodes), max_error (network px), ...
    "max_kps": None,              # keypoints per image in mapping mode (None = no cap)
    # runtime only (not part of the fingerprint):
    # batch_size changes results at float-rounding level only (keypoints by ~1e-5 px, rarely a
    # borderline match): the network's batched kernels (e.g. batched matmuls over non-contiguous
    # operands on CPU, cuBLAS/cuDNN on GPU) reduce in a batch-dependent order. Runs with the same
    # batch_size (and thread count) are bit-identical, resumed ones included.
    "batch_size": 4,              # pairs per forward (pairs are grouped by network sizes)
    "num_workers": 2,             # DataLoader workers decoding/resizing images (1 thread each)
    # encoder cache: each image is encoded once and its features (about 29 MB per image at
    # 640 x 480, 73 MB at 1024 x 768 for the lite model) kept while its pairs run, in an order
    # planned for reuse; MB of features kept at most (on the matching device); 0 = off (every
    # pair runs the whole forward). Results equal the uncached ones up to float rounding.
    "encoder_cache_mb": 2048,
    "num_threads": None,          # torch threads of the matching process (None = torch's
                                  # default, i.e. OMP_NUM_THREADS or the core count)
    "keep_raw": False,            # keep <matches>.raw/ after a successful merge (re-merge cheaply)
    # adding pairs to existing outputs: False (hloc's meaning) keeps the keypoints of every image
    # already in the features file, so models triangulated from it stay valid; True appends new
    # keypoints to them where new matches do not snap to an existing one (denser tracks between
    # mapping images, but a model made before no longer fits: triangulate again)
    "extend_keypoints": False,
}


def _preset(output: str, model: dict, merge_conf: dict, max_kps: int | None, **extra) -> dict:
    # every preset runs CasP's fast mode (fused RepVGG, SDPA, sparse fine fusion, channels_last,
    # bf16 only on CPUs with native bf16): measured against the exact mode on the pipelines'
    # outcomes (Strecha SfM, mini Aachen / InLoc, sacre_coeur inliers) it agrees within
    # run-to-run noise (benchmarks/RESULTS.md, "Fast mode"); model.fast=False is the official
    # float32 forward, bit for bit
    return merge(default_conf, {"output": output, "model": {"fast": True, **model},
                                "merge": merge_conf, "max_kps": max_kps, **extra})


confs: dict[str, dict] = {
    # Small scenes / SfM from scratch: one keypoint per lattice node, sub-pixel, no cap.
    "casp_sfm": _preset("matches-casp_sfm", {"resize_max": 1024},
                        {"cell_size": 1, "max_error": 1.0}, None),
    # Aachen-scale mapping: coarser cells (2x2 lattice nodes) and hloc's 8192 cap per image.
    "casp_aachen": _preset("matches-casp_aachen", {"resize_max": 1024},
                           {"cell_size": 2, "max_error": 2.0}, 8192),
    # InLoc: both queries and cutouts new; no tracks needed, so keep full precision, no cap:
    # the cutouts (always the refined side) keep their raw sub-pixel points.
    "casp_inloc": _preset("matches-casp_inloc", {"resize_max": 1024},
                          {"cell_size": 1, "max_error": 1.0, "raw_refined": True}, None),
    # Fast: lite model at 640 px.
    "casp_lite640": _preset("matches-casp_lite640", {"model": "casp_lite", "resize_max": 640},
                            {"cell_size": 1, "max_error": 1.0}, None),
    # Highest resolution the official models were evaluated at.
    "casp_max": _preset("matches-casp_max", {"resize_max": 1152},
                        {"cell_size": 1, "max_error": 1.0}, None),
}
DEFAULT_CONF = "casp_sfm"



# ----------------------------------------------------------------------------- main
def main(conf: dict, pairs: Path, image_dir: Path, export_dir: Path | None = None,
         matches: Path | None = None, features: Path | None = None,
         features_ref: Path | list[Path] | None = None, max_kps: int | None = None,
         overwrite: bool = False, weights: str | None = None) -> tuple[Path, Path]:
    """Match ``pairs`` and write (features_path, matches_path); returns them.

    Args:
        conf: a preset of :data:`confs` (or a partial override of :data:`default_conf`).
        pairs: hloc pairs file (``name0 name1`` per line, names relative to ``image_dir``).
        image_dir: image root.
        export_dir: where default-named outputs go (needed unless both paths are given).
        matches, features: explicit output paths. Existing outputs made with the same conf are
            extended as in hloc: pairs already in the matches file are skipped; images that
            already have keypoints in the features file keep them unchanged (their new matches
            snap to them), so every matches file and model made with that features file stays
            valid; new images get keypoints of their own. ``conf["extend_keypoints"]`` instead
            appends keypoints to existing images where new matches do not snap to one (indices
            of existing keypoints stay valid, but a model triangulated before does not know the
            new ones). A matches file that indexes another (or a missing) features file is
            refused.
        features_ref: feature file(s) whose keypoints are kept fixed (localization against a
            mapping; copied bit-identically); other images are queries, kept raw.
        max_kps: keypoint cap per image in mapping mode; None = the conf's, 0 = no cap.
        overwrite: recompute the call's pairs (raw results too, and accept outputs made with
            another conf or weights), and the keypoints of the images no other stored pair uses
            (in this matches file or another one the features file records); every other image
            and pair is kept. When nothing else is kept the outputs are written anew.
        weights: CasP weights (None = shipped default, a path, a name, or "random" for tests).
    Keypoints are original-image pixels with pixel centres at integers (hloc convention).
    One run at a time owns an output set: a second run on the same features or matches file is
    refused while the first one runs.
    """
    conf = merge(default_conf, conf)
    pairs, image_dir = Path(pairs), Path(image_dir)
    if max_kps is None:
        max_kps = conf["max_kps"]
    check_conf(conf, max_kps)
    max_kps = None if not max_kps else int(max_kps)
    features, matches = _output_paths(conf, pairs, export_dir, features, matches)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image directory does not exist: {image_dir}")
    pair_list = parse_pairs(pairs)
    check_pair_keys(pair_list, pairs)
    raw_dir = _raw_dir(matches)
    journal = raw_dir / "commit.json"

    dist = Dist()
    try:
        with own_outputs([features, matches], dist, "match_pairs run"):
            if dist.rank == 0:
                io.finish_commit(journal)
            dist.barrier()
            todo = pairs_to_match(pair_list, features, matches, overwrite)
            names = sorted({n for p in todo for n in p})
            sizes, digests = match_raw.check_images(names, image_dir, dist,
                                                    int(conf["num_workers"])) if todo else ({}, {})
            cpu.configure_main_threads(conf["num_threads"])
            matcher = _build_matcher(weights, dist.device(), conf["model"])
            conf_fp = fingerprint({"matcher": matcher.fingerprint, "merge": conf["merge"],
                                   "max_kps": max_kps})
            check_provenance(features, conf_fp, overwrite)
            check_provenance(matches, conf_fp, overwrite)
            if todo:
                run(_plan(conf, todo, sizes, image_dir, features, matches, features_ref,
                          max_kps, conf_fp, overwrite, dist, digests), matcher)
            else:
                logger.info("Nothing to match: all pairs are in %s", matches)
                if dist.rank == 0 and raw_dir.exists() and not conf["keep_raw"]:
                    shutil.rmtree(raw_dir, ignore_errors=True)
            if dist.rank == 0:
                absent = [str(p) for p in (features, matches) if not p.exists()]
                if absent:  # never report an output that is not there
                    raise RuntimeError(f"Internal error: output(s) {', '.join(absent)} missing "
                                       "after the run")
            return features, matches
    finally:
        dist.close()


def check_conf(conf: dict, max_kps) -> None:
    """Refuse values that cannot mean anything (instead of running on them), naming the key."""
    def bad(key: str, value, rule: str) -> None:
        raise ValueError(f"{key}={value!r}: must be {rule}")

    for key in ("batch_size",):
        if not isinstance(conf[key], int) or conf[key] < 1:
            bad(key, conf[key], "an integer >= 1")
    if not isinstance(conf["num_workers"], int) or conf["num_workers"] < 0:
        bad("num_workers", conf["num_workers"], "an integer >= 0")
    if not (_is_number(conf["encoder_cache_mb"]) and conf["encoder_cache_mb"] >= 0):
        bad("encoder_cache_mb", conf["encoder_cache_mb"], "a number >= 0 (MB; 0 = no cache)")
    if max_kps is not None and (not isinstance(max_kps, int) or max_kps < 0):
        bad("max_kps", max_kps, "None, 0 (no cap) or a positive integer")
    cell = conf["merge"]["cell_size"]
    if not isinstance(cell, int) or cell < 1:
        bad("merge.cell_size", cell, "an integer >= 1 (lattice nodes per cell side)")
    if not (_is_number(conf["merge"]["max_error"]) and conf["merge"]["max_error"] > 0):
        bad("merge.max_error", conf["merge"]["max_error"], "> 0 (network pixels)")
    threshold = conf["model"].get("threshold")
    if threshold is not None and not (_is_number(threshold) and 0 <= threshold < 1):
        bad("model.threshold", threshold, "in [0, 1) (a coarse confidence), or None")
    size = conf["model"].get("resize_max")
    if size is not None and (not isinstance(size, int) or size < 32):
        bad("model.resize_max", size, "an integer >= 32 (long side in pixels), or None")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _plan(conf: dict, todo: list, sizes: dict, image_dir: Path, features: Path, matches: Path,
          features_ref, max_kps: int | None, conf_fp: str, overwrite: bool, dist: Dist,
          digests: dict | None = None) -> MatchJob:
    """The job of matching ``todo``: which images keep their keypoints (fixed), which grow
    (``extend_keypoints``), which get new ones, and whether the outputs are extended."""
    names = {n for p in todo for n in p}
    renewed = renewed_images(features, matches, todo) if overwrite else set()
    existing = features if features.exists() else None
    if existing is not None and overwrite:
        kept = set(h5.list_h5_names(features)) - renewed
        if not kept:
            existing = None  # every image is recomputed: the outputs are written anew
        else:
            logger.info("overwrite: recomputing %d pairs and the keypoints of %d images; %d "
                        "images of %s (and every other pair) are kept", len(todo), len(renewed),
                        len(kept), features)
    fixed = h5.find_features(ref_paths(features_ref), names)
    own = h5.find_features([existing], names - set(fixed) - renewed) if existing else {}
    digests = digests or {}
    for path in ref_paths(features_ref):
        check_same_images(sizes, digests, fixed, path,
                          "recompute the reference features")
    if existing is not None:
        check_same_images(sizes, digests, own, existing, "write new outputs, or --overwrite when "
                          "no other stored pair uses them")
    grown = own if conf["extend_keypoints"] else {}
    if not conf["extend_keypoints"]:
        fixed = {**fixed, **own}
    return MatchJob(
        pairs=tuple(todo), fed=tuple(fed_order(todo, set(fixed) | set(grown))), sizes=sizes,
        fixed=fixed, grown=grown, queries_raw=bool(ref_paths(features_ref)),
        image_dir=image_dir, features=features, matches=matches, existing=existing,
        registry=registry_after(existing, features, matches), raw_dir=_raw_dir(matches),
        journal=_raw_dir(matches) / "commit.json", conf=conf, max_kps=max_kps,
        fingerprint=conf_fp, overwrite=overwrite, dist=dist, digests=digests)


def check_same_images(sizes: dict, digests: dict, stored: dict, source: Path, fix: str) -> None:
    """Refuse images of ``stored`` (name -> (keypoints, scores, size) found in ``source``) whose
    file changed since their keypoints were stored there: another size than the stored
    ``image_size`` (e.g. a resized copy), or another SHA-1 than the recorded one (files written
    by other tools record none). New matches would mix two images in one keypoint set."""
    changed = []
    with h5.open_h5(source) as hfile:
        for name, (_, _, size) in sorted(stored.items()):
            if name not in hfile or name not in sizes:
                continue  # found in another reference file
            was = h5.read_image_digest(hfile, name)
            if size is not None and tuple(size) != tuple(sizes[name]):
                changed.append(f"{name}: {sizes[name][0]}x{sizes[name][1]} now, "
                               f"{size[0]}x{size[1]} then")
            elif was is not None and name in digests and digests[name] != was:
                changed.append(f"{name}: another file of the same size (SHA-1 {digests[name][:12]}"
                               f" now, {was[:12]} then)")
    if changed:
        raise ValueError(f"{len(changed)} image(s) changed since their keypoints were stored in "
                         f"{source}, e.g. {changed[0]}. Restore the images, or {fix}.")


def _raw_dir(matches: Path) -> Path:
    return matches.parent / (matches.name + ".raw")


def run(job: MatchJob, matcher: CasPMatcher) -> None:
    """The two stages of a planned job: pairs -> raw store (every rank), raw store -> features +
    matches files (rank 0, once every rank is done)."""
    store = match_raw.match(job, matcher)
    job.dist.barrier()
    if job.dist.rank == 0:
        match_write.write(job, store)


def _output_paths(conf: dict, pairs: Path, export_dir: Path | None, features: Path | None,
                  matches: Path | None) -> tuple[Path, Path]:
    """The features and matches paths: explicit ones, else default-named in ``export_dir``."""
    if features is None:
        if export_dir is None:
            raise ValueError("Give export_dir, or both features and matches paths")
        features = Path(export_dir) / f"feats_{conf['output']}.h5"
    if matches is None:
        if export_dir is None:
            raise ValueError("Give export_dir or an explicit matches path")
        matches = Path(export_dir) / f"{conf['output']}_{pairs.stem}.h5"
    features, matches = Path(features), Path(matches)
    for path in (features, matches):
        if path.is_dir():
            raise IsADirectoryError(f"The output {path} is a folder: give a file path")
        for parent in path.parents:
            if parent.exists() and not parent.is_dir():
                raise NotADirectoryError(f"The output folder {parent} is a file, not a folder")
    if features.absolute() == matches.absolute():
        raise ValueError(f"The features and matches outputs must be different files: {features}")
    return features, matches


def _build_matcher(weights, device, model_conf) -> CasPMatcher:
    # The global RNG is seeded (and restored afterwards) so that parameters the weights do not
    # set, e.g. the 1-D parameters of weights="random", are the same in every process: a resumed
    # or distributed run must reproduce the raw matches of an uninterrupted one bit for bit.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return CasPMatcher(weights=weights, device=device, **model_conf)


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m casp_hloc.match_pairs", description=__doc__.split("\n")[0],
        epilog="key=value arguments (anywhere on the command line) override conf entries, e.g. "
               "model.threshold=0.3 merge.cell_size=2 batch_size=8. --verbose: tracebacks on "
               "errors.")
    add_image_dir(parser, "image root; pair names are relative to it")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file")
    parser.add_argument("--export_dir", type=Path, help="output folder for default-named files")
    parser.add_argument("--conf", default=DEFAULT_CONF, choices=list(confs),
                        help="preset, default: %(default)s")
    parser.add_argument("--weights", default=None,
                        help="weights path or name (default: the shipped casp_hloc_lite)")
    parser.add_argument("--features", type=Path, help="output features file (explicit path)")
    parser.add_argument("--matches", type=Path, help="output matches file (explicit path)")
    parser.add_argument("--features_ref", type=Path, nargs="+",
                        help="features file(s) whose keypoints stay fixed (localization)")
    parser.add_argument("--max_kps", type=int, default=None,
                        help="keypoints per image (mapping mode); default: the preset's, 0 = no cap")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute the pairs of this call (and keypoints no other pair "
                             "uses); keeps every other image and pair")
    parser.add_argument("--extend_keypoints", action="store_true",
                        help="let images already in the features file gain keypoints (a model "
                             "triangulated before then needs triangulating again)")
    parser.add_argument("overrides", nargs="*", help="conf overrides key.sub=value")
    return parser


def cli(argv=None) -> tuple[Path, Path]:
    args = vars(parse_args(build_parser(), argv))
    conf = merge(confs[args.pop("conf")], parse_overrides(args.pop("overrides")))
    if args.pop("extend_keypoints"):
        conf["extend_keypoints"] = True
    refs = args.pop("features_ref")
    return main(conf, features_ref=refs[0] if refs and len(refs) == 1 else refs, **args)


def _cli_main(argv) -> tuple[Path, Path]:
    feats, matches_path = cli(argv)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"features: {feats}\nmatches:  {matches_path}")
    return feats, matches_path


if __name__ == "__main__":
    run_cli_main(_cli_main)
