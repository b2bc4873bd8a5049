"""How well the fine stage refines ground-truth coarse matches (printed table).

Training-style synthetic homography pairs of a photo folder (``casp_hloc.train.data``) are fed to
the model in training mode with the ground-truth 1/8 matches (``spv_coarse_indices``), so the
coarse stage is taken out of the picture. For every image-0 fine grid point of every match with a
ground-truth target, the image-1 position predicted by the regressed window homography is
compared with the exact warp (network pixels of the 256 x 256 crops):

* ``regressed``: the model's window homography (what ``Lsub`` measures),
* ``identity``: no refinement (the coarse token centre plus the grid offset),
* ``translation oracle``: identity moved by the exact mean displacement of the window (the best
  a pure-translation refinement could do; the rest is scale / rotation inside the window).

The ``slope`` of the predicted against the true mean window displacement shows shrinkage (1 is
unbiased, 0 is no refinement). Pairs are a pure function of ``--seed``, so two weight files are
compared on the same pairs::

    python benchmarks/bench_fine_regression.py --weights casp_hloc_lite --photos datasets/train_photos
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def run(weights: str, photos: Path, pairs: int, seed: int, size: int) -> dict:
    from casp_hloc.conf import merge
    from casp_hloc.train import supervision
    from casp_hloc.train.data import HomographyPairs, collate
    from casp_hloc.train.losses import warped_grid
    from casp_hloc.train.trainer import batchnorm_eval, build_model, default_conf
    from casp_hloc.weights import infer_model_name, load_state_dict, resolve_weights

    path, _ = resolve_weights(weights)
    sd = load_state_dict(path)
    conf = merge(default_conf, {"model": infer_model_name(sd), "homography": {"size": (size, size), "seed": seed}})
    model = build_model(conf)
    model.load_state_dict(sd)
    model.train()  # training path: ground-truth coarse matches feed the fine stage
    batchnorm_eval(model)  # but inference BatchNorm statistics
    data = HomographyPairs(photos, conf["homography"], length=10**6)
    rng = np.random.default_rng(seed)
    errors: dict[str, list[torch.Tensor]] = {"regressed": [], "identity": [], "translation oracle": []}
    shifts = []
    for index in rng.choice(len(data), pairs, replace=False):
        batch = collate([data[int(index)]])
        spv = supervision.build(batch["samples"], data.size, max_fine=None)  # every GT match
        if spv["spv_coarse_indices"].shape[1] == 0:
            continue
        inputs = {"image0": batch["image0"], "image1": batch["image1"],
                  **{k: spv[k] for k in ("spv_prior0to1", "spv_prior1to0", "spv_coarse_indices")}}
        with torch.no_grad():
            out = model(inputs)
        coarse1 = out["points1_coarse"].float()
        warp, valid = spv["fine_warp"], spv["fine_target"] >= 0
        ident = warped_grid(torch.eye(3).expand(len(coarse1), 3, 3), coarse1)
        pred = warped_grid(out["fine_reg_homography"].float(), coarse1)
        n = valid.sum(1, keepdim=True).clamp(min=1)
        true_shift = ((warp - ident) * valid[..., None]).sum(1) / n
        pred_shift = ((pred - ident) * valid[..., None]).sum(1) / n
        for name, p in (("regressed", pred), ("identity", ident), ("translation oracle", ident + true_shift[:, None])):
            errors[name].append(torch.linalg.norm(p - warp, dim=-1)[valid])
        keep = valid.any(1)
        shifts.append(torch.cat([true_shift, pred_shift], 1)[keep])
    if not shifts:
        raise ValueError(f"No pair with ground-truth matches among {pairs} pairs of {photos}")
    table = {}
    for name, e in errors.items():
        e = torch.cat(e)
        table[name] = {"mean": float(e.mean()), "median": float(e.median()), "within_1px": float((e < 1).float().mean()),
                       "points": int(e.numel())}
    s = torch.cat(shifts).double().numpy()
    fit = {}
    for axis, label in ((0, "x"), (1, "y")):
        g, p = s[:, axis], s[:, 2 + axis]
        fit[label] = {"slope": float((g * p).sum() / max((g * g).sum(), 1e-12)), "corr": float(np.corrcoef(g, p)[0, 1])}
    return {"weights": str(path), "pairs": pairs, "seed": seed, "errors": table, "shift_fit": fit}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default="casp_hloc_lite", help="weights file or weights-table name")
    p.add_argument("--photos", type=Path, required=True, help="folder of photos (the training corpus or any other)")
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--size", type=int, default=256, help="crop side (network pixels)")
    p.add_argument("--num_threads", type=int, default=None)
    args = p.parse_args()
    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    r = run(args.weights, args.photos, args.pairs, args.seed, args.size)
    print(f"weights {r['weights']}, {r['pairs']} pairs (seed {r['seed']}), network pixels")
    print("| refinement | points | mean px | median px | < 1 px |")
    print("|---|---:|---:|---:|---:|")
    for name, e in r["errors"].items():
        print(f"| {name} | {e['points']} | {e['mean']:.3f} | {e['median']:.3f} | {100 * e['within_1px']:.0f} % |")
    print("mean window displacement, predicted vs true: " +
          ", ".join(f"{k}: slope {v['slope']:.2f}, corr {v['corr']:.2f}" for k, v in r["shift_fit"].items()))


if __name__ == "__main__":
    main()
