"""CasP forward time and peak memory per image pair (printed tables), optionally side by side with
the official CasP code.

    python benchmarks/bench_matcher.py [--models lite full] [--sizes 640 832 1152] [--runs 5]
        [--threshold 0.0] [--variants exact fast fused sdpa] [--threads 2] [--batch 1]
        [--official PATH] [--images IMG0 IMG1] [--weights W] [--json out.json] [--dry_run]

Per-variant rows: each (model, size, variant) runs in a fresh subprocess: 1 warm-up forward, then
``--runs`` timed forwards (median and min), peak RSS (ru_maxrss) of that process, the number of
matches M, and a 1024x1024 float32 matmul probe (GFLOP/s) before and after (machine drift).
Variants: ``exact`` (the default float32 path), ``fast`` (``CasP.fast()``: fused RepVGG, SDPA,
bf16 autocast of RSCA + fine stages where the CPU has native bf16), ``fast_fp32`` (fast without
bf16), ``fast_nchw`` (fast without channels_last), ``fast_compile`` (fast + torch.compile), ``fused``,
``sdpa``; on CUDA ``fp16`` / ``bf16`` autocast; ``official`` (needs --official) for its RSS.

``--official PATH``: PATH is an exported tree of the official repository (pq-chen/CasP, not part
of this project; see README "Benchmarking against the official code"). For each (model, size)
one more subprocess builds the official model and ours (exact and fast) from the SAME state_dict,
feeds the same tensors, and alternates single forwards (official, exact, fast, rotating the
order every round) so that machine drift hits all of them alike; it prints the median of each,
the ratios to the official time, and how many of the exact matches the official / fast runs
reproduce within 0.5 / 1 px. The official code imports kornia (pip install kornia==0.7.0) and,
at import only, matplotlib (replaced by an empty stand-in when absent).

Random weights (threshold 0.0 keeps every mutual match, as the official runtime anchors do)
unless --weights is given (a path or shipped name; its model decides lite / full).
"""
from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import json
import resource
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

SIZES = {320: (320, 256), 640: (640, 480), 832: (832, 608), 1152: (1152, 864)}  # 320: smoke
CPU_VARIANTS = ["exact", "fast", "fast_fp32", "fast_nchw", "fast_compile", "fused", "sdpa",
                "official"]
CUDA_VARIANTS = ["exact", "fast", "fp16", "bf16", "official"]


def probe() -> float:
    import torch

    a = torch.rand(1024, 1024)
    a @ a
    t = time.perf_counter()
    for _ in range(10):
        a @ a
    return 10 * 2 * 1024 ** 3 / (time.perf_counter() - t) / 1e9


# --------------------------------------------------------------------------- building models
def load_official_class(path: Path):
    """The official ``CasP`` class from an exported tree, importable without matplotlib (only
    imported, never used, by its homography utilities)."""
    path = Path(path).resolve()
    if not (path / "src" / "models" / "nets" / "casp" / "casp.py").is_file():
        raise SystemExit(f"{path} is not an exported tree of the official CasP repository "
                         "(src/models/nets/casp/casp.py missing); see README")
    import warnings

    try:
        with warnings.catch_warnings():  # kornia's own deprecation warnings at import
            warnings.simplefilter("ignore")
            import kornia  # noqa: F401
    except ImportError:
        raise SystemExit("the official CasP code needs kornia: pip install kornia==0.7.0")
    try:
        import matplotlib.pyplot  # noqa: F401
    except ImportError:
        stand_in = types.ModuleType("matplotlib")
        stand_in.pyplot = types.ModuleType("matplotlib.pyplot")
        sys.modules.setdefault("matplotlib", stand_in)
        sys.modules.setdefault("matplotlib.pyplot", stand_in.pyplot)
    # the tree's top package ``src``, found in that folder only (sys.path is left alone)
    spec = importlib.machinery.PathFinder.find_spec("src", [str(path)])
    src = importlib.util.module_from_spec(spec)
    sys.modules["src"] = src
    if spec.loader is not None:
        spec.loader.exec_module(src)
    return importlib.import_module("src.models.nets.casp").CasP


