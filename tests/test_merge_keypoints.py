import numpy as np
from hloc_merge import hloc_merge_fn  # a benchmark baseline (benchmarks/ is on pytest's pythonpath)

from casp_hloc import merge_keypoints as mk
from casp_hloc.synthetic.semidense import make_scene, pair_matches, transfer


def run_merge(raw, pairs, scales, **kwargs):
    recs = [mk.PairRecord(a, b, len(r[2]), swapped) for (a, b, swapped), r in zip(pairs, raw)]
    kps, scores, matches = {}, {}, {}

    def write_features(name, k, s):
        kps[name], scores[name] = k, s

    def write_matches(a, b, m, s):
        matches[(a, b)] = (m, s)

    stats = mk.merge(recs, lambda p, side: (raw[p][side], raw[p][2]), scales, write_features,
                     write_matches, progress=False, **kwargs)
    return kps, scores, matches, stats


def synthetic(num_images=5):
    scene = make_scene(num_images, size=(471, 313), resize_max=400, seed=3)
    names = [f"im{i}.jpg" for i in range(num_images)]
    idx = [(i, j) for i in range(num_images) for j in range(i + 1, num_images)]
    raw = [pair_matches(scene, i, j) for i, j in idx]
    pairs = [(names[i], names[j], False) for i, j in idx]
    scales = {n: scene["scales"][k] for k, n in enumerate(names)}
    return scene, names, idx, raw, pairs, scales


def transfer_errors(scene, names, idx, kps, matches):
    errs = []
    for i, j in idx:
        m = matches[(names[i], names[j])][0]
        v = m >= 0
        pred = transfer(scene, i, j, kps[names[i]][v].astype(np.float64))
        errs.append(np.linalg.norm(pred - kps[names[j]][m[v]], axis=1))
    return np.concatenate(errs)


def test_precision_beats_hloc_quantisation():
    scene, names, idx, raw, pairs, scales = synthetic()
    n_raw = sum(len(r[2]) for r in raw)
    kps, _, matches, stats = run_merge(raw, pairs, scales, conf={"cell_size": 1})
    ours = transfer_errors(scene, names, idx, kps, matches)
    # the same matches through hloc's 8 px cells / 2 px bins (mapping mode: cap + re-assignment)
    hkps, _, hmatches, _ = run_merge(raw, pairs, scales, merge_image_fn=hloc_merge_fn(),
                                     max_kps=8192)
    hloc = transfer_errors(scene, names, idx, hkps, hmatches)
    assert stats["matches"] == len(ours) > 0.95 * n_raw  # almost every raw match survives
    assert np.mean(ours) < 0.3 and np.percentile(ours, 90) < 0.3
    assert np.mean(hloc) > 0.5 and np.mean(hloc) > 3 * np.mean(ours)
    assert len(hloc) < len(ours)
    # tracks do form: images share keypoints across pairs (fewer keypoints than observations)
    assert sum(map(len, kps.values())) < 0.9 * 2 * n_raw
    for name in names:
        assert kps[name].dtype == np.float32 and kps[name].shape[1] == 2


def test_lattice_observations_stay_exact():
    # one image observed as the first (lattice) input in three pairs at identical positions
    s = np.array([1.25, 1.25])
    net = np.array([[4.5, 8.5], [12.5, 8.5], [20.5, 16.5]])
    xy = ((net + 0.5) * s - 0.5).astype(np.float32)
    rng = np.random.default_rng(0)
    raw = [(xy, rng.uniform(0, 50, (3, 2)).astype(np.float32), rng.uniform(.1, 1, 3)
            .astype(np.float32)) for _ in range(3)]
    pairs = [("a", f"b{k}", False) for k in range(3)]
    kps, scores, matches, _ = run_merge(raw, pairs, {"a": s, "b0": s, "b1": s, "b2": s})
    assert len(kps["a"]) == 3
    assert {tuple(p) for p in kps["a"]} == {tuple(p) for p in xy}  # bit-identical
    np.testing.assert_allclose(np.sort(scores["a"]), np.sort(sum(r[2] for r in raw)), rtol=1e-6)
    for k in range(3):
        m, _ = matches[("a", f"b{k}")]
        assert (m >= 0).all() and m.dtype == np.int32


