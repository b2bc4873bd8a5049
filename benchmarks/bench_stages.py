"""Where a CasP pair's time goes, stage by stage, against this CPU's arithmetic floor (prints a table).

    python benchmarks/bench_stages.py [--images IMG0 IMG1] [--size 640] [--threads 2]
        [--runs 5] [--variants exact fast_fp32 fast] [--weights W]

For each variant (``exact``: the official float32 path; ``fast_fp32``: ``CasP.fast(bf16=False)``;
``fast``: ``CasP.fast()``, bf16 only where the CPU has it natively; ``fast_dense``,
``fast_unfused``, ``fast_nosdpa``, ``fast_nchw``: fast_fp32 without one of its parts) the
top-level stages of the model are timed with forward hooks over ``--runs`` forwards of one pair
(medians of each stage and of the whole forward; 1 warm-up), and their FLOPs counted with ``torch.utils.flop_counter`` (matmuls,
convolutions, attention; elementwise work is not counted). The floor of a stage is its FLOPs at
the rate this CPU reaches on large float32 kernels: a 2048^3 matmul and a 3x3 convolution of 64
channels at 1/2 resolution, measured in the same process with the same threads. ``per`` says
whether a stage runs once per image (an encoder cache does it once per image of a run) or once
per pair. Default images: the first two sacre_coeur photos when ``../shared`` is there, else
the built-in demo pair.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
SACRE_COEUR = REPO.parent / "shared" / "datasets" / "sacre_coeur" / "mapping"
PER_IMAGE = ("low_level_encoder", "high_level_encoder")
VARIANTS = {
    "exact": None,
    "fast": {},
    "fast_fp32": {"bf16": False},
    "fast_dense": {"bf16": False, "sparse_fine": False},
    "fast_unfused": {"bf16": False, "fuse": False},
    "fast_nosdpa": {"bf16": False, "sdpa": False},
    "fast_nchw": {"bf16": False, "channels_last": False},
}


def load_pair(args):
    from casp_hloc.match_image_pair import demo_pair
    from casp_hloc.utils.image import read_image

    if args.images:
        return [read_image(p, grayscale=True) for p in args.images]
    if SACRE_COEUR.is_dir():
        names = sorted(SACRE_COEUR.iterdir())[:2]
        return [read_image(p, grayscale=True) for p in names]
    return list(demo_pair())


def rates(threads: int) -> dict[str, float]:
    """GFLOP/s of a large float32 matmul and of a 3x3 conv (64 -> 64 channels, 320 x 240)."""
    a = torch.rand(2048, 2048)
    x = torch.rand(1, 64, 240, 320)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).eval()
    out = {}
    with torch.inference_mode():
        for name, fn, flops in (("matmul", lambda: a @ a, 2 * 2048 ** 3),
                                ("conv3x3", lambda: conv(x), 2 * 64 * 64 * 9 * 240 * 320)):
            fn()
            times = []
            for _ in range(5):
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
            out[name] = flops / min(times) / 1e9
    return out


class StageTimer:
    """Forward hooks on the model's top-level children: wall seconds per stage and call."""

    def __init__(self, model: torch.nn.Module):
        self.times: dict[str, list[float]] = {}
        self._t0: dict[str, float] = {}
        self.handles = []
        for name, module in model.named_children():
            self.handles.append(module.register_forward_pre_hook(self._start(name)))
            self.handles.append(module.register_forward_hook(self._stop(name)))

    def _start(self, name):
        def hook(_m, _inp):
            self._t0[name] = time.perf_counter()
        return hook

    def _stop(self, name):
        def hook(_m, _inp, _out):
            self.times.setdefault(name, []).append(time.perf_counter() - self._t0[name])
        return hook

    def reset(self) -> None:
        self.times = {}