def state_dict_and_name(args):
    """(float32 state_dict, 'casp_lite' | 'casp_full') shared by every model of a run."""
    import torch

    from casp_hloc.models.casp import CasP, casp_config
    from casp_hloc.weights import infer_model_name, load_state_dict, resolve_weights

    if args.weights and args.weights != "random":
        sd = load_state_dict(resolve_weights(args.weights)[0])
        return sd, infer_model_name(sd)
    name = f"casp_{args.model}"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = CasP(casp_config(name))
    return {k: v.clone() for k, v in model.state_dict().items()}, name


def build(variant: str, args, sd, name, device):
    """A model in eval mode for one variant; returns (callable on a data dict, label)."""
    from casp_hloc.models.casp import CasP, casp_config

    conf = casp_config(name, threshold=args.threshold)
    if variant == "official":
        model = load_official_class(args.official)(conf)
        model.load_state_dict(dict(sd))
        return model.eval().to(device)
    model = CasP(conf)
    model.load_state_dict(sd)
    model = model.eval().to(device)
    if variant == "fast":
        model.fast()
    elif variant == "fast_fp32":
        model.fast(bf16=False)
    elif variant == "fast_nchw":
        model.fast(channels_last=False)
    elif variant == "fast_compile":
        model.fast(compile=True)
    elif variant == "fused":
        model.fuse_repvgg()
    elif variant == "sdpa":
        model.use_sdpa(True)
    elif variant not in ("exact", "fp16", "bf16"):
        raise ValueError(f"unknown variant {variant}")
    return model


def inputs(args, device):
    import numpy as np
    import torch

    from casp_hloc.utils.image import read_image, resize_gray, to_gray_float

    w, h = SIZES[args.size]
    if args.images:
        imgs = [resize_gray(to_gray_float(read_image(p, grayscale=True)), (w, h))
                for p in args.images]
    else:
        from casp_hloc.match_image_pair import demo_pair

        imgs = [resize_gray(to_gray_float(x), (w, h)) for x in demo_pair(width=w, height=h)]
    t = [torch.from_numpy(np.ascontiguousarray(x))[None, None].repeat(args.batch, 1, 1, 1)
         for x in imgs]
    return {"image0": t[0].to(device), "image1": t[1].to(device)}


def forward(model, data, variant, device):
    import contextlib

    import torch

    ctx = contextlib.nullcontext()
    if device == "cuda" and variant in ("fp16", "bf16"):
        ctx = torch.autocast("cuda", dtype=torch.float16 if variant == "fp16" else torch.bfloat16)
    with torch.inference_mode(), ctx:
        out = model(data)
    if device == "cuda":
        torch.cuda.synchronize()
    return out


def keypoints(out) -> dict:
    p0 = out["points0"].float().cpu().numpy()
    p1 = out["points1"].float().cpu().numpy()
    return {"keypoints0": p0, "keypoints1": p1}


# --------------------------------------------------------------------------- children
def run_one(args) -> dict:
    """One variant in this (fresh) process: time, peak RSS, matches."""
    import torch

    torch.set_num_threads(args.threads)
    device = args.device
    sd, name = state_dict_and_name(args)
    model = build(args.variant, args, sd, name, device)
    del sd
    data = inputs(args, device)
    g0 = probe()
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    out = forward(model, data, args.variant, device)
    m = len(out["points0"])
    del out
    times = []
    for _ in range(args.runs):
        t = time.perf_counter()
        out = forward(model, data, args.variant, device)
        times.append(time.perf_counter() - t)
        del out
    g1 = probe()
    w, h = SIZES[args.size]
    row = {"model": name.split("_")[1], "size": f"{w}x{h}", "long_side": args.size,
           "variant": args.variant, "device": device, "batch": args.batch, "threads": args.threads,
           "matches": m // args.batch, "median_s": statistics.median(times) / args.batch,
           "min_s": min(times) / args.batch,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "base_rss_mib": base, "probe_gflops": (g0 + g1) / 2,
           "precision": getattr(model, "precision", "fp32")}
    if device == "cuda":
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return row


