"""The encoder-cache plan of match_pairs' first stage: which pairs run together, in which order,
and when each image is encoded and dropped (pure Python, no torch).

CasP's encoders see one image at a time; only the later stages see the pair. With the encoder
cache on (``encoder_cache_mb`` > 0), :mod:`casp_hloc.match_raw` encodes an image once and keeps its
features while pairs that contain it are matched. This module makes that pay:

1. :func:`reuse_order` orders the pairs so that an image's pairs run while it is cached: a pair
   whose two images are cached first, else the image that completes the most pairs with the
   cached ones (a query's database images, a new view of an exhaustive set), else the next pair
   in file order; when the cache is full, the cached image with the fewest pairs left goes.
2. :func:`batches_in_order` cuts that order into batches of pairs whose network sizes agree;
   :func:`plan_batches` keeps the file order instead when it needs fewer encodings.
3. :func:`shard` gives each torchrun rank a contiguous run of batches (pairs sharing images stay
   on one rank).
4. :func:`plan_steps` simulates the cache over the batches under the byte budget: before a batch,
   the cached images needed latest (or never again) are dropped until its new images fit
   (Belady's rule: the plan knows the future); after it, the images no later batch uses go.

Everything is a function of the pairs, the sizes and the budget, so every rank and every rerun
plans the same.
"""
from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass
from typing import Callable, Hashable, Mapping, Sequence

Pair = tuple[str, str]


@dataclass(frozen=True)
class Step:
    """One batch of the plan, with the cache work around it."""
    pairs: tuple[int, ...]      # indices into the pair list; equal network sizes
    drop: tuple[str, ...]       # cached images dropped before it (to make room)
    encode: tuple[str, ...]     # images encoded before it (not in the cache)
    release: tuple[str, ...]    # images dropped after it (no later step uses them)


def reuse_order(pairs: Sequence[Pair], capacity: int) -> list[int]:
    """Indices of ``pairs`` in an order that reuses images cached at most ``capacity`` at once
    (see the module doc); deterministic (ties go to file order)."""
    return _ReuseOrder(pairs, max(2, int(capacity))).run()


class _ReuseOrder:
    def __init__(self, pairs: Sequence[Pair], capacity: int):
        self.pairs, self.capacity = pairs, capacity
        self.adj: dict[str, list[int]] = {}
        for p, (a, b) in enumerate(pairs):
            self.adj.setdefault(a, []).append(p)
            if b != a:
                self.adj.setdefault(b, []).append(p)
        self.first = {name: k for k, name in enumerate(self.adj)}  # file order of images
        self.left = {name: len(ps) for name, ps in self.adj.items()}  # pairs not yet ordered
        self.done = [False] * len(pairs)
        self.cached: set[str] = set()
        self.links = dict.fromkeys(self.adj, 0)  # uncached image: pairs left with cached ones
        self.heap: list[tuple[int, int, str]] = []
        self.ready: deque[int] = deque()
        self.order: list[int] = []

    def other(self, p: int, name: str) -> str:
        a, b = self.pairs[p]
        return b if a == name else a

    def run(self) -> list[int]:
        fresh = 0
        while len(self.order) < len(self.pairs):
            while self.ready:
                self.take(self.ready.popleft())
            if len(self.order) == len(self.pairs):
                break
            best = self.best_candidate()
            if best is not None:
                self.add(best, pinned=())
                continue
            while self.done[fresh]:
                fresh += 1
            a, b = self.pairs[fresh]
            for name in (a, b):
                if name not in self.cached:
                    self.add(name, pinned=(a, b))
        return self.order

    def take(self, p: int) -> None:
        if self.done[p]:
            return
        self.done[p] = True
        self.order.append(p)
        for name in set(self.pairs[p]):
            self.left[name] -= 1

    def best_candidate(self) -> str | None:
        """The uncached image with the most pairs left to cached images (None: none has any)."""
        while self.heap:
            neg, _, name = self.heap[0]
            if name in self.cached or self.links[name] != -neg or neg == 0:
                heapq.heappop(self.heap)
                continue
            return name
        return None

    def add(self, name: str, pinned: tuple[str, ...]) -> None:
        if len(self.cached) >= self.capacity:
            self.evict(name, pinned)
        self.cached.add(name)
        for p in self.adj[name]:
            if self.done[p]:
                continue
            u = self.other(p, name)
            if u in self.cached:
                self.ready.append(p)
            else:
                self.links[u] += 1
                heapq.heappush(self.heap, (-self.links[u], self.first[u], u))

    def evict(self, incoming: str, pinned: tuple[str, ...]) -> None:
        """Drop the cached image with the fewest pairs left, sparing the partners of
        ``incoming`` (their pairs with it are about to run) while others remain."""
        partners = {self.other(p, incoming) for p in self.adj[incoming] if not self.done[p]}
        pool = [n for n in self.cached if n not in pinned]
        spared = [n for n in pool if n not in partners] or pool
        victim = min(spared, key=lambda n: (self.left[n], self.first[n]))
        self.cached.discard(victim)
        for p in self.adj[victim]:
            if not self.done[p]:
                u = self.other(p, victim)
                if u not in self.cached:
                    self.links[u] -= 1
                    heapq.heappush(self.heap, (-self.links[u], self.first[u], u))


