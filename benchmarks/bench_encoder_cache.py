"""The encoder cache of match_pairs on and off, side by side (prints tables).

    python benchmarks/bench_encoder_cache.py pairs [--image_dir D] [--resize_max 640] [--runs 2]
        [--threads 2] [--budgets 0 2048] [--modes exact fast]  # exhaustive pairs of a folder
    python benchmarks/bench_encoder_cache.py aachen [--runs 1] [--budgets 0 2048]
        # the mini Aachen pipeline: database step and query step (database reuse), recall
    python benchmarks/bench_encoder_cache.py plan [--budgets 2048 8192]
        # the plan alone on Aachen-sized synthetic pair lists: planning time, encodes

``pairs`` runs ``python -m casp_hloc.match_pairs`` on every exhaustive pair of ``--image_dir``
(default ``../shared/datasets/sacre_coeur/mapping``, 45 pairs) once per mode (``exact``, or
``fast``: ``model.fast=True``), budget and run, alternating, each in a fresh process; it reports
wall time (whole command and the matching stage from its log), pairs/s, the process's peak RSS,
and, against the first row: the per-pair match counts and the share of matches of the other
runs within 0.05 px (a match of one run is paired with the other run's match at the same first
keypoint), and the RANSAC inliers of each run's matches (OpenCV fundamental matrix, 1 px,
confidence 0.9999, fixed seed): their total over the pairs.
Every table starts with the CPU (model, bf16) and the thread count.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SACRE_COEUR = REPO.parent / "shared" / "datasets" / "sacre_coeur" / "mapping"
IMAGE_EXT = (".jpg", ".jpeg", ".png")


def run_child(cmd: list[str], env: dict) -> tuple[float, int, str]:
    """Run ``cmd``; (wall s, peak RSS of that process in MB, its stderr + stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            cwd=REPO, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed:\n{out[-3000:]}")
    return wall, usage.ru_maxrss // 1024, out


def correspondences(features: Path, matches: Path) -> dict[tuple[str, str], np.ndarray]:
    """Per pair, (M, 4) matched keypoint coordinates x0, y0, x1, y1 (original pixels)."""
    result = {}
    with h5py.File(features, "r") as ff, h5py.File(matches, "r") as fm:
        for a in fm:
            for b in fm[a]:
                m = fm[a][b]["matches0"][()]
                ok = m >= 0
                k0, k1 = ff[a]["keypoints"][()], ff[b]["keypoints"][()]
                result[(a, b)] = np.concatenate([k0[ok], k1[m[ok]]], axis=1)
    return result


def agreement(ref: dict, other: dict, tol: float = 0.05) -> tuple[float, float, float, float]:
    """(largest relative per-pair count difference, share of ``other``'s matches whose first
    keypoint has a ``ref`` match with both points within ``tol`` px, the same share with the
    first keypoint alone equal, largest difference (px) of the second point of those)."""
    worst, close, same0, total, diff = 0.0, 0, 0, 0, 0.0
    for pair, c_ref in ref.items():
        c = other.get(pair, np.zeros((0, 4)))
        worst = max(worst, abs(len(c) - len(c_ref)) / max(len(c_ref), 1))
        total += len(c)
        if not len(c) or not len(c_ref):
            continue
        key = {tuple(np.round(r[:2], 3)): r for r in c_ref}
        for r in c:
            hit = key.get(tuple(np.round(r[:2], 3)))
            if hit is not None:
                same0 += 1
                d = float(np.abs(hit[2:] - r[2:]).max())
                close += d <= tol
                diff = max(diff, d)
    return worst, close / max(total, 1), same0 / max(total, 1), diff


def bench_pairs(args) -> None:
    from casp_hloc.utils import cpu

    names = sorted(p.name for p in args.image_dir.iterdir() if p.suffix.lower() in IMAGE_EXT)
    tmp = Path(tempfile.mkdtemp(prefix="bench_cache_"))
    pairs = tmp / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in itertools.combinations(names, 2)))
    n_pairs = len(names) * (len(names) - 1) // 2
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    rows = []
    for run, mode, budget in itertools.product(range(args.runs), args.modes, args.budgets):
        out = tmp / f"{mode}_b{budget}_r{run}"
        cmd = [sys.executable, "-m", "casp_hloc.match_pairs", "--image_dir", str(args.image_dir),
               "--pairs", str(pairs), "--export_dir", str(out), f"model.resize_max={args.resize_max}",
               f"encoder_cache_mb={budget}", f"num_threads={args.threads}",
               f"model.fast={mode == 'fast'}"] + (["--weights", args.weights] if args.weights else [])
        wall, rss, log = run_child(cmd, env)
        stage = re.search(r"matched \d+ pairs in ([\d.]+) s", log)
        peak = re.search(r"encoder cache peak (\d+) MB", log)
        corr = correspondences(out / "feats_matches-casp_sfm.h5", out / "matches-casp_sfm_pairs.h5")
        rows.append({"mode": mode, "budget": budget, "run": run, "wall": wall, "corr": corr,
                     "stage": float(stage.group(1)) if stage else float("nan"), "rss": rss,
                     "peak": peak.group(1) if peak else "-", "inliers": inliers(corr)})
        print(f"  {mode} budget {budget} MB run {run}: {wall:.1f} s", flush=True)
    ref = rows[0]["corr"]
    print(f"\nCPU: {cpu.describe()}; {args.threads} thread(s); {len(names)} images of "
          f"{args.image_dir}, {n_pairs} exhaustive pairs, resize_max {args.resize_max}\n")
    print("| mode | encoder_cache_mb | run | command s | matching s | pairs/s | peak RSS MB | "
          "cache peak MB | matches | RANSAC inliers | max count diff | matches within 0.05 px | "
          "same first keypoint | max diff px |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        worst, close, same0, diff = agreement(ref, r["corr"])
        print(f"| {r['mode']} | {r['budget']} | {r['run']} | {r['wall']:.1f} | {r['stage']:.1f} | "
              f"{n_pairs / r['stage']:.2f} | {r['rss']} | {r['peak']} | "
              f"{sum(len(c) for c in r['corr'].values())} | {r['inliers']} | {100 * worst:.2f} % | "
              f"{100 * close:.2f} % | {100 * same0:.2f} % | {diff:.2g} |")
    first = (rows[0]["mode"], rows[0]["budget"])
    groups = {}
    for r in rows:
        groups.setdefault((r["mode"], r["budget"]), []).append(r["stage"])
    base = float(np.median(groups[first]))
    print(f"\nmedian matching time relative to {first[0]}, encoder_cache_mb={first[1]}: " +
          ", ".join(f"{m} {b}: {np.median(v) / base:.3f}x" for (m, b), v in groups.items()))


def inliers(corr: dict) -> int:
    """Total RANSAC inliers (fundamental matrix, 1 px, fixed seed) over the pairs."""
    import cv2

    cv2.setRNGSeed(0)
    total = 0
    for c in corr.values():
        if len(c) >= 8:
            _, mask = cv2.findFundamentalMat(c[:, :2], c[:, 2:], cv2.FM_RANSAC, 1.0, 0.9999)
            total += int(mask.sum()) if mask is not None else 0
    return total


def bench_aachen(args) -> None:
    from casp_hloc.utils import cpu

    tmp = Path(tempfile.mkdtemp(prefix="bench_cache_aachen_"))
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    print(f"CPU: {cpu.describe()}; {args.threads} thread(s); mini Aachen (default variant)\n")
    print("| encoder_cache_mb | run | match_database s (matching stage) | match_queries s "
          "(matching stage) | total s | peak RSS MB | day recall | night recall |")
    print("|---:|---:|---:|---:|---:|---:|---|---|")
    for run, budget in itertools.product(range(args.runs), args.budgets):
        out = tmp / f"b{budget}_r{run}"
        cmd = [sys.executable, "-m", "casp_hloc.pipelines.aachen", "--outputs", str(out),
               f"matcher.encoder_cache_mb={budget}", f"matcher.num_threads={args.threads}"]
        wall, rss, log = run_child(cmd, env)
        times = json.loads((out / "timings.json").read_text())
        recall = json.loads((out / "eval.json").read_text())
        stage = re.findall(r"Rank 0: matched \d+ pairs in ([\d.]+) s", log) + ["nan", "nan"]
        print(f"| {budget} | {run} | {times['match_database']:.1f} ({float(stage[0]):.1f}) | "
              f"{times['match_queries']:.1f} ({float(stage[1]):.1f}) "
              f"| {wall:.1f} | {rss} | {fmt_recall(recall, 'day')} | {fmt_recall(recall, 'night')} |",
              flush=True)


def bench_plan(args) -> None:
    """Planning time and encodes for Aachen-sized pair lists (synthetic, seeded): the query step
    (1015 queries x 50 of 4328 database images, retrieved from windows of 200 neighbours) and
    covisibility pairs (4328 images x 20 partners within 60 places of each other)."""
    from casp_hloc import match_plan as mp

    rng = np.random.default_rng(0)
    queries = []
    for q in range(1015):
        c = int(rng.integers(0, 4328))
        for d in rng.choice(np.arange(c - 100, c + 100) % 4328, 50, replace=False):
            queries.append((f"q{q}", f"db{d}"))
    covis = sorted({tuple(sorted((f"db{i}", f"db{(i + int(d)) % 4328}")))
                    for i in range(4328) for d in rng.integers(1, 60, 20)})
    per_image = 73 << 20  # lite features of a 1024 x 768 image
    print("| pair list | pairs | images | encoder_cache_mb | plan s | encodes (plan) | "
          "encodes (file order) | encodes without the cache |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, pairs in (("query step", queries), ("covisibility", covis)):
        cost = {n: per_image for p in pairs for n in p}
        for budget_mb in args.budgets:
            budget = int(budget_mb) << 20
            t = time.perf_counter()
            batches = mp.plan_batches(pairs, lambda p: 0, 4, cost, budget)
            steps = mp.plan_steps(batches, pairs, cost, budget)
            took = time.perf_counter() - t
            plain = mp.plan_steps(mp.batches_in_order(range(len(pairs)), lambda p: 0, 4), pairs,
                                  cost, budget)
            print(f"| {label} | {len(pairs)} | {len(cost)} | {budget_mb} | {took:.1f} | "
                  f"{mp.encodes(steps)} | {mp.encodes(plain)} | {2 * len(pairs)} |", flush=True)


def fmt_recall(recall: dict, condition: str) -> str:
    values = recall.get(condition, recall)
    if isinstance(values, dict):
        values = list(values.values())
    return " / ".join(f"{v:.1f}" for v in np.ravel(values))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    p = sub.add_parser("pairs", help="exhaustive pairs of a folder, cache on / off")
    p.add_argument("--image_dir", type=Path, default=SACRE_COEUR)
    p.add_argument("--resize_max", type=int, default=640)
    p.add_argument("--weights", default=None)
    p.add_argument("--modes", nargs="+", default=["exact"], choices=["exact", "fast"],
                   help="exact: the official forward; fast: model.fast=True")
    a = sub.add_parser("aachen", help="the mini Aachen pipeline, cache on / off")
    pl = sub.add_parser("plan", help="the plan alone on Aachen-sized synthetic pair lists")
    pl.add_argument("--budgets", type=float, nargs="+", default=[2048, 8192])
    for q in (p, a):
        q.add_argument("--runs", type=int, default=2)
        q.add_argument("--threads", type=int, default=2)
        q.add_argument("--budgets", type=float, nargs="+", default=[0, 2048])
    args = parser.parse_args(argv)
    args.budgets = [int(b) if float(b).is_integer() else b for b in args.budgets]
    if args.mode == "plan":
        bench_plan(args)
    elif args.mode == "pairs":
        if not args.image_dir.is_dir():
            sys.exit(f"error: image folder {args.image_dir} not found (give --image_dir)")
        bench_pairs(args)
    else:
        bench_aachen(args)


if __name__ == "__main__":
    main()