def run_side_by_side(args) -> dict:
    """Official, exact and fast in this process, same weights and inputs, alternating runs."""
    import torch

    from casp_hloc.eval.common import match_agreement

    torch.set_num_threads(args.threads)
    device = args.device
    sd, name = state_dict_and_name(args)
    names = ["official", "exact", "fast"]
    models = {v: build(v, args, sd, name, device) for v in names}
    data = inputs(args, device)
    outs = {v: forward(models[v], data, v, device) for v in names}      # warm-up + results
    kps = {v: keypoints(o) for v, o in outs.items()}
    coarse_same = (outs["exact"]["coarse_cls_indices"].shape == outs["official"]["coarse_cls_indices"].shape
                   and bool((outs["exact"]["coarse_cls_indices"].cpu()
                             == outs["official"]["coarse_cls_indices"].cpu()).all()))
    del outs
    times = {v: [] for v in names}
    for r in range(args.runs):
        for v in names[r % 3:] + names[:r % 3]:
            t = time.perf_counter()
            out = forward(models[v], data, v, device)
            times[v].append((time.perf_counter() - t) / args.batch)
            del out
    med = {v: statistics.median(t) for v, t in times.items()}
    w, h = SIZES[args.size]
    row = {"model": name.split("_")[1], "size": f"{w}x{h}", "long_side": args.size,
           "device": device, "threads": args.threads, "batch": args.batch, "runs": args.runs,
           "median_s": med, "times_s": times,
           "ratio_exact": med["exact"] / med["official"], "ratio_fast": med["fast"] / med["official"],
           "matches": {v: len(k["keypoints0"]) // args.batch for v, k in kps.items()},
           "official_vs_exact": match_agreement(kps["exact"], kps["official"]),
           "fast_vs_exact": match_agreement(kps["exact"], kps["fast"]),
           "coarse_identical_official": coarse_same,
           "fast_precision": models["fast"].precision}
    return row


# --------------------------------------------------------------------------- driver
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--models", nargs="+", default=["lite", "full"], choices=["lite", "full"])
    p.add_argument("--sizes", nargs="+", type=int, default=[640, 832, 1152], choices=list(SIZES))
    p.add_argument("--variants", nargs="+", default=None,
                   choices=sorted(set(CPU_VARIANTS + CUDA_VARIANTS)),
                   help="default: exact fast (+ official with --official; + fp16 on CUDA)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=1, help="pairs per forward (times are per pair)")
    p.add_argument("--threshold", type=float, default=0.0)
    p.add_argument("--weights", default=None)
    p.add_argument("--official", type=Path, default=None,
                   help="exported tree of the official CasP repository (side-by-side timing)")
    p.add_argument("--images", nargs=2, type=Path, default=None)
    p.add_argument("--device", default="cuda" if _has_cuda() else "cpu", choices=["cpu", "cuda"])
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--dry_run", action="store_true", help="print the planned runs, run nothing")
    p.add_argument("--_one", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--_side", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--model", default="lite", help=argparse.SUPPRESS)
    p.add_argument("--size", type=int, default=640, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="exact", help=argparse.SUPPRESS)
    return p


def _variants(p: argparse.ArgumentParser, args) -> list[str]:
    """The variants to time (checked against the device and --official)."""
    variants = args.variants or (["exact", "fast"] + (["fp16"] if args.device == "cuda" else [])
                                 + (["official"] if args.official else []))
    allowed = CUDA_VARIANTS if args.device == "cuda" else CPU_VARIANTS
    bad = [v for v in variants if v not in allowed]
    if bad:
        p.error(f"variants {bad} are not available on {args.device}")
    if "official" in variants and not args.official:
        p.error("variant 'official' needs --official PATH")
    if args.official and not args.dry_run:
        load_official_class(args.official)  # fail early with one clear line
    return variants


def _jobs(args, variants: list[str]) -> list[tuple[str, list[str]]]:
    """One child process per (model, size, variant) row, plus the side-by-side runs."""
    common = ["--runs", str(args.runs), "--threads", str(args.threads), "--batch", str(args.batch),
              "--threshold", str(args.threshold), "--device", args.device]
    if args.weights:
        common += ["--weights", args.weights]
    if args.images:
        common += ["--images", *map(str, args.images)]
    if args.official:
        common += ["--official", str(args.official)]
    models = args.models if not args.weights or args.weights == "random" else ["lite"]
    jobs = []
    for model in models:
        for size in args.sizes:
            for variant in variants:
                jobs.append(("row", [sys.executable, __file__, "--_one", "--model", model,
                                     "--size", str(size), "--variant", variant, *common]))
            if args.official:
                jobs.append(("side", [sys.executable, __file__, "--_side", "--model", model,
                                      "--size", str(size), *common]))
    return jobs


def _run_jobs(jobs: list[tuple[str, list[str]]], args) -> None:
    """Run the children one after the other, print their rows and write --json."""
    rows, sides, failed = [], [], 0
    for kind, cmd in jobs:
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            failed += 1
            print(f"FAILED: {' '.join(cmd[1:])}\n{out.stderr[-3000:]}", file=sys.stderr)
            continue
        res = json.loads(out.stdout.strip().splitlines()[-1])
        if kind == "row":
            rows.append(res)
            _print_row(res)
        else:
            sides.append(res)
    if sides:
        _print_sides(sides, rows)
    if args.json:
        from casp_hloc.utils import io

        io.write_json(args.json, {"rows": rows, "side_by_side": sides}, indent=1)
    if failed:
        raise SystemExit(f"{failed} of {len(jobs)} runs failed")


def main() -> None:
    p = build_parser()
    args = p.parse_args()
    if args.runs < 1 or args.batch < 1 or args.threads < 1:
        p.error("--runs, --batch and --threads must be >= 1")
    if args._one or args._side:
        print(json.dumps(run_side_by_side(args) if args._side else run_one(args)))
        return
    jobs = _jobs(args, _variants(p, args))
    if args.dry_run:
        for kind, cmd in jobs:
            print(kind, " ".join(cmd[1:]))
        return
    from casp_hloc.utils import cpu

    print(f"CPU: {cpu.describe()}; {args.threads} thread(s)")
    _run_jobs(jobs, args)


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
        print(f"{'model':5} {'size':9} {'variant':12} {'precision':13} {'dev':4} {'thr':>3} "
              f"{'batch':>5} {'M':>5} {'median s':>9} {'min s':>7} {'RSS MiB':>8} {'GFLOP/s':>8}"
              + (f" {'CUDA MiB':>8}" if r["device"] == "cuda" else ""))
        _HEADER = True
    print(f"{r['model']:5} {r['size']:9} {r['variant']:12} {r['precision']:13} {r['device']:4} "
          f"{r['threads']:3d} {r['batch']:5d} {r['matches']:5d} {r['median_s']:9.3f} "
          f"{r['min_s']:7.3f} {r['peak_rss_mib']:8.0f} {r['probe_gflops']:8.1f}"
          + (f" {r['peak_cuda_mib']:8.0f}" if r["device"] == "cuda" else ""), flush=True)


def _print_sides(sides: list[dict], rows: list[dict]) -> None:
    rss = {(r["model"], r["long_side"], r["variant"]): r["peak_rss_mib"] for r in rows}
    print(f"\nSide by side in one process (same weights and inputs, alternating runs, "
          f"{sides[0]['runs']} rounds, {sides[0]['threads']} threads, {sides[0]['device']}); "
          "s per pair, median")
    print(f"{'model':5} {'size':9} {'official s':>10} {'exact s':>8} {'fast s':>7} "
          f"{'exact/off':>9} {'fast/off':>8} {'M off/ex/fast':>15} {'off=ex coarse':>13} "
          f"{'off<=1px':>8} {'fast<=0.5px':>11} {'fast<=1px':>9} {'RSS off/ex/fast MiB':>20} "
          "fast precision")
    for s in sides:
        m, med = s["matches"], s["median_s"]
        key = (s["model"], s["long_side"])
        mem = "/".join(f"{rss[key + (v,)]:.0f}" if key + (v,) in rss else "-"
                       for v in ("official", "exact", "fast"))
        print(f"{s['model']:5} {s['size']:9} {med['official']:10.3f} {med['exact']:8.3f} "
              f"{med['fast']:7.3f} {s['ratio_exact']:9.2f} {s['ratio_fast']:8.2f} "
              f"{str(m['official']) + '/' + str(m['exact']) + '/' + str(m['fast']):>15} "
              f"{str(s['coarse_identical_official']):>13} "
              f"{s['official_vs_exact']['within_1']:8.3f} {s['fast_vs_exact']['within_0.5']:11.3f} "
              f"{s['fast_vs_exact']['within_1']:9.3f} {mem:>20} {s['fast_precision']}", flush=True)


if __name__ == "__main__":
    main()
