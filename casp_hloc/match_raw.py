"""Stage 1 of match_pairs: pairs -> raw store (:mod:`casp_hloc.utils.raw_matches`).

Images are checked (every one exists and decodes; all problems listed before any matching) and
their network sizes checked against CasP's limits; pairs are matched in deterministic batches of
pairs whose network sizes agree, decoded and resized by DataLoader workers while the model runs.
Each batch is appended to the raw store and fsync'ed, so a rerun skips the finished batches.
Under torchrun every rank matches its share of the batches into its own log of the store.

With the encoder cache on (``encoder_cache_mb`` > 0, the default) each image is decoded and
encoded once and its features kept while its pairs run, in the order and under the budget that
:mod:`casp_hloc.match_plan` plans (each rank takes a contiguous run of that order); with 0 every
batch runs the whole pair forward on its images (the path before the cache).
"""
from __future__ import annotations

import hashlib
import logging
import time
from pathlib import Path
from typing import Sequence

import torch
from tqdm import tqdm

from . import match_plan
from .match_job import MatchJob, Pair
from .matchers import CasPMatcher
from .matchers.casp import Preprocessor
from .matchers.feature_cache import FeatureCache
from .utils.distributed import Dist
from .utils.image import read_image
from .utils.parsers import shown
from .utils.raw_matches import RawStore
from .utils.workers import iterate

logger = logging.getLogger("casp_hloc")

_PRELOAD = (__name__,)  # the workers unpickle the datasets of this module


class _SizeDataset(torch.utils.data.Dataset):
    """Decodes each image once: (name, (width, height, SHA-1 of the file)) or (name, error
    message); the digest is computed here, in the workers that read the file anyway."""

    def __init__(self, names: Sequence[str], image_dir: Path):
        self.names, self.image_dir = list(names), image_dir

    def __len__(self):
        return len(self.names)

    def __getitem__(self, i):
        name = self.names[i]
        try:
            image = read_image(self.image_dir / name, grayscale=True)
            digest = hashlib.sha1((self.image_dir / name).read_bytes()).hexdigest()
        except (OSError, ValueError) as err:
            return name, str(err)
        return name, (int(image.shape[1]), int(image.shape[0]), digest)


class _BatchDataset(torch.utils.data.Dataset):
    """One item = one batch of pairs, decoded and resized for the network (workers)."""

    def __init__(self, batches: list[list[int]], pairs: Sequence[Pair], image_dir: Path,
                 prepare: Preprocessor):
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


class _StepDataset(torch.utils.data.Dataset):
    """One item = the images a plan step encodes, decoded and resized (workers):
    (step index, [(name, network input, scale), ...])."""

    def __init__(self, steps: Sequence[match_plan.Step], image_dir: Path, prepare: Preprocessor):
        self.steps, self.image_dir, self.prepare = steps, image_dir, prepare

    def __len__(self):
        return len(self.steps)

    def __getitem__(self, t):
        return t, [(name, *self.prepare(read_image(self.image_dir / name, grayscale=True), name))
                   for name in self.steps[t].encode]


def check_images(names: Sequence[str], image_dir: Path, dist: Dist, num_workers: int
                 ) -> tuple[dict[str, tuple[int, int]], dict[str, str]]:
    """(width, height) and the file's SHA-1 (hex) of every image of ``names`` (each rank decodes
    its share; the digest is recorded with the keypoints, so that an image replaced under its
    name is noticed when outputs are extended); raises listing the missing images, then the
    unreadable ones."""
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        shown_names = "\n  ".join(shown(n) for n in missing[:50]) + ("\n  ..." if len(missing) > 50 else "")
        raise FileNotFoundError(f"{len(missing)} image(s) of the pairs are missing in "
                                f"{image_dir}:\n  {shown_names}")
    mine = list(names)[dist.rank::dist.world]
    found = {}
    for name, value in tqdm(iterate(_SizeDataset(mine, image_dir), num_workers, _PRELOAD),
                            total=len(mine), desc="check images", unit="image",
                            disable=dist.rank != 0, mininterval=2):
        found[name] = value
    merged: dict = {}
    for part in dist.gather(found):
        merged.update(part)
    bad = {n: v for n, v in merged.items() if isinstance(v, str)}
    if bad:
        raise ValueError(f"{len(bad)} image(s) cannot be read:\n  " +
                         "\n  ".join(f"{v}" for v in list(bad.values())[:50]))
    return ({n: tuple(merged[n][:2]) for n in names}, {n: merged[n][2] for n in names})