def test_weighted_mean_position():
    # a refined observation falls into the cell of a lattice node: score-weighted mean
    s = np.array([1.0, 1.0])
    xy_lat = np.array([[10.5, 10.5]], np.float32)
    xy_ref = np.array([[10.8, 10.3]], np.float32)
    raw = [(xy_lat, np.array([[1.0, 1.0]], np.float32), np.array([0.75], np.float32)),
           (np.array([[30.5, 30.5]], np.float32), xy_ref, np.array([0.25], np.float32))]
    pairs = [("a", "b", False), ("c", "a", False)]
    kps, scores, _, _ = run_merge(raw, pairs, {n: s for n in "abc"})
    np.testing.assert_allclose(kps["a"], [[0.75 * 10.5 + 0.25 * 10.8, 0.75 * 10.5 + 0.25 * 10.3]],
                               atol=1e-5)
    np.testing.assert_allclose(scores["a"], [1.0])


def test_raw_refined_keeps_every_refined_point():
    # image "b" is only ever the refined side; two pairs put points 0.3 px apart (one cell)
    s = np.array([1.0, 1.0])
    ref0 = np.array([[10.6, 10.4], [40.2, 20.0]], np.float32)
    ref1 = np.array([[10.9, 10.4]], np.float32)
    raw = [(np.array([[1.0, 1.0], [5.0, 5.0]], np.float32), ref0, np.array([0.5, 0.5], np.float32)),
           (np.array([[9.0, 9.0]], np.float32), ref1, np.array([0.5], np.float32))]
    pairs = [("a", "b", False), ("c", "b", False)]
    merged, _, _, _ = run_merge(raw, pairs, {n: s for n in "abc"})
    assert len(merged["b"]) == 2  # the two close points became one averaged keypoint
    kps, _, matches, _ = run_merge(raw, pairs, {n: s for n in "abc"}, conf={"raw_refined": True})
    assert sorted(map(tuple, kps["b"].tolist())) == sorted(map(tuple, np.concatenate([ref0, ref1]).tolist()))
    for (a, b), (m, _) in matches.items():  # every match points at its own raw position
        src = ref0 if a == "a" else ref1
        np.testing.assert_array_equal(kps["b"][m[m >= 0]], src)
    # the lattice side is merged as usual (an image with lattice observations is not raw)
    np.testing.assert_array_equal(kps["a"], merged["a"])


def test_one_to_one_equals_greedy():
    rng = np.random.default_rng(1)
    for _ in range(30):
        n = rng.integers(0, 60)
        ids0 = rng.integers(-1, 12, n)
        ids1 = rng.integers(-1, 12, n)
        scores = rng.choice(np.linspace(0, 1, 7), n)  # many ties
        keep = mk.one_to_one(ids0, ids1, scores)
        used0, used1, greedy = set(), set(), []
        for k in sorted(range(n), key=lambda k: (-scores[k], k)):
            if ids0[k] < 0 or ids1[k] < 0 or ids0[k] in used0 or ids1[k] in used1:
                continue
            used0.add(ids0[k])
            used1.add(ids1[k])
            greedy.append(k)
        assert keep.tolist() == sorted(greedy)


def test_build_matches0_full_length_and_empty():
    m, s = mk.build_matches0(np.array([3, 0, 3]), np.array([1, 2, 0]), np.array([.2, .5, .9]), 6)
    assert m.dtype == np.int32 and s.dtype == np.float32 and m.shape == (6,)
    assert m.tolist() == [2, -1, -1, 0, -1, -1] and s[3] == np.float32(0.9)
    m, s = mk.build_matches0(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0), 4)
    assert m.tolist() == [-1] * 4 and s.tolist() == [0] * 4


def test_max_kps_cap_and_reassignment():
    scene, names, idx, raw, pairs, scales = synthetic(4)
    kps_full, _, _, _ = run_merge(raw, pairs, scales)
    cap = 300
    kps, scores, matches, stats = run_merge(raw, pairs, scales, max_kps=cap,
                                            conf={"max_error": 2.0})
    for name in names:
        assert len(kps[name]) == min(cap, len(kps_full[name]))
        assert np.all(np.diff(scores[name]) <= 0)  # ordered by support
    for (a, b), (m, _) in matches.items():
        assert len(m) == len(kps[a]) and m.max() < len(kps[b])
    errs = transfer_errors(scene, names, idx, kps, matches)
    assert np.mean(errs) < 1.0  # re-assigned within max_error (2 network px)
    # re-assignment recovers matches beyond those whose both cells were kept
    _, _, _, stats_none = run_merge(raw, pairs, scales, max_kps=cap, conf={"max_error": 0.0})
    assert stats["matches"] > stats_none["matches"]


