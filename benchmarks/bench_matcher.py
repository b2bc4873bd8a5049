"""CasP forward time and peak memory per image pair (printed table).

    python benchmarks/bench_matcher.py [--models lite full] [--sizes 640 832 1152] [--runs 5]
        [--threshold 0.0] [--variants default fused sdpa] [--images IMG0 IMG1] [--json out.json]

Each (model, size, variant) runs in a fresh subprocess: 1 warm-up forward, then ``--runs`` timed
forwards (median and min reported), peak RSS (ru_maxrss) of that process, the number of coarse
matches M, and a 1024x1024 float32 matmul throughput probe (GFLOP/s) before and after, so that
numbers can be rescaled when the machine's speed drifts (see shared/docs/casp-runtime.md).
On CUDA, fp16 autocast rows are added. Random weights (threshold 0.0 keeps every mutual match,
as the official runtime anchors do) unless --weights is given.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

# official times on this machine class (shared/docs/casp-runtime.md), s per pair, median
OFFICIAL = {("lite", 640): 3.32, ("full", 640): 5.40, ("lite", 832): 5.64, ("full", 832): 9.32,
            ("lite", 1152): 12.88, ("full", 1152): 20.38}
OFFICIAL_PROBE = 81.0   # GFLOP/s measured during the official sweep
SIZES = {640: (640, 480), 832: (832, 608), 1152: (1152, 864)}


def probe() -> float:
    import torch

    a = torch.rand(1024, 1024)
    a @ a
    t = time.perf_counter()
    for _ in range(10):
        a @ a
    return 10 * 2 * 1024 ** 3 / (time.perf_counter() - t) / 1e9


def run_one(args) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from casp_hloc.matchers import CasPMatcher
    from casp_hloc.utils.image import read_image, resize_gray, to_gray_float

    device = "cuda" if args.device == "cuda" else "cpu"
    mp = "fp16" if args.variant == "fp16" else None
    m = CasPMatcher(args.weights or "random", device=device, threshold=args.threshold,
                    model=f"casp_{args.model}", mixed_precision=mp,
                    fuse_repvgg=args.variant == "fused", sdpa=args.variant == "sdpa")
    w, h = SIZES[args.size]
    if args.images:
        imgs = [resize_gray(to_gray_float(read_image(p, grayscale=True)), (w, h)) for p in args.images]
    else:
        from casp_hloc.match_image_pair import demo_pair

        imgs = [resize_gray(to_gray_float(x), (w, h)) for x in demo_pair(width=w, height=h)]
    batch = [(imgs[0], np.ones(2, np.float32), imgs[1], np.ones(2, np.float32))]
    g0 = probe()
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res = m.match_prepared(batch)
    times = []
    for _ in range(args.runs):
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        res = m.match_prepared(batch)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    g1 = probe()
    out = {"model": args.model, "size": f"{w}x{h}", "long_side": args.size, "variant": args.variant,
           "device": device, "matches": int(len(res[0]["scores"])),
           "median_s": statistics.median(times), "min_s": min(times),
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "base_rss_mib": base, "probe_gflops": (g0 + g1) / 2}
    if device == "cuda":
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["lite", "full"], choices=["lite", "full"])
    p.add_argument("--sizes", nargs="+", type=int, default=[640, 832, 1152], choices=list(SIZES))
    p.add_argument("--variants", nargs="+", default=["default"],
                   choices=["default", "fused", "sdpa", "fp16"])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--threshold", type=float, default=0.0)
    p.add_argument("--weights", default=None)
    p.add_argument("--images", nargs=2, type=Path, default=None)
    p.add_argument("--device", default="cuda" if _has_cuda() else "cpu")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--_one", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--model", default="lite", help=argparse.SUPPRESS)
    p.add_argument("--size", type=int, default=640, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="default", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._one:
        print(json.dumps(run_one(args)))
        return
    variants = list(args.variants)
    if args.device == "cuda" and "fp16" not in variants:
        variants.append("fp16")
    rows = []
    for model in args.models:
        for size in args.sizes:
            for variant in variants:
                cmd = [sys.executable, __file__, "--_one", "--model", model, "--size", str(size),
                       "--variant", variant, "--runs", str(args.runs), "--threads",
                       str(args.threads), "--threshold", str(args.threshold), "--device", args.device]
                if args.weights:
                    cmd += ["--weights", args.weights]
                if args.images:
                    cmd += ["--images", *map(str, args.images)]
                out = subprocess.run(cmd, capture_output=True, text=True)
                if out.returncode:
                    print(out.stderr, file=sys.stderr)
                    continue
                row = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(row)
                _print_row(row)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except ImportError:
        return False


_HEADER = False


def _print_row(r: dict) -> None:
    global _HEADER
    if not _HEADER:
        print(f"{'model':5} {'size':9} {'variant':8} {'dev':4} {'M':>5} {'median s':>9} {'min s':>7} "
              f"{'RSS MiB':>8} {'GFLOP/s':>8} {'official s*':>11} {'ratio':>6}")
        _HEADER = True
    off = OFFICIAL.get((r["model"], r["long_side"]))
    ratio = scaled = ""
    if off and r["device"] == "cpu":
        s = off * OFFICIAL_PROBE / r["probe_gflops"]   # official time rescaled to this probe
        scaled, ratio = f"{s:.2f}", f"{r['median_s'] / s:.2f}"
    print(f"{r['model']:5} {r['size']:9} {r['variant']:8} {r['device']:4} {r['matches']:5d} "
          f"{r['median_s']:9.3f} {r['min_s']:7.3f} {r['peak_rss_mib']:8.0f} "
          f"{r['probe_gflops']:8.1f} {scaled:>11} {ratio:>6}", flush=True)


if __name__ == "__main__":
    main()