def stage_flops(model, data) -> dict[str, float]:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(data)
    flops = {}
    for key, ops in counter.get_flop_counts().items():
        parts = key.split(".")
        if len(parts) == 2:  # "CasP.<stage>"
            flops[parts[1]] = float(sum(ops.values()))
    flops["total"] = float(counter.get_total_flops())
    return flops


def run_variant(name: str, args, images) -> dict:
    from casp_hloc.matchers import CasPMatcher

    m = CasPMatcher(args.weights, resize_max=args.size, threshold=args.threshold)
    if VARIANTS[name] is not None:
        m.model.fast(**VARIANTS[name])
    (i0, _), (i1, _) = m.prepare(images[0]), m.prepare(images[1])
    data = {"image0": torch.from_numpy(i0)[None, None], "image1": torch.from_numpy(i1)[None, None]}
    timer = StageTimer(m.model)
    totals: list[float] = []
    runs: dict[str, list[float]] = {}
    with torch.inference_mode():
        m.model(data)
        for _ in range(args.runs):
            timer.reset()
            t = time.perf_counter()
            out = m.model(data)
            totals.append(time.perf_counter() - t)
            per_run = {k: sum(v) for k, v in timer.times.items()}
            per_run["(between stages)"] = totals[-1] - sum(per_run.values())
            for k, v in per_run.items():
                runs.setdefault(k, []).append(v)
    for h in timer.handles:
        h.remove()
    stages = {k: statistics.median(v) for k, v in runs.items()}
    rest = stages.pop("(between stages)")
    return {"variant": name, "total": statistics.median(totals), "stages": stages, "rest": rest,
            "flops": stage_flops(m.model, data), "matches": int(out["scores"].shape[0]),
            "size": i0.shape[::-1], "precision": m.model.precision}


def main(argv=None) -> None:
    from casp_hloc.utils import cpu

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", nargs=2, type=Path, default=None)
    p.add_argument("--size", type=int, default=640, help="resize_max (long side)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--variants", nargs="+", default=["exact", "fast_fp32", "fast"],
                   choices=list(VARIANTS))
    p.add_argument("--weights", default=None, help="default: the shipped weights")
    p.add_argument("--threshold", type=float, default=None,
                   help="coarse threshold (default: the weights' own)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    images = load_pair(args)
    rate = rates(args.threads)
    best = max(rate.values())
    print(f"CPU: {cpu.describe()}; {args.threads} thread(s); float32 rates: matmul "
          f"{rate['matmul']:.1f} GFLOP/s, conv3x3 {rate['conv3x3']:.1f} GFLOP/s (floor uses "
          f"{best:.1f})\n")
    for name in args.variants:
        r = run_variant(name, args, images)
        w, h = r["size"]
        print(f"### {name} ({r['precision']}), {w}x{h}, {r['matches']} matches, "
              f"total {r['total']:.3f} s per pair, {r['flops']['total'] / 1e9:.1f} GFLOP counted\n")
        print("| stage | per | s | share | GFLOP | floor s | s / floor |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for stage, t in sorted(r["stages"].items(), key=lambda kv: -kv[1]):
            g = r["flops"].get(stage, 0.0) / 1e9
            floor = g / best
            ratio = f"{t / floor:.1f}" if floor > 0 else "-"
            print(f"| {stage} | {'image (x2)' if stage in PER_IMAGE else 'pair'} | {t:.3f} | "
                  f"{100 * t / r['total']:.0f} % | {g:.2f} | {floor:.3f} | {ratio} |")
        rest = r["rest"]
        print(f"| (between stages) | pair | {rest:.3f} | {100 * rest / r['total']:.0f} % | - | - | - |")
        enc = sum(r["stages"].get(s, 0.0) for s in PER_IMAGE)
        print(f"\nper-image stages {enc:.3f} s ({100 * enc / r['total']:.0f} % of the pair; an "
              f"image encoded once serves all its pairs), floor of the whole pair "
              f"{r['flops']['total'] / 1e9 / best:.3f} s\n", flush=True)


if __name__ == "__main__":
    main()