def test_reference_mode_fixed_and_raw_queries():
    rng = np.random.default_rng(2)
    fixed = {"db1": rng.uniform(0, 100, (50, 2)).astype(np.float32),
             "db2": rng.uniform(0, 100, (40, 2)).astype(np.float32)}
    # database points (lattice side) near fixed keypoints, query points arbitrary
    raw, pairs = [], []
    for k, db in enumerate(["db1", "db2"]):
        sel = rng.choice(len(fixed[db]), 20, replace=False)
        xy_db = fixed[db][sel] + rng.normal(0, 0.2, (20, 2)).astype(np.float32)
        xy_db[:3] += 30  # some observations far from their keypoint: must be dropped
        xy_q = rng.uniform(0, 100, (20, 2)).astype(np.float32)
        raw.append((xy_db, xy_q, rng.uniform(.1, 1, 20).astype(np.float32)))
        pairs.append((db, "q", True))  # pairs file says (q, db)
    scales = {n: np.ones(2) for n in ["db1", "db2", "q"]}
    kps, _, matches, _ = run_merge(raw, pairs, scales, fixed=fixed, conf={"max_error": 1.0})
    for db in fixed:
        assert kps[db] is fixed[db] or np.array_equal(kps[db].view(np.uint32),
                                                       fixed[db].view(np.uint32))
    q_raw = np.concatenate([r[1] for r in raw])
    assert len(kps["q"]) == len(q_raw)
    assert {tuple(p) for p in kps["q"]} == {tuple(p) for p in q_raw}  # raw, unmerged
    for k, db in enumerate(["db1", "db2"]):
        m, _ = matches[("q", db)]  # written in pairs-file order (query first)
        assert len(m) == len(kps["q"])
        qi = np.flatnonzero(m >= 0)
        d_db = np.linalg.norm(
            kps[db][m[qi]][:, None] - raw[k][0][None], axis=2).min(1)
        assert np.all(d_db <= 1.0)
        # every raw match within 1 px of a fixed keypoint is kept
        dist = np.linalg.norm(raw[k][0][:, None] - fixed[db][None], axis=2).min(1)
        assert len(qi) == np.sum(dist <= 1.0)


def test_image_order_does_not_change_results_and_empty_pairs():
    scene, names, idx, raw, pairs, scales = synthetic(4)
    raw[1] = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    a = run_merge(raw, pairs, scales)
    b = run_merge(raw, pairs, scales, images=names[::-1])
    for name in names:
        np.testing.assert_array_equal(a[0][name], b[0][name])
    for key in a[2]:
        np.testing.assert_array_equal(a[2][key][0], b[2][key][0])
    m, _ = a[2][(pairs[1][0], pairs[1][1])]
    assert (m == -1).all() and len(m) == len(a[0][pairs[1][0]])
    # a replacement merge (comparison baselines) decides every merged image's keypoints
    def one_keypoint(xy, w, max_kps):
        return np.zeros((1, 2), np.float32), np.zeros(len(xy), np.int32)

    c = run_merge(raw, pairs, scales, merge_image_fn=one_keypoint)
    assert all(len(k) == 1 for k in c[0].values())
    assert all((m == 0).all() for key, (m, _) in c[2].items() if key != pairs[1][:2])


def test_extend_keeps_existing_keypoints_and_appends_new_ones():
    s = np.array([1.0, 1.0])
    base_a = np.array([[10.5, 10.5], [20.5, 20.5]], np.float32)
    base_scores = np.array([3.0, 2.0], np.float32)
    # pair (a, b): one observation on a's keypoint 1 (within max_error), one far from both
    xy_a = np.array([[20.6, 20.4], [40.5, 40.5]], np.float32)
    xy_b = np.array([[5.2, 5.1], [60.3, 30.7]], np.float32)
    raw = [(xy_a, xy_b, np.array([0.5, 0.4], np.float32))]
    kps, scores, matches, _ = run_merge(raw, [("a", "b", False)], {"a": s, "b": s},
                                        extend={"a": (base_a, base_scores)})
    assert np.array_equal(kps["a"][:2].view(np.uint32), base_a.view(np.uint32))
    np.testing.assert_array_equal(scores["a"][:2], base_scores)
    assert len(kps["a"]) == 3 and tuple(kps["a"][2]) == (40.5, 40.5)  # appended, not snapped
    m, _ = matches[("a", "b")]
    assert len(m) == 3 and m[1] >= 0 and m[2] >= 0 and m[0] == -1
    # a cap keeps every existing keypoint and limits the appended ones
    kps, _, matches, _ = run_merge(raw, [("a", "b", False)], {"a": s, "b": s}, max_kps=2,
                                   extend={"a": (base_a, None)})
    assert len(kps["a"]) == 2 and (matches[("a", "b")][0] >= 0).sum() == 1
