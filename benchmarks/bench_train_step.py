"""Training throughput on this machine: seconds per optimisation step and pairs per second of the
lite model for the options that could pay on CPU.

    python benchmarks/bench_train_step.py --data_dir datasets/train_photos [--threads 2] [--steps 6]
        [--variants fp32 bf16 bf16_channels_last bf16_compile bf16_192x2 bf16_distill]

Every variant runs the real step of ``casp_hloc.train`` (supervision, forward, loss, backward, AdamW)
on the same pre-built batches, after warm-up steps (compilation included there, reported apart).
Run on a quiet machine: nothing else may use the cores.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from casp_hloc.conf import merge
from casp_hloc.train import supervision
from casp_hloc.train.data import HomographyPairs, collate
from casp_hloc.train.losses import casp_loss
from casp_hloc.train.trainer import build_distillation, build_model, default_conf, distillation_loss

ROOT = Path(__file__).resolve().parents[1]

VARIANTS = {
    # name: (crop side, batch, autocast bf16, channels_last, compile, distill teacher)
    "fp32": (256, 1, False, False, False, None),
    "bf16": (256, 1, True, False, False, None),
    "bf16_channels_last": (256, 1, True, True, False, None),
    "bf16_compile": (256, 1, True, False, True, None),
    "bf16_192x2": (192, 2, True, False, False, None),
    "bf16_distill": (256, 1, True, False, False, "xfeat"),
}


def batches(data_dir: Path, side: int, batch: int, n: int, max_fine: int = 512):
    ds = HomographyPairs(data_dir, {"size": (side, side), "seed": 0}, length=10000)
    out = []
    for s in range(n):
        b = collate([ds[s * batch + k] for k in range(batch)])
        spv = supervision.build(b["samples"], ds.size, max_fine, np.random.default_rng([0, s]))
        out.append((b, spv))
    return out


def run(name: str, data_dir: Path, steps: int, warmup: int) -> dict:
    side, batch, bf16, channels_last, compile_, teacher = VARIANTS[name]
    conf = merge(default_conf, {"distill": {"teacher": teacher}, "max_fine": 512})
    torch.manual_seed(0)
    model = build_model(conf)
    model.train()
    tch, heads = build_distillation(conf, model, torch.device("cpu")) if teacher else (None, None)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    fwd = torch.compile(model) if compile_ else model
    params = list(model.parameters()) + ([] if heads is None else list(heads.parameters()))
    opt = torch.optim.AdamW(params, lr=1e-4)
    items = batches(data_dir, side, batch, warmup + steps)
    times = []
    for k, (b, spv) in enumerate(items):
        t0 = time.perf_counter()
        data = {"image0": b["image0"], "image1": b["image1"],
                **{key: spv[key] for key in ("spv_prior0to1", "spv_prior1to0", "spv_coarse_indices")}}
        if channels_last:
            data["image0"] = data["image0"].contiguous(memory_format=torch.channels_last)
            data["image1"] = data["image1"].contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = fwd(data)
        loss, logs = casp_loss(out, spv)
        if tch is not None:
            loss = loss + distillation_loss(tch, heads, data, out, conf["distill"], logs)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    warm, timed = times[:warmup], times[warmup:]
    med = statistics.median(timed)
    return {"variant": name, "crop": side, "batch": batch, "s_per_step": med, "pairs_per_s": batch / med,
            "warmup_s": sum(warm)}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data_dir", type=Path, required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    from casp_hloc.utils import cpu

    print(f"CPU: {cpu.describe()}")
    print(f"| variant | crop | batch | s/step | pairs/s | warm-up s |  ({args.threads} threads, "
          f"median of {args.steps} steps)")
    print("|---|---|---|---|---|---|")
    for name in args.variants:
        try:
            r = run(name, args.data_dir, args.steps, args.warmup)
        except Exception as e:  # e.g. torch.compile without a working C++ toolchain
            print(f"| {name} | failed: {type(e).__name__}: {str(e).splitlines()[0][:120]} |")
            continue
        rows.append(r)
        print(f"| {name} | {r['crop']} | {r['batch']} | {r['s_per_step']:.3f} | {r['pairs_per_s']:.2f} | "
              f"{r['warmup_s']:.1f} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