def batches_in_order(order: Sequence[int], size_key: Callable[[int], Hashable],
                     batch_size: int, window: int = 4) -> list[list[int]]:
    """Cut ``order`` into batches of up to ``batch_size`` pairs of equal ``size_key``: a batch
    starts at the first pair not yet taken and gathers the same-size pairs among the next
    ``window * batch_size`` ones (the order barely moves)."""
    taken = [False] * len(order)
    batches: list[list[int]] = []
    reach = max(1, window * batch_size)
    for i, p in enumerate(order):
        if taken[i]:
            continue
        key, batch = size_key(p), [p]
        taken[i] = True
        for j in range(i + 1, min(len(order), i + 1 + reach)):
            if len(batch) >= batch_size:
                break
            if not taken[j] and size_key(order[j]) == key:
                batch.append(order[j])
                taken[j] = True
        batches.append(batch)
    return batches


def shard(batches: Sequence[list[int]], world: int, rank: int) -> list[list[int]]:
    """Rank ``rank``'s contiguous run of ``batches`` (about 1/``world`` of the pairs each), so
    that the pairs sharing images in the reuse order stay on one rank."""
    total = sum(len(b) for b in batches)
    mine, seen = [], 0
    for batch in batches:
        # a batch belongs to the rank whose share holds its first pair
        if seen * world // max(total, 1) == rank:
            mine.append(batch)
        seen += len(batch)
    return mine


def plan_steps(batches: Sequence[Sequence[int]], pairs: Sequence[Pair],
               cost: Mapping[str, int], budget: int) -> list[Step]:
    """The cache work of running ``batches`` in order with at most ``budget`` bytes of cached
    features (``cost``: bytes of one image's features). A batch whose own images exceed the
    budget still runs (they are its working set, dropped after it)."""
    uses: dict[str, deque[int]] = {}
    for t, batch in enumerate(batches):
        for name in _images(batch, pairs):
            uses.setdefault(name, deque()).append(t)
    cached: dict[str, int] = {}
    used, steps = 0, []
    for t, batch in enumerate(batches):
        need = _images(batch, pairs)
        for name in need:
            uses[name].popleft()  # this use; what remains are later ones
        new = [n for n in need if n not in cached]
        room = sum(cost[n] for n in new)
        drop = []
        victims = sorted((n for n in cached if n not in need),
                         key=lambda n: (-(uses[n][0] if uses[n] else len(batches)), n))
        for name in victims:
            if used + room <= budget:
                break
            drop.append(name)
            used -= cached.pop(name)
        for name in new:
            cached[name] = cost[name]
        used += room
        release = [n for n in need if not uses[n]]
        for name in release:
            used -= cached.pop(name)
        steps.append(Step(tuple(batch), tuple(drop), tuple(new), tuple(release)))
    return steps


def plan_batches(pairs: Sequence[Pair], size_key: Callable[[int], Hashable], batch_size: int,
                 cost: Mapping[str, int], budget: int) -> list[list[int]]:
    """The batches of ``pairs`` that need the fewest encodings under ``budget``: those of
    :func:`reuse_order`, or of the file order when it does better (a pairs file sorted along a
    sequence already is a good order); ties go to the reuse order."""
    capacity = budget // max(max(cost.values(), default=1), 1)
    candidates = [batches_in_order(reuse_order(pairs, capacity), size_key, batch_size),
                  batches_in_order(range(len(pairs)), size_key, batch_size)]
    return min(candidates, key=lambda b: encodes(plan_steps(b, pairs, cost, budget)))


def _images(batch: Sequence[int], pairs: Sequence[Pair]) -> list[str]:
    """The images of a batch, each once, in order of appearance."""
    return list(dict.fromkeys(n for p in batch for n in pairs[p]))


def encodes(steps: Sequence[Step]) -> int:
    """How many image encodings a plan makes."""
    return sum(len(s.encode) for s in steps)
