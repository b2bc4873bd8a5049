"""Match the pairs of a pairs file with CasP and write hloc features + matches files.

    python -m casp_hloc.match_pairs --image_dir IMAGES --pairs pairs.txt --export_dir outputs/
    torchrun --nproc_per_node=4 -m casp_hloc.match_pairs --image_dir ... (see pipelines/DISTRIBUTED.md)

Outputs (hloc-compatible, see :mod:`casp_hloc.utils.h5`): ``feats_<output>.h5`` (per image
``keypoints`` (K, 2) float32 in original pixels with pixel centres at integers, ``scores``,
``image_size``) and ``<output>_<pairs stem>.h5`` (``matches0`` int32 of full length, -1 padded,
``matching_scores0``), pair keys in the pairs file's order.

Steps: (1) check every image exists and decodes (all problems listed before any matching);
(2) match in deterministic batches of pairs whose network sizes agree, images decoded and resized
by DataLoader workers while the model runs, raw results appended to a crash-safe store next to
the matches file (``<matches>.raw/``) and fsync'ed per batch, so a rerun skips finished batches;
(3) merge the raw matches into per-image keypoints (:mod:`casp_hloc.merge_keypoints`) into
temporary files that replace the outputs (:func:`casp_hloc.utils.io.replace`) only when complete.

One run owns an output set (features + matches file) from its first read of existing outputs to
its final rename: ``<output>.lock`` files (``flock``) refuse a second run at once. Existing
outputs are extended: images with keypoints keep them and gain appended ones (see ``main``).

Refined view: CasP refines only its second input. Pairs are fed in the pairs file's order, except
that an image with fixed keypoints (``features_ref`` or already in the output features file) is
always fed first, so that its observations lie on its lattice (where its keypoints were merged)
and the query side gets the sub-pixel points.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import datetime
import functools
import hashlib
import json
import logging
import multiprocessing
import multiprocessing.context
import os
import shutil
import signal
import sys
import threading
import time
import types
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np
import torch
from tqdm import tqdm

from . import __version__
from . import merge_keypoints as mk
from .conf import fingerprint, merge, parse_overrides
from .matchers import CasPMatcher
from .utils import cpu, h5
from .utils import io
from .utils.cli import add_image_dir, parse_args, run as run_cli_main
from .utils.image import MIN_NETWORK_SIDE, fits_network, network_size, read_image
from .utils.parsers import parse_pairs
from .utils.raw_matches import RawReader, RawStore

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
    "num_threads": None,          # torch threads of the matching process (None = torch's
                                  # default, i.e. OMP_NUM_THREADS or the core count)
    "keep_raw": False,            # keep <matches>.raw/ after a successful merge (re-merge cheaply)
}
_RUNTIME_KEYS = ("batch_size", "num_workers", "num_threads", "keep_raw")


def _preset(output: str, model: dict, merge_conf: dict, max_kps: int | None, **extra) -> dict:
    return merge(default_conf, {"output": output, "model": model, "merge": merge_conf,
                                "max_kps": max_kps, **extra})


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


# ----------------------------------------------------------------------------- distributed
class _Dist:
    """torch.distributed when launched by torchrun (WORLD_SIZE > 1), a no-op otherwise."""

    def __init__(self):
        world = int(os.environ.get("WORLD_SIZE", "1"))
        self.enabled = world > 1
        self.owns_group = False
        if self.enabled and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            if backend == "nccl":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
            torch.distributed.init_process_group(backend, timeout=datetime.timedelta(hours=12))
            self.owns_group = True
        self.rank = torch.distributed.get_rank() if self.enabled else 0
        self.world = torch.distributed.get_world_size() if self.enabled else 1

    def device(self) -> str | None:
        if self.enabled and torch.cuda.is_available():
            return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        return None

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def gather(self, obj) -> list:
        if not self.enabled:
            return [obj]
        out = [None] * self.world
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group:
            torch.distributed.destroy_process_group()


# ----------------------------------------------------------------------------- data loading
def _identity(x):
    return x


def _worker_init(parent_pid: int, worker_id: int) -> None:
    cpu.worker_init(worker_id)
    die_with_parent(parent_pid)


def die_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """End this (worker) process when ``parent_pid`` (the matching process) dies, also by
    SIGKILL: the kernel's parent-death signal on Linux, and a watchdog thread everywhere. Under
    "forkserver" the direct parent is the fork server (which exits with the matching process);
    the watchdog checks both the direct parent and ``parent_pid``."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    direct = os.getppid()

    def orphaned() -> bool:
        if os.getppid() != direct:        # the direct parent died (we were re-parented)
            return True
        if direct == parent_pid:
            return False
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            pass
        return False

    if direct == 1 or orphaned():  # the parent died before the signal was armed
        os._exit(1)

    def watch():
        while True:
            time.sleep(poll_s)
            if orphaned():
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