def make_batches(pairs: Sequence[Pair], sizes, batch_size: int) -> list[list[int]]:
    """Deterministic batches: pairs grouped by network sizes (file order within a group)."""
    groups: dict[tuple, list[int]] = {}
    for p, (a, b) in enumerate(pairs):
        groups.setdefault((sizes[a], sizes[b]), []).append(p)
    batches = []
    for key in sorted(groups):
        idx = groups[key]
        batches += [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    return batches


def open_store(job: MatchJob, matcher: CasPMatcher) -> RawStore:
    """The raw store of this matcher: rank 0 creates (or clears) it, then every rank opens it."""
    dist = job.dist
    store = RawStore(job.raw_dir, matcher.fingerprint,
                     {"weights": matcher.weights_id, "model": matcher.conf},
                     overwrite=job.overwrite and dist.rank == 0) if dist.rank == 0 else None
    dist.barrier()
    if store is None:
        store = RawStore(job.raw_dir, matcher.fingerprint)
    return store


def cache_budget(conf) -> int:
    """The encoder cache's budget in bytes (``encoder_cache_mb``; 0 = off)."""
    return int(float(conf.get("encoder_cache_mb", 0)) * 2 ** 20)


def reuse_batches(pairs: Sequence[Pair], net: dict, batch_size: int, matcher: CasPMatcher,
                  budget: int) -> list[list[int]]:
    """Batches of ``pairs`` for the encoder cache: the reuse order, or the file order when it
    needs fewer encodings (:func:`casp_hloc.match_plan.plan_batches`)."""
    cost = {n: matcher.feature_bytes(net[n]) for p in pairs for n in p}
    return match_plan.plan_batches(pairs, lambda p: (net[pairs[p][0]], net[pairs[p][1]]),
                                   batch_size, cost, budget)


def match(job: MatchJob, matcher: CasPMatcher) -> RawStore:
    """Match this rank's batches of ``job.fed`` that the raw store lacks; returns the store."""
    net = matcher.preprocessor.check_sizes(job.sizes)
    budget = cache_budget(job.conf)
    dist = job.dist
    if budget > 0:
        batches = reuse_batches(job.fed, net, int(job.conf["batch_size"]), matcher, budget)
        shard = match_plan.shard(batches, dist.world, dist.rank)
    else:
        batches = make_batches(job.fed, net, int(job.conf["batch_size"]))
        shard = [b for k, b in enumerate(batches) if k % dist.world == dist.rank]
    store = open_store(job, matcher)
    index = store.index()
    mine = [b for b in shard if not all(job.fed[p] in index for p in b)]
    n_pairs = sum(len(b) for b in mine)
    logger.info("Rank %d/%d: matching %d pairs in %d batches (%d pairs done before)", dist.rank,
                dist.world, n_pairs, len(mine), sum(pair in index for pair in job.fed))
    if mine and budget > 0:
        match_batches_cached(job, matcher, store, mine, net, budget)
    elif mine:
        match_batches(job, matcher, store, mine)
    return store


class _Commits:
    """Appends each batch's raw results to this rank's log of the store and makes it durable,
    with progress counted in pairs; ``report`` logs the rate once every batch is done."""

    def __init__(self, store: RawStore, rank: int, total: int):
        self.store, self.rank, self.count, self.start = store, rank, 0, time.time()
        store.open_writer(rank)
        self.bar = tqdm(total=total, desc="match pairs", unit="pair", disable=rank != 0,
                        mininterval=2)

    def batch(self, pairs: Sequence[Pair], results: Sequence[dict], scales: Sequence) -> None:
        for (a, b), res, (s0, s1) in zip(pairs, results, scales):
            self.store.append(a, b, res["keypoints0"], res["keypoints1"], res["scores"], s0, s1)
        self.store.commit()  # the batch is durable: a kill now loses nothing of it
        self.count += len(pairs)
        self.bar.update(len(pairs))

    def close(self) -> None:
        self.bar.close()
        self.store.close()

    def report(self, extra: str = "") -> None:
        elapsed = time.time() - self.start
        logger.info("Rank %d: matched %d pairs in %.1f s (%.2f pairs/s)%s", self.rank, self.count,
                    elapsed, self.count / max(elapsed, 1e-9), extra)


def match_batches_cached(job: MatchJob, matcher: CasPMatcher, store: RawStore,
                         batches: list[list[int]], net: dict, budget: int) -> None:
    """``batches`` with each image encoded once while its pairs run (the plan's drops keep the
    cached features within ``budget`` bytes), one durable commit per batch."""
    names = {n for b in batches for p in b for n in job.fed[p]}
    steps = match_plan.plan_steps(batches, job.fed,
                                  {n: matcher.feature_bytes(net[n]) for n in names}, budget)
    cache, scales = FeatureCache(), {}
    commits = _Commits(store, job.dist.rank, sum(len(b) for b in batches))
    try:
        for t, decoded in iterate(_StepDataset(steps, job.image_dir, matcher.preprocessor),
                                  int(job.conf["num_workers"]), _PRELOAD):
            step = steps[t]
            for name in step.drop:
                cache.drop(matcher, name, net[name])
            for name, image, scale in decoded:
                cache.put(matcher, name, net[name], matcher.encode_prepared(image))
                scales[name] = scale
            pairs = [job.fed[p] for p in step.pairs]
            feats = {n: cache.get(matcher, n, net[n]) for pair in pairs for n in pair}
            if any(f is None for f in feats.values()):
                raise RuntimeError(f"Internal error: the encoder cache plan lost an image of step {t}")
            results = matcher.match_encoded([(feats[a], scales[a], feats[b], scales[b])
                                             for a, b in pairs])
            commits.batch(pairs, results, [(scales[a], scales[b]) for a, b in pairs])
            for name in step.release:
                cache.drop(matcher, name, net[name])
    finally:
        commits.close()
    commits.report(f"; {len(names)} images encoded {match_plan.encodes(steps)} times, encoder "
                   f"cache peak {cache.peak_bytes / 2 ** 20:.0f} MB of {budget / 2 ** 20:.0f}")


def match_batches(job: MatchJob, matcher: CasPMatcher, store: RawStore,
                  batches: list[list[int]]) -> None:
    """Run the network over ``batches`` (indices into ``job.fed``), one durable commit each."""
    dataset = _BatchDataset(batches, job.fed, job.image_dir, matcher.preprocessor)
    commits = _Commits(store, job.dist.rank, sum(len(b) for b in batches))
    try:
        for items in iterate(dataset, int(job.conf["num_workers"]), _PRELOAD):
            results = matcher.match_prepared([it[1:] for it in items])
            commits.batch([job.fed[it[0]] for it in items], results,
                          [(it[2], it[4]) for it in items])
    finally:
        commits.close()
    commits.report()
