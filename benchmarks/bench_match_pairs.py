"""Benchmarks of casp_hloc.match_pairs and casp_hloc.merge_keypoints (prints tables).

    python benchmarks/bench_match_pairs.py precision            # ours vs hloc-style quantisation
    python benchmarks/bench_match_pairs.py merge --pairs 100000 --matches 2000  # time + peak RSS
    python benchmarks/bench_match_pairs.py e2e --max_pairs 10   # pairs/s, lite, long side 640
        [--threads N] [--num_workers W] [--fast]
    python benchmarks/bench_match_pairs.py dist --max_pairs 8   # 1 vs 2 CPU processes (torchrun)

e2e/dist use ../shared/datasets/sacre_coeur/mapping (exhaustive pairs) unless --image_dir is given.
Coordinates everywhere: original pixels, pixel centres at integers.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent  # the child processes import this module from here

from casp_hloc.utils.cli import add_image_dir

SACRE_COEUR = REPO.parent / "shared" / "datasets" / "sacre_coeur" / "mapping"


def machine() -> str:
    from casp_hloc.utils import cpu

    return f"{cpu.describe()}, python {platform.python_version()}"


# --------------------------------------------------------------------------- precision
def bench_precision(args):
    from casp_hloc import merge_keypoints as mk
    from hloc_merge import hloc_merge_fn
    from casp_hloc.synthetic.semidense import make_scene, pair_matches, transfer

    rows = []
    for noise in (0.05, 0.1, 0.2):
        scene = make_scene(args.images_n, size=(1024, 768), resize_max=1024, seed=1)
        names = [f"im{i}.jpg" for i in range(args.images_n)]
        idx = [(i, j) for i in range(args.images_n) for j in range(i + 1, args.images_n)]
        raw = [pair_matches(scene, i, j, noise=noise) for i, j in idx]
        recs = [mk.PairRecord(names[i], names[j], len(r[2])) for (i, j), r in zip(idx, raw)]
        scales = {n: scene["scales"][k] for k, n in enumerate(names)}
        for label, kwargs in [("casp_hloc cell 1", {"conf": {"cell_size": 1}}),
                              ("casp_hloc cell 2", {"conf": {"cell_size": 2, "max_error": 2.0}}),
                              ("casp_hloc cell 2, 8192", {"conf": {"cell_size": 2,
                                                                   "max_error": 2.0},
                                                          "max_kps": 8192}),
                              ("hloc 8px/2px, 8192", {"merge_image_fn": hloc_merge_fn(),
                                                      "max_kps": 8192}),
                              ("hloc 8px/2px, no cap", {"merge_image_fn": hloc_merge_fn()})]:
            kps, mt = {}, {}
            t0 = time.time()
            mk.merge(recs, lambda p, s: (raw[p][s], raw[p][2]), scales,
                     lambda n, k, s: kps.__setitem__(n, k),
                     lambda a, b, m, s: mt.__setitem__((a, b), m), progress=False, **kwargs)
            dt = time.time() - t0
            errs = []
            for i, j in idx:
                m = mt[(names[i], names[j])]
                v = m >= 0
                errs.append(np.linalg.norm(transfer(scene, i, j, kps[names[i]][v].astype(float))
                                           - kps[names[j]][m[v]], axis=1))
            e = np.concatenate(errs)
            n_raw = sum(len(r[2]) for r in raw)
            rows.append((noise, label, len(e) / n_raw, 2 * n_raw / sum(map(len, kps.values())),
                         e.mean(), np.median(e), np.percentile(e, 90), dt))
    print(f"\nKeypoint precision on synthetic semi-dense matches ({args.images_n} images 1024x768, "
          "exhaustive pairs; error = |true transfer of keypoint0 - keypoint1| in px)")
    print(f"{'noise':>5} | {'method':<24} | {'kept':>5} | {'obs/kp':>6} | {'mean':>6} | "
          f"{'median':>6} | {'p90':>6} | {'time':>6}")
    for r in rows:
        print(f"{r[0]:5.2f} | {r[1]:<24} | {r[2]:5.2f} | {r[3]:6.2f} | {r[4]:6.3f} | {r[5]:6.3f} |"
              f" {r[6]:6.3f} | {r[7]:5.2f}s")


# --------------------------------------------------------------------------- merge load
def _merge_child(num_pairs: int, num_matches: int, num_images: int, out_dir: str) -> dict:
    import h5py

    from casp_hloc import merge_keypoints as mk
    from casp_hloc.utils import h5

    rng = np.random.default_rng(0)
    a = rng.integers(0, num_images, num_pairs)
    b = (a + 1 + rng.integers(0, num_images - 1, num_pairs)) % num_images
    names = [f"db/{i:05d}.jpg" for i in range(num_images)]
    recs = [mk.PairRecord(names[x], names[y], num_matches) for x, y in zip(a, b)]
    size = np.array([1024.0, 768.0])

    def read_side(p, side):  # deterministic per pair: lattice side 0, sub-pixel side 1
        r = np.random.default_rng(p)
        xy = r.integers(0, 1024, (num_matches, 2)) + 0.5 if side == 0 else \
            r.uniform(0, 1, (num_matches, 2)) * size - 0.5
        if side == 0:
            xy = np.minimum(xy, size - 1)
        return xy.astype(np.float32), r.uniform(0.2, 1, num_matches).astype(np.float32)

    scales = {n: np.ones(2) for n in names}
    t0 = time.time()
    with h5py.File(Path(out_dir) / "f.h5", "w", libver="latest") as ff, \
            h5py.File(Path(out_dir) / "m.h5", "w", libver="latest") as fm:
        stats = mk.merge(recs, read_side, scales,
                         lambda n, k, s: h5.write_features(ff, n, k, s, (1024, 768)),
                         lambda x, y, m, s: h5.write_matches(fm, x, y, m, s),
                         conf={"cell_size": 2, "max_error": 2.0}, max_kps=8192,
                         tmp_dir=Path(out_dir), progress=True)
    dt = time.time() - t0
    return {"time_s": dt, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "matches": stats["matches"],
            "mean_kps": float(np.mean(list(stats["keypoints"].values())))}


def bench_merge(args):
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        code = ("import json; from bench_match_pairs import _merge_child; "
                "print('RESULT', json.dumps(_merge_child(%d, %d, %d, %r)))"
                % (args.pairs, args.matches, args.num_images, tmp))
        t0 = time.time()
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              cwd=HERE)
        if proc.returncode != 0:
            raise SystemExit(proc.stderr[-3000:])
        res = json.loads(proc.stdout.split("RESULT", 1)[1])
        base = subprocess.run([sys.executable, "-c", "import resource, numpy, scipy, h5py, tqdm; "
                               "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"],
                              capture_output=True, text=True)
        base_mb = int(base.stdout.strip()) / 1024
    print(f"\nMerge on a synthetic load ({machine()}): {args.pairs} pairs x {args.matches} "
          f"matches over {args.num_images} images (1024x768), cell 2, max_kps 8192, h5 writing "
          "included")
    print(f"{'pairs':>8} | {'matches':>7} | {'merge time':>10} | {'pairs/s':>8} | "
          f"{'peak RSS':>9} | {'RSS of imports':>14} | {'kept matches':>12} | kps/image")
    print(f"{args.pairs:8d} | {args.matches:7d} | {res['time_s']:9.1f}s | "
          f"{args.pairs / res['time_s']:8.0f} | {res['peak_rss_mb']:7.0f}MB | "
          f"{base_mb:12.0f}MB | {res['matches']:12d} | {res['mean_kps']:.0f}")
    print(f"(wall time incl. process start: {time.time() - t0:.1f} s)")


# --------------------------------------------------------------------------- end to end
def _pairs_file(images: Path, out: Path, max_pairs: int | None) -> Path:
    from casp_hloc import pairs_from_exhaustive
    from casp_hloc.utils.parsers import parse_pairs
    path = pairs_from_exhaustive.main(out / "pairs-exhaustive.txt", image_dir=images)
    pairs = parse_pairs(path)
    if max_pairs:
        pairs = pairs[:max_pairs]
        path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _weights_args(args) -> list[str]:
    if args.weights:
        return ["--weights", args.weights]
    try:
        from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights
        resolve_weights(DEFAULT_WEIGHTS)
        return []
    except Exception:  # shipped weights not there yet: random lite weights, every match kept
        print("(shipped weights not found: using random lite weights, threshold 0)")
        return ["--weights", "random", "model.threshold=0.0"]


def _run(cmd, env=None) -> float:
    t0 = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return time.time() - t0, proc.stdout + proc.stderr


def _matched_rate(log: str) -> tuple[float, float]:
    """(pairs, seconds) of the matching loop(s) from the logs (max over ranks = wall)."""
    import re
    found = re.findall(r"matched (\d+) pairs in ([\d.]+) s", log)
    pairs = sum(int(p) for p, _ in found)
    return pairs, max((float(s) for _, s in found), default=float("nan"))


def bench_e2e(args, world_sizes=(1,)):
    images = Path(args.image_dir or SACRE_COEUR)
    if not images.is_dir():
        raise SystemExit(f"{images} not found (give --image_dir)")
    rows = []
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        tmp = Path(tmp)
        pairs = _pairs_file(images, tmp, args.max_pairs)
        n = len(pairs.read_text().splitlines())
        for world in world_sizes:
            out = tmp / f"out{world}"
            base = ["--image_dir", str(images), "--pairs", str(pairs), "--export_dir", str(out),
                    "--conf", "casp_lite640", *_weights_args(args),
                    f"num_workers={args.num_workers}", f"batch_size={args.batch_size}"]
            if args.fast:
                base.append("model.fast=True")
            threads = max(1, (args.threads or os.cpu_count()) // world)
            base.append(f"num_threads={threads}")
            env = {"OMP_NUM_THREADS": str(threads)}
            if world == 1:
                cmd = [sys.executable, "-m", "casp_hloc.match_pairs", *base]
            else:
                cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                       f"--nproc_per_node={world}", "-m", "casp_hloc.match_pairs", *base]
            wall, log = _run(cmd, env)
            matched, loop_s = _matched_rate(log)
            from hloc_reader import check_hloc_files  # reads exactly as hloc's readers do

            from casp_hloc.utils.parsers import parse_pairs
            feats = next(out.glob("feats_*.h5"))
            matches = next(p for p in out.glob("*.h5") if p != feats)
            total = check_hloc_files(feats, matches, parse_pairs(pairs))
            rows.append((world, n, wall, n / wall, matched / loop_s if loop_s else float("nan"),
                         total / n, threads))
        fwd = _forward_rate(images, pairs, args, max(1, args.threads or os.cpu_count()))
    print(f"\nmatch_pairs end to end ({machine()}), lite 640, {n} exhaustive pairs of {images}, "
          f"num_workers={args.num_workers}, batch_size={args.batch_size}, fast={args.fast}")
    print(f"forward only (same pairs in the same {fwd['batches']} batches, decoding excluded, "
          f"{fwd['threads']} threads, median of {fwd['runs']} passes): "
          f"{fwd['pairs_per_s']:.3f} pairs/s")
    print(f"{'procs':>5} | {'threads':>7} | {'pairs':>5} | {'wall':>7} | {'pairs/s (wall)':>14} | "
          f"{'pairs/s (matching loop)':>23} | {'loop / forward':>14} | matches/pair (hloc reader)")
    for r in rows:
        print(f"{r[0]:5d} | {r[6]:7d} | {r[1]:5d} | {r[2]:6.1f}s | {r[3]:14.3f} | {r[4]:23.3f} | "
              f"{r[4] / fwd['pairs_per_s']:14.2f} | {r[5]:.0f}")


def _forward_child(images: str, pairs: str, weights: list, threads: int, fast: bool,
                   batch_size: int, runs: int) -> dict:
    """``match_prepared`` over the same batches as match_pairs makes of these pairs (grouped by
    network size, decoding excluded): the forward rate the end-to-end loop is compared with.
    One warm-up forward per batch shape, then ``runs`` timed passes; the median pass counts."""
    import statistics

    import torch

    from casp_hloc.conf import parse_overrides
    from casp_hloc.match_pairs import _make_batches, confs
    from casp_hloc.matchers import CasPMatcher
    from casp_hloc.utils.image import read_image
    from casp_hloc.utils.parsers import parse_pairs

    torch.set_num_threads(threads)
    conf = dict(confs["casp_lite640"]["model"])
    w = None
    for item in weights:
        if item.startswith("model."):
            conf.update(parse_overrides([item[len("model."):]]))
        elif item != "--weights":
            w = item
    conf["fast"] = fast
    m = CasPMatcher(w, device="cpu", **conf)
    pair_list = parse_pairs(Path(pairs))
    prepared = {n: m.prepare(read_image(Path(images) / n, grayscale=True))
                for n in sorted({n for p in pair_list for n in p})}
    net = {n: (v[0].shape[1], v[0].shape[0]) for n, v in prepared.items()}
    batches = [[(*prepared[pair_list[i][0]], *prepared[pair_list[i][1]]) for i in b]
               for b in _make_batches(pair_list, net, batch_size)]
    seen = set()
    for b in batches:  # warm-up: the first forward of each input shape
        key = (len(b), b[0][0].shape, b[0][2].shape)
        if key not in seen:
            seen.add(key)
            m.match_prepared(b)
    passes = []
    for _ in range(runs):
        t = time.perf_counter()
        for b in batches:
            m.match_prepared(b)
        passes.append(time.perf_counter() - t)
    return {"pairs_per_s": len(pair_list) / statistics.median(passes), "threads": threads,
            "runs": runs, "batches": len(batches)}


def _forward_rate(images: Path, pairs: Path, args, threads: int) -> dict:
    code = ("import json; from bench_match_pairs import _forward_child; "
            "print('RESULT', json.dumps(_forward_child(%r, %r, %r, %d, %r, %d, %d)))"
            % (str(images), str(pairs), _weights_args(args), threads, bool(args.fast),
               args.batch_size, args.forward_runs))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=HERE,
                          env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-3000:])
    return json.loads(proc.stdout.split("RESULT", 1)[1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=["precision", "merge", "e2e", "dist"])
    parser.add_argument("--pairs", type=int, default=100_000, help="merge: number of pairs")
    parser.add_argument("--matches", type=int, default=2000, help="merge: matches per pair")
    parser.add_argument("--num_images", type=int, default=5000, help="merge: number of images")
    parser.add_argument("--images_n", type=int, default=8, help="precision: number of images")
    add_image_dir(parser, "e2e/dist: image folder", required=False)
    parser.add_argument("--max_pairs", type=int, default=None, help="e2e/dist: first N pairs")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--num_workers", type=int, default=1)
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (total)")
    parser.add_argument("--fast", action="store_true", help="e2e/dist: model.fast=True")
    parser.add_argument("--forward_runs", type=int, default=1,
                        help="e2e: timed passes over all batches for the forward rate")
    parser.add_argument("--reverse", action="store_true", help="dist: run 2 processes first")
    parser.add_argument("--tmp", default=None, help="scratch folder")
    args = parser.parse_args(argv)
    if args.mode == "precision":
        bench_precision(args)
    elif args.mode == "merge":
        bench_merge(args)
    elif args.mode == "e2e":
        bench_e2e(args)
    else:
        bench_e2e(args, world_sizes=(2, 1) if args.reverse else (1, 2))


if __name__ == "__main__":
    main()