class _SizeDataset(torch.utils.data.Dataset):
    """Decodes each image once: (name, (width, height)) or (name, error message)."""

    def __init__(self, names: Sequence[str], image_dir: Path):
        self.names, self.image_dir = list(names), image_dir

    def __len__(self):
        return len(self.names)

    def __getitem__(self, i):
        name = self.names[i]
        try:
            image = read_image(self.image_dir / name, grayscale=True)
        except (OSError, ValueError) as err:
            return name, str(err)
        return name, (int(image.shape[1]), int(image.shape[0]))


class _BatchDataset(torch.utils.data.Dataset):
    """One item = one batch of pairs, decoded and resized for the network (workers)."""

    def __init__(self, batches, pairs, image_dir: Path, prepare):
        self.batches, self.pairs, self.image_dir, self.prepare = batches, pairs, image_dir, prepare

    def __len__(self):
        return len(self.batches)

    def __getitem__(self, i):
        cache: dict[str, tuple] = {}
        items = []
        for p in self.batches[i]:
            for name in self.pairs[p]:
                if name not in cache:
                    image = read_image(self.image_dir / name, grayscale=True)
                    cache[name] = self.prepare(image, name)
            a, b = self.pairs[p]
            items.append((p, *cache[a], *cache[b]))
        return items


