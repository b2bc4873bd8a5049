"""casp_hloc.match_plan: reuse order, batches, shards and the cache plan (pure Python)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from casp_hloc.match_plan import (batches_in_order, encodes, plan_steps, reuse_order, shard)


def exhaustive(n: int) -> list[tuple[str, str]]:
    return [(f"i{a}", f"i{b}") for a, b in itertools.combinations(range(n), 2)]


def retrieval(num_queries: int, num_db: int, k: int, seed: int = 0) -> list[tuple[str, str]]:
    """Queries that retrieve k database images from overlapping windows (like a street)."""
    rng = np.random.default_rng(seed)
    pairs = []
    for q in range(num_queries):
        centre = q * num_db // num_queries
        window = [(centre + d) % num_db for d in range(-k, k + 1)]
        for d in sorted(rng.choice(window, size=k, replace=False)):
            pairs.append((f"q{q}", f"db{d}"))
    rng.shuffle(pairs)  # file order not grouped by query
    return [tuple(p) for p in pairs]


def simulate(steps, pairs, cost):
    """Run a plan against a cache; returns (peak bytes, largest single-step working set).
    Fails if a pair's image is not cached when its step runs, or a drop names a missing one."""
    cached, peak, working = {}, 0, 0
    for s in steps:
        for n in s.drop:
            assert n in cached, f"drop of an image not cached: {n}"
            del cached[n]
        for n in s.encode:
            assert n not in cached, f"encode of a cached image: {n}"
            cached[n] = cost[n]
        peak = max(peak, sum(cached.values()))
        need = {n for p in s.pairs for n in pairs[p]}
        assert need <= set(cached), "a pair ran without its features"
        working = max(working, sum(cost[n] for n in need))
        for n in s.release:
            del cached[n]
    assert not cached, "features left in the cache after the last step"
    return peak, working


def test_order_is_a_deterministic_permutation():
    pairs = retrieval(12, 30, 5)
    order = reuse_order(pairs, capacity=6)
    assert sorted(order) == list(range(len(pairs)))
    assert order == reuse_order(pairs, capacity=6)


@pytest.mark.parametrize("n", [2, 5, 10])
def test_exhaustive_pairs_encode_each_image_once_when_all_fit(n):
    pairs = exhaustive(n)
    batches = batches_in_order(reuse_order(pairs, n), lambda p: "size", 4)
    cost = {f"i{k}": 10 for k in range(n)}
    steps = plan_steps(batches, pairs, cost, budget=10 * n)
    assert encodes(steps) == n
    assert simulate(steps, pairs, cost)[0] <= 10 * n


def test_retrieval_order_reuses_database_images_a_file_order_would_not():
    pairs = retrieval(40, 60, 6)
    cost = {n: 1 for p in pairs for n in p}
    budget = 10  # 10 images' features at once
    file_order = plan_steps([[p] for p in range(len(pairs))], pairs, cost, budget)
    reuse = plan_steps([[p] for p in reuse_order(pairs, budget)], pairs, cost, budget)
    assert simulate(reuse, pairs, cost)[0] <= budget
    # each query is encoded once in the reuse order, and database images mostly once too
    assert encodes(reuse) < 0.75 * encodes(file_order)
    assert encodes(reuse) <= len(cost) * 1.5


def test_budget_holds_and_dropped_images_are_encoded_again():
    pairs = exhaustive(8)
    cost = {f"i{k}": 3 for k in range(8)}
    order = reuse_order(pairs, 3)
    steps = plan_steps([[p] for p in order], pairs, cost, budget=9)
    peak, working = simulate(steps, pairs, cost)
    assert peak <= 9
    assert encodes(steps) > 8  # three at a time cannot hold 8 images: some come back
    dropped = [n for s in steps for n in s.drop]
    assert dropped and all(any(n in s.encode for s in steps[i + 1:])
                           for i, s in enumerate(steps) for n in s.drop)


def test_a_batch_larger_than_the_budget_still_runs():
    pairs = exhaustive(4)
    cost = {f"i{k}": 100 for k in range(4)}
    steps = plan_steps([[0, 1, 2]], pairs[:3], cost, budget=50)
    peak, working = simulate(steps, pairs[:3], cost)
    assert peak == working == 400  # i0..i3
    assert steps[0].release == steps[0].encode  # nothing is kept beyond the batch


def test_plan_is_optimal_on_a_known_sequence():
    # pairs (a,b) (c,d) (a,c) (b,d) with room for two images: the plan keeps what is used next
    pairs = [("a", "b"), ("c", "d"), ("a", "c"), ("b", "d")]
    cost = dict.fromkeys("abcd", 1)
    steps = plan_steps([[0], [1], [2], [3]], pairs, cost, budget=2)
    simulate(steps, pairs, cost)
    # after (a,b) nothing can be kept for (c,d); after (c,d) c is needed next, d later
    assert [s.encode for s in steps] == [("a", "b"), ("c", "d"), ("a",), ("b", "d")]
    assert encodes(steps) == 7


def test_batches_hold_equal_sizes_and_every_pair_once():
    pairs = retrieval(10, 20, 4)
    size = {n: ((64, 64) if int(n[2:] if n.startswith("db") else n[1:]) % 3 else (96, 64))
            for p in pairs for n in p}
    key = lambda p: (size[pairs[p][0]], size[pairs[p][1]])  # noqa: E731
    order = reuse_order(pairs, 8)
    batches = batches_in_order(order, key, 3)
    assert sorted(p for b in batches for p in b) == list(range(len(pairs)))
    assert all(1 <= len(b) <= 3 and len({key(p) for p in b}) == 1 for b in batches)
    # the order barely moves: each batch starts at the first pair not yet taken
    starts = [b[0] for b in batches]
    assert starts == sorted(starts, key=order.index)


@pytest.mark.parametrize("world", [1, 2, 3, 5])
def test_shards_are_contiguous_disjoint_and_balanced(world):
    batches = [[i] for i in range(7)] + [[7, 8], [9, 10, 11]]
    shards = [shard(batches, world, r) for r in range(world)]
    assert [b for s in shards for b in s] == batches  # contiguous, in order, every batch once
    sizes = [sum(len(b) for b in s) for s in shards]
    # each share is 1/world of the pairs, give or take less than one (the largest) batch
    assert all(abs(n - 12 / world) < 3 for n in sizes)
    assert shard([], world, 0) == []


def test_empty_pair_list():
    assert reuse_order([], 4) == []
    assert batches_in_order([], lambda p: 0, 4) == []
    assert plan_steps([], [], {}, 10) == []


@pytest.mark.parametrize("kind", ["retrieval", "chain"])
def test_plan_batches_take_the_order_with_fewer_encodes(kind):
    from casp_hloc.match_plan import plan_batches

    if kind == "retrieval":
        pairs = retrieval(30, 50, 6)
    else:  # a pairs file sorted along a sequence: each image with its next 5
        pairs = [(f"i{a:03d}", f"i{b:03d}") for a in range(60) for b in range(a + 1, min(60, a + 6))]
    cost = {n: 1 for p in pairs for n in p}
    chosen = encodes(plan_steps(plan_batches(pairs, lambda p: 0, 2, cost, 8), pairs, cost, 8))
    file_order = encodes(plan_steps(batches_in_order(range(len(pairs)), lambda p: 0, 2), pairs,
                                    cost, 8))
    reuse = encodes(plan_steps(batches_in_order(reuse_order(pairs, 8), lambda p: 0, 2), pairs,
                               cost, 8))
    assert chosen == min(file_order, reuse)
    assert chosen <= len(cost) * 1.6