def worker_context() -> multiprocessing.context.BaseContext:
    """Start method of the DataLoader workers: "forkserver" where available (one server process,
    started once and preloaded with this module, forks every later worker in milliseconds;
    the server never ran OpenMP / OpenCV threads, so forking it is safe), else "spawn"
    (forking the matching process itself can deadlock in OpenCV's / OpenMP's thread pools,
    and CUDA forbids it). Workers only need numpy + cv2."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["casp_hloc.match_pairs"])
    return ctx


def _loader(dataset, num_workers: int):
    return torch.utils.data.DataLoader(
        dataset, batch_size=None, shuffle=False, num_workers=num_workers, collate_fn=_identity,
        worker_init_fn=functools.partial(_worker_init, os.getpid()) if num_workers else None,
        multiprocessing_context=worker_context() if num_workers else None)


def _preparer(matcher: CasPMatcher):
    """A picklable stand-in for ``matcher.prepare`` (the lead's preprocessing, no model inside)."""
    proxy = types.SimpleNamespace(conf=dict(matcher.conf),
                                  model=types.SimpleNamespace(max_side=matcher.model.max_side))
    return _Prepare(proxy)


class _Prepare:
    def __init__(self, proxy):
        self.proxy = proxy

    def __call__(self, image, name):
        return CasPMatcher.prepare(self.proxy, image, name)


# ----------------------------------------------------------------------------- helpers
def _check_images(names: Sequence[str], image_dir: Path, dist: _Dist, num_workers: int
                  ) -> dict[str, tuple[int, int]]:
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        shown = "\n  ".join(missing[:50]) + ("\n  ..." if len(missing) > 50 else "")
        raise FileNotFoundError(f"{len(missing)} image(s) of the pairs are missing in "
                                f"{image_dir}:\n  {shown}")
    mine = list(names)[dist.rank::dist.world]
    found = {}
    for name, value in tqdm(_loader(_SizeDataset(mine, image_dir), num_workers), total=len(mine),
                            desc="check images", disable=dist.rank != 0, mininterval=2):
        found[name] = value
    merged: dict = {}
    for part in dist.gather(found):
        merged.update(part)
    bad = {n: v for n, v in merged.items() if isinstance(v, str)}
    if bad:
        raise ValueError(f"{len(bad)} image(s) cannot be read:\n  " +
                         "\n  ".join(f"{v}" for v in list(bad.values())[:50]))
    return {n: tuple(merged[n]) for n in names}


def _read_features(paths: Sequence[Path], names: set[str]) -> dict[str, tuple]:
    """(keypoints, scores, image_size) of the images of ``names`` found in ``paths`` (the first
    file that has an image wins)."""
    found: dict[str, tuple] = {}
    for path in paths:
        with h5.open_h5(path) as f:
            for name in sorted(names - set(found)):
                if h5.has_keypoints(f, name):
                    found[name] = (h5.read_keypoints(f, name), h5.read_scores(f, name),
                                   h5.read_image_size(f, name))
    return found


def _ref_paths(features_ref) -> list[Path]:
    if features_ref is None:
        return []
    return [Path(p) for p in (features_ref if isinstance(features_ref, (list, tuple))
                              else [features_ref])]


def check_pair_keys(pairs: Sequence[tuple[str, str]], source) -> None:
    """Refuse two pairs that share a matches key (hloc's pair keys flatten ``/`` to ``-``, so
    ``a.jpg sub/x.jpg`` and ``a.jpg sub-x.jpg`` would overwrite each other), naming both."""
    owner: dict[str, tuple[str, str]] = {}
    for a, b in pairs:
        keys = {h5.names_to_pair(a, b), h5.names_to_pair(b, a)}
        if len(keys) == 1:
            raise ValueError(f"{source}: the names of pair '{a} {b}' flatten to the same key "
                             f"{next(iter(keys))!r} in both orders (hloc flattens '/' to '-' in "
                             "pair keys), so its orientation would be lost: rename one image")
        for key in keys:
            other = owner.get(key)
            if other is not None and other != (a, b):
                raise ValueError(
                    f"{source}: pairs '{other[0]} {other[1]}' and '{a} {b}' map to the same "
                    f"matches key {key!r} (hloc flattens '/' to '-' in pair keys); rename one "
                    "of the images")
            owner[key] = (a, b)


def _existing_pairs(matches: Path, pairs) -> set[int]:
    """Indices of the pairs already stored in ``matches`` (raises naming both pairs when a key
    of the file holds another pair than the one asked for)."""
    with h5.open_h5(matches) as f:
        return {i for i, (a, b) in enumerate(pairs) if _pair_in(f, a, b)}


def _pair_in(f, a, b) -> bool:
    try:
        h5.find_pair(f, a, b)
    except h5.PairKeyCollision:
        raise
    except ValueError:
        return False
    return True


def _check_provenance(path: Path, conf_fp: str, overwrite: bool) -> None:
    if overwrite or not path.exists():
        return
    prov = h5.read_provenance(path)
    if prov is not None and prov.get("fingerprint") != conf_fp:
        raise ValueError(
            f"{path} was made with another conf/weights (fingerprint {prov.get('fingerprint')}, "
            f"weights {prov.get('weights')}; this run: {conf_fp}). Rerun with --overwrite to "
            "replace it, or choose another --export_dir / output name.")


def _check_outputs_agree(features: Path, matches: Path, pairs, done: set[int]) -> None:
    """The pairs already in ``matches`` index the keypoints of ``features``: refuse a matches file
    made with another (or a missing) features file instead of skipping its pairs."""
    if not matches.exists():
        return
    with h5.open_h5(matches) as fm:
        has_pairs = bool(done) or len(fm.keys()) > 0
    if not has_pairs:
        return
    hint = ("give the features file it was made with (--features), another --matches / "
            "--export_dir, or --overwrite to recompute both")
    if not features.exists():
        raise ValueError(f"{matches} holds matches that index the keypoints of a features file, "
                         f"but {features} does not exist: {hint}")
    prov_f, prov_m = h5.read_provenance(features) or {}, h5.read_provenance(matches) or {}
    fid_f, fid_m = prov_f.get("features_id"), prov_m.get("features_id")
    if fid_f is not None and fid_m is not None and fid_f != fid_m:
        raise ValueError(f"{matches} was made with another features file than {features} "
                         f"(features id {fid_m}, that file's: {fid_f}): {hint}")
    names = sorted({n for i in done for n in pairs[i]})
    with h5.open_h5(features) as ff:
        lacking = [n for n in names if not h5.has_keypoints(ff, n)]
    if lacking:
        raise ValueError(f"{matches} holds pairs of {len(lacking)} image(s) that have no keypoints "
                         f"in {features} (e.g. {', '.join(lacking[:5])}): {hint}")


def _make_batches(pairs, sizes, batch_size: int) -> list[list[int]]:
    """Deterministic batches: pairs grouped by network sizes (file order within a group)."""
    groups: dict[tuple, list[int]] = {}
    for p, (a, b) in enumerate(pairs):
        groups.setdefault((sizes[a], sizes[b]), []).append(p)
    batches = []
    for key in sorted(groups):
        idx = groups[key]
        batches += [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    return batches


def _finish_commit(journal: Path) -> None:
    """Complete an interrupted final replace (outputs are only ever changed by os.replace of
    fsync-ed temporary files listed, durably, in the journal first)."""
    entries = io.read_json(journal, "commit journal")
    if entries is None:
        if journal.exists():  # empty / torn: the replace never started, the outputs are intact
            journal.unlink()
        return
    valid = isinstance(entries, list) and all(
        isinstance(e, list) and len(e) == 2 and all(isinstance(x, str) for x in e) for e in entries)
    if not valid:
        logger.warning("Ignoring the malformed commit journal %s", journal)
        journal.unlink()
        return
    for tmp, final in entries:
        if Path(tmp).exists():
            io.replace(tmp, final)
    journal.unlink()
    io.fsync_dir(journal.parent)


def _build_matcher(weights, device, model_conf) -> CasPMatcher:
    # The global RNG is seeded (and restored afterwards) so that parameters the weights do not
    # set, e.g. the 1-D parameters of weights="random", are the same in every process: a resumed
    # or distributed run must reproduce the raw matches of an uninterrupted one bit for bit.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return CasPMatcher(weights=weights, device=device, **model_conf)


@contextlib.contextmanager
def _own_outputs(outputs: Sequence[Path], dist: "_Dist"):
    """Rank 0 holds the lock of the output set for the whole run; every rank learns whether it
    got it (a refusal ends all ranks with the same message)."""
    lock = io.OutputLock(outputs, "match_pairs run")
    error = None
    if dist.rank == 0:
        try:
            lock.acquire()
        except (io.OutputsBusyError, OSError) as err:
            error = str(err)
    errors = [e for e in dist.gather(error) if e]
    if errors:
        lock.release()
        raise io.OutputsBusyError(errors[0])
    try:
        yield
    finally:
        lock.release()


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
            extended: pairs already in the matches file are skipped; images that already have
            keypoints in the features file keep them (positions, order, indices) and gain new
            keypoints, appended, where the new matches do not snap to an existing one, so every
            matches file made with that features file stays valid. A matches file that indexes
            another (or a missing) features file is refused.
        features_ref: feature file(s) whose keypoints are kept fixed (localization against a
            mapping; copied bit-identically); other images are queries, kept raw.
        max_kps: keypoint cap per image in mapping mode; None = the conf's, 0 = no cap.
        overwrite: replace outputs (and raw results) made with another conf or weights.
        weights: CasP weights (None = shipped default, a path, a name, or "random" for tests).
    Keypoints are original-image pixels with pixel centres at integers (hloc convention).
    One run at a time owns an output set: a second run on the same features or matches file is
    refused while the first one runs.
    """
    conf = merge(default_conf, conf)
    pairs, image_dir = Path(pairs), Path(image_dir)
    if max_kps is None:
        max_kps = conf["max_kps"]
    max_kps = None if not max_kps else int(max_kps)
    if features is None:
        if export_dir is None:
            raise ValueError("Give export_dir, or both features and matches paths")
        features = Path(export_dir) / f"feats_{conf['output']}.h5"
    if matches is None:
        if export_dir is None:
            raise ValueError("Give export_dir or an explicit matches path")
        matches = Path(export_dir) / f"{conf['output']}_{pairs.stem}.h5"
    features, matches = Path(features), Path(matches)
    if features.absolute() == matches.absolute():
        raise ValueError(f"The features and matches outputs must be different files: {features}")
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image directory does not exist: {image_dir}")
    pair_list = parse_pairs(pairs)
    check_pair_keys(pair_list, pairs)
    raw_dir = matches.parent / (matches.name + ".raw")
    journal = raw_dir / "commit.json"

    dist = _Dist()
    try:
        with _own_outputs([features, matches], dist):
            if dist.rank == 0:
                _finish_commit(journal)
            dist.barrier()
            out = _run(conf, pair_list, pairs, image_dir, features, matches, features_ref,
                       max_kps, overwrite, weights, raw_dir, journal, dist)
            if dist.rank == 0:
                absent = [str(p) for p in out if not p.exists()]
                if absent:  # never report an output that is not there
                    raise RuntimeError(f"Internal error: output(s) {', '.join(absent)} missing "
                                       "after the run")
            return out
    finally:
        dist.close()


def _run(conf, pair_list, pairs_path, image_dir, features, matches, features_ref, max_kps,
         overwrite, weights, raw_dir, journal, dist: _Dist) -> tuple[Path, Path]:
    done_pairs = set() if overwrite or not matches.exists() else _existing_pairs(matches, pair_list)
    if not overwrite:
        _check_outputs_agree(features, matches, pair_list, done_pairs)
    todo = [p for i, p in enumerate(pair_list) if i not in done_pairs]
    if done_pairs:
        logger.info("%d of %d pairs are already in %s", len(done_pairs), len(pair_list), matches)
    names = sorted({n for p in todo for n in p})
    sizes = _check_images(names, image_dir, dist, int(conf["num_workers"])) if todo else {}

    cpu.configure_main_threads(conf["num_threads"])
    matcher = _build_matcher(weights, dist.device(), conf["model"])
    results_conf = {k: v for k, v in conf.items() if k not in _RUNTIME_KEYS}
    conf_fp = fingerprint({"matcher": matcher.fingerprint, "merge": conf["merge"],
                           "max_kps": max_kps})
    _check_provenance(features, conf_fp, overwrite)
    _check_provenance(matches, conf_fp, overwrite)
    if not todo:
        logger.info("Nothing to match: all pairs are in %s", matches)
        if dist.rank == 0 and raw_dir.exists() and not conf["keep_raw"]:
            shutil.rmtree(raw_dir, ignore_errors=True)
        return features, matches

    existing = features if features.exists() and not overwrite else None
    # Fixed keypoints: the references' (never change); grown: the output file's (keep theirs,
    # gain new ones where new matches do not snap to them).
    fixed = _read_features(_ref_paths(features_ref), set(names))
    grown = _read_features([existing], set(names) - set(fixed)) if existing else {}
    has_kps = set(fixed) | set(grown)
    # Feed an image with keypoints first (CasP's lattice side), else keep the file order.
    records_order = [(b, a) if (b in has_kps and a not in has_kps) else (a, b) for a, b in todo]
    swapped = [o != p for o, p in zip(records_order, todo)]
    net = {n: network_size(*sizes[n], matcher.conf["resize_max"],
                           resize_force=matcher.conf["resize_force"]) for n in names}
    bad = [f"{n} ({sizes[n][0]}x{sizes[n][1]} -> {net[n][0]}x{net[n][1]})" for n in names
           if not fits_network(net[n], matcher.model.max_side)]
    if bad:
        raise ValueError(f"{len(bad)} image(s) cannot be fed to CasP at resize_max="
                         f"{matcher.conf['resize_max']} (each network side must be in "
                         f"[{MIN_NETWORK_SIDE}, "
                         f"{matcher.model.max_side}]): " + ", ".join(bad[:20]))
    batches = _make_batches(records_order, net, int(conf["batch_size"]))

    store = RawStore(raw_dir, matcher.fingerprint,
                     {"weights": matcher.weights_id, "model": matcher.conf},
                     overwrite=overwrite and dist.rank == 0) if dist.rank == 0 else None
    dist.barrier()
    if store is None:
        store = RawStore(raw_dir, matcher.fingerprint)
    index = store.index()
    mine = [b for k, b in enumerate(batches) if k % dist.world == dist.rank
            and not all(records_order[p] in index for p in b)]
    n_pairs = sum(len(b) for b in mine)
    logger.info("Rank %d/%d: matching %d pairs in %d batches (%d pairs done before)", dist.rank,
                dist.world, n_pairs, len(mine), sum(records_order[p] in index for p in
                                                      range(len(records_order))))
    if mine:
        _match(matcher, store, mine, records_order, image_dir, int(conf["num_workers"]), dist)
    del matcher
    dist.barrier()
    if dist.rank != 0:
        return features, matches

    index = store.index()
    missing = [p for p in records_order if p not in index]
    if missing:
        raise RuntimeError(f"{len(missing)} pairs have no raw results in {raw_dir} (a process "
                           "died?); rerun the same command to finish them")
    prov_f = (h5.read_provenance(existing) or {}) if existing is not None else {}
    features_id = prov_f.get("features_id") or hashlib.sha256(
        json.dumps([conf_fp, records_order]).encode()).hexdigest()[:16]
    meta = io.read_json(raw_dir / "meta.json", "raw store meta") or {}
    provenance = {"fingerprint": conf_fp, "matcher_fingerprint": store.fingerprint,
                  "weights": meta.get("weights"), "features_id": features_id,
                  "conf": results_conf, "max_kps": max_kps, "casp_hloc": __version__}
    _merge_outputs(index, records_order, swapped, todo, sizes, fixed, grown, features, matches,
                   conf, max_kps, provenance, existing, overwrite, journal, raw_dir)
    if not conf["keep_raw"]:
        shutil.rmtree(raw_dir, ignore_errors=True)
    return features, matches


def _match(matcher, store: RawStore, batches, records_order, image_dir, num_workers, dist):
    dataset = _BatchDataset(batches, records_order, image_dir, _preparer(matcher))
    start = time.time()
    count = 0
    store.open_writer(dist.rank)
    try:
        bar = tqdm(_loader(dataset, num_workers), total=len(batches), desc="match pairs",
                   disable=dist.rank != 0, mininterval=2)
        for items in bar:
            results = matcher.match_prepared([it[1:] for it in items])
            for (p, _, s0, _, s1), res in zip(items, results):
                a, b = records_order[p]
                store.append(a, b, res["keypoints0"], res["keypoints1"], res["scores"], s0, s1)
            store.commit()  # the batch is durable: a kill now loses nothing of it
            count += len(items)
    finally:
        store.close()
    elapsed = time.time() - start
    logger.info("Rank %d: matched %d pairs in %.1f s (%.2f pairs/s)", dist.rank, count, elapsed,
                count / max(elapsed, 1e-9))


_IDS_PREFIX = "casp_ids_"


def _space_needed(records_order, index, fixed, grown, copies: Sequence[Path]) -> int:
    """Upper estimate of the bytes the merge writes: copies of the outputs it extends, the
    keypoint-id spill file, new keypoints and the (gzip-compressed) matches0 of every pair."""
    num_obs: dict[str, int] = {}
    total = 0
    for a, b in records_order:
        m = index[(a, b)].num_matches
        total += m
        num_obs[a] = num_obs.get(a, 0) + m
        num_obs[b] = num_obs.get(b, 0) + m
    kps = {n: (len(fixed[n][0]) if n in fixed else
               len(grown[n][0]) + num_obs[n] if n in grown else num_obs[n]) for n in num_obs}
    need = sum(p.stat().st_size for p in copies if p.exists())
    need += 8 * total                                  # ids spill file (int32 per side)
    need += 12 * sum(kps[n] for n in num_obs if n not in fixed)  # keypoints + scores
    need += sum(kps[a] for a, _ in records_order)      # matches0 + scores0, ~8x compressed
    need += 4096 * (len(records_order) + len(num_obs))  # groups, attributes, metadata
    return need


def _merge_outputs(index, records_order, swapped, todo, sizes, fixed, grown, features, matches,
                   conf, max_kps, provenance, existing, overwrite, journal, raw_dir):
    tmp_f = features.with_name(features.name + ".tmp")
    tmp_m = matches.with_name(matches.name + ".tmp")
    for stale in raw_dir.glob(_IDS_PREFIX + "*.bin"):  # left by a merge that was killed
        stale.unlink()
    copies = [final for final in (features, matches) if final.exists() and not overwrite]
    need = _space_needed(records_order, index, fixed, grown, copies)
    free = io.free_bytes(matches.parent)
    if features.parent != matches.parent:
        free = min(free, io.free_bytes(features.parent))
    if free < need:
        raise OSError(f"Not enough free space to write {features} and {matches}: the merge needs "
                      f"about {io.human_bytes(need)}, {io.human_bytes(free)} available in "
                      f"{matches.parent}. Free some space and rerun (the raw matches in "
                      f"{raw_dir} are kept, nothing is recomputed).")
    recs = [mk.PairRecord(a, b, index[(a, b)].num_matches, s)
            for (a, b), s in zip(records_order, swapped)]
    refs = [index[k] for k in records_order]
    scales = {}
    for (a, b), ref in zip(records_order, refs):
        scales.setdefault(a, ref.scale0)
        scales.setdefault(b, ref.scale1)
    reader = RawReader()
    current = [tmp_f]
    try:
        for tmp, final in ((tmp_f, features), (tmp_m, matches)):
            current[0] = tmp
            tmp.unlink(missing_ok=True)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final in copies:
                shutil.copyfile(final, tmp)  # extend a copy: the original stays intact
        with h5py.File(tmp_f, "a", libver="latest") as ff, \
                h5py.File(tmp_m, "a", libver="latest") as fm:
            def read_side(p, side):
                kp0, kp1, sc = reader.read(refs[p])
                return (kp0 if side == 0 else kp1), sc

            def write_features(name, kpts, kp_scores):
                current[0] = tmp_f
                if name in fixed:
                    if name in ff:
                        return  # already in the (copied) output file, untouched
                    kpts, kp_scores, size = fixed[name]
                    size = size or sizes[name]
                elif name in grown:
                    if len(kpts) == len(grown[name][0]):
                        return  # nothing new: the copied group stays as it is
                    size = grown[name][2] or sizes[name]
                else:
                    size = sizes[name]
                if kp_scores is None:
                    kp_scores = np.ones(len(kpts), np.float32)
                h5.write_features(ff, name, kpts, kp_scores, size)

            def write_matches(a, b, m0, s0):
                current[0] = tmp_m
                h5.write_matches(fm, a, b, m0, s0)

            stats = mk.merge(recs, read_side, scales, write_features, write_matches,
                             conf=conf["merge"], max_kps=max_kps,
                             fixed={n: v[0] for n, v in fixed.items()} if fixed else None,
                             extend={n: v[:2] for n, v in grown.items()} if grown else None,
                             tmp_dir=raw_dir)
            current[0] = tmp_m
            if matches in copies:  # pairs stored before whose first image gained keypoints
                _pad_grown(fm, grown, stats["keypoints"])
            current[0] = tmp_f
            h5.write_provenance(ff, provenance)
            h5.write_provenance(fm, provenance)
        io.fsync_file(tmp_f)
        io.fsync_file(tmp_m)
    except (OSError, RuntimeError) as err:
        tmp_f.unlink(missing_ok=True)
        tmp_m.unlink(missing_ok=True)
        code = getattr(err, "errno", None)
        detail = os.strerror(code) if code else str(err).split("\n")[0].split(" (")[0]
        raise OSError(f"Writing {current[0]} failed: {detail} "
                      f"({io.human_bytes(io.free_bytes(matches.parent))} free in {matches.parent}, "
                      f"about {io.human_bytes(need)} needed). The outputs are unchanged; the raw "
                      f"matches in {raw_dir} are kept: fix the cause and rerun.") from err
    finally:
        reader.close()
    io.write_json(journal, [[str(tmp_f), str(features)], [str(tmp_m), str(matches)]])
    _finish_commit(journal)
    kps = np.array(list(stats["keypoints"].values()))
    logger.info("Wrote %s (%d images, %.0f keypoints/image) and %s (%d pairs, %d matches, %.0f "
                "per pair).", features, len(kps), kps.mean() if len(kps) else 0, matches,
                len(todo), stats["matches"], stats["matches"] / max(len(todo), 1))


def _pad_grown(fm, grown, num_kps) -> None:
    """Keep ``matches0`` full length for the pairs of the extended matches file that this run did
    not write, where their first image gained keypoints."""
    flat = {name.replace("/", "-"): name for name in grown
            if num_kps.get(name, 0) > len(grown[name][0])}
    for top, name in flat.items():
        if top not in fm or not isinstance(fm[top], h5py.Group):
            continue
        for sub in list(fm[top].keys()):
            key = f"{top}/{sub}"
            if h5.MATCHES0 in fm[key]:
                h5.pad_matches(fm, key, num_kps[name])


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
                        help="replace outputs made with another conf/weights")
    parser.add_argument("overrides", nargs="*", help="conf overrides key.sub=value")
    return parser


def cli(argv=None) -> tuple[Path, Path]:
    args = vars(parse_args(build_parser(), argv))
    conf = merge(confs[args.pop("conf")], parse_overrides(args.pop("overrides")))
    refs = args.pop("features_ref")
    return main(conf, features_ref=refs[0] if refs and len(refs) == 1 else refs, **args)


def _cli_main(argv) -> tuple[Path, Path]:
    feats, matches_path = cli(argv)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"features: {feats}\nmatches:  {matches_path}")
    return feats, matches_path


if __name__ == "__main__":
    run_cli_main(_cli_main)
