"""A learning curve from protocol results: homography_cmp AUC@10 and match precision against
training steps (SIFT of the same runs as a line), as an SVG, a table and a compute estimate.

    python benchmarks/plot_learning_curve.py --runs 0:outputs/protocol/v4/protocol.json \\
        100:outputs/protocol/P2_000100/protocol.json ... --out casp_hloc/weights/learning_curve.svg \\
        [--seconds_per_step 2.5] [--start_steps 0]

The estimate fits AUC@10 = a + b log10(steps) by least squares over the runs with steps > 0 and
solves for SIFT's AUC@10; its uncertainty is the range of that solution over the slope's
one-standard-error interval. When the slope is not above zero by one standard error the curve
does not say what more compute buys; the optimistic end of the interval then gives a lower
bound (``steps_at_least``). ``--seconds_per_step`` turns steps into core-hours;
``--start_steps`` is added to every step count for the fit (the steps behind an initialisation);
``--min_step`` leaves the runs before it out of the fit (e.g. the dip of a fine-tuning arm).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def read_runs(specs: list[str]) -> list[dict]:
    rows = []
    for spec in specs:
        step, _, path = spec.partition(":")
        if not path:
            raise SystemExit(f"error: --runs takes STEP:path/to/protocol.json, got {spec!r}")
        res = json.loads(Path(path).read_text())
        cmp = res["parts"]["cmp"]["methods"]
        rows.append({"step": int(step), "label": res["label"], "auc10": cmp["casp"]["auc@10"],
                     "auc": [cmp["casp"][k] for k in ("auc@3", "auc@5", "auc@10")],
                     "precision": cmp["casp"]["precision@5"], "correct": cmp["casp"]["correct@5"],
                     "sift_auc10": cmp["sift"]["auc@10"], "sift_precision": cmp["sift"]["precision@5"],
                     "scannet": [res["parts"]["scannet"]["methods"]["casp"][k]
                                 for k in ("auc@5", "auc@10", "auc@20")] if "scannet" in res["parts"] else None})
    return sorted(rows, key=lambda r: r["step"])


def estimate(rows: list[dict], target: float, start_steps: int, min_step: int = 0) -> dict:
    """Least-squares fit of AUC@10 on log10(steps) over the runs from ``min_step`` on, and the
    steps where it reaches ``target``."""
    pts = [(math.log10(r["step"] + start_steps), r["auc10"]) for r in rows
           if r["step"] + start_steps > 0 and r["step"] >= min_step]
    if len(pts) < 3:
        return {"note": "fewer than 3 runs with steps > 0: no fit"}
    x, y = np.array(pts).T
    A = np.stack([np.ones_like(x), x], 1)
    coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = len(x) - 2
    sigma2 = float(np.sum((y - A @ coef) ** 2) / max(dof, 1))
    cov = sigma2 * np.linalg.inv(A.T @ A)
    a, b = coef
    se_b = math.sqrt(cov[1, 1])
    out = {"intercept": float(a), "slope_per_decade": float(b), "slope_se": se_b,
           "residual_sd": math.sqrt(sigma2), "n": len(x)}
    xm = float(np.mean(x))
    ym = a + b * xm

    def steps_at(slope):  # the line through the centroid with this slope
        return 10 ** (xm + (target - ym) / slope)

    if b - se_b <= 0:
        out["note"] = ("the slope is not above zero by one standard error: the curve does not "
                       "predict when SIFT's AUC@10 is reached")
        if b + se_b > 0:  # the optimistic end of the slope's interval bounds the steps below
            out["steps_at_least"] = steps_at(b + se_b)
        return out

    out.update({"steps_to_target": steps_at(b), "steps_low": steps_at(b + se_b),
                "steps_high": steps_at(b - se_b)})
    return out


def svg(rows: list[dict], path: Path) -> Path:
    """Two panels (AUC@10, precision) against log steps; SIFT dashed."""
    W, H, pad = 720, 300, 50
    steps = [max(r["step"], 1) for r in rows]
    lx0, lx1 = math.log10(min(steps)) - 0.1, math.log10(max(steps)) + 0.1
    panels = [("homography_cmp AUC@10", "auc10", "sift_auc10", 0.0, 40.0),
              ("match precision (< 5 px)", "precision", "sift_precision", 0.0, 0.6)]
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="11">',
             f'<rect width="{W}" height="{H}" fill="white"/>']
    pw = (W - 3 * pad) / 2
    for k, (title, key, sift_key, lo, hi) in enumerate(panels):
        x0 = pad + k * (pw + pad)
        y0, y1 = H - pad, pad

        def px(step):
            return x0 + (math.log10(max(step, 1)) - lx0) / (lx1 - lx0) * pw

        def py(v):
            return y0 - (v - lo) / (hi - lo) * (y0 - y1)

        parts.append(f'<text x="{x0 + pw / 2}" y="{pad - 15}" text-anchor="middle" font-weight="bold">{title}</text>')
        parts.append(f'<line x1="{x0}" y1="{y0}" x2="{x0 + pw}" y2="{y0}" stroke="black"/>')
        parts.append(f'<line x1="{x0}" y1="{y0}" x2="{x0}" y2="{y1}" stroke="black"/>')
        for frac in (0, 0.25, 0.5, 0.75, 1):
            v = lo + frac * (hi - lo)
            parts.append(f'<text x="{x0 - 5}" y="{py(v) + 4}" text-anchor="end">{v:g}</text>')
        for e in range(math.ceil(lx0), math.floor(lx1) + 1):
            parts.append(f'<text x="{px(10 ** e)}" y="{y0 + 15}" text-anchor="middle">{10 ** e}</text>')
        parts.append(f'<text x="{x0 + pw / 2}" y="{y0 + 32}" text-anchor="middle">training steps (log)</text>')
        sift = float(np.mean([r[sift_key] for r in rows]))
        parts.append(f'<line x1="{x0}" y1="{py(sift)}" x2="{x0 + pw}" y2="{py(sift)}" stroke="gray" '
                     f'stroke-dasharray="5,4"/><text x="{x0 + pw - 2}" y="{py(sift) - 4}" '
                     f'text-anchor="end" fill="gray">OpenCV SIFT</text>')
        pts = " ".join(f"{px(r['step']):.1f},{py(r[key]):.1f}" for r in rows)
        parts.append(f'<polyline points="{pts}" fill="none" stroke="#1f77b4" stroke-width="2"/>')
        for r in rows:
            parts.append(f'<circle cx="{px(r["step"]):.1f}" cy="{py(r[key]):.1f}" r="3" fill="#1f77b4"/>')
    parts.append("</svg>")
    path.write_text("\n".join(parts) + "\n")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", nargs="+", required=True, help="STEP:protocol.json, one per checkpoint")
    p.add_argument("--out", type=Path, default=None, help="SVG to write")
    p.add_argument("--seconds_per_step", type=float, default=None, help="for the compute estimate")
    p.add_argument("--start_steps", type=int, default=0, help="steps behind the initial weights")
    p.add_argument("--min_step", type=int, default=0,
                   help="fit only the runs from this step on (e.g. after an initial dip)")
    args = p.parse_args()
    rows = read_runs(args.runs)
    print("| step | label | cmp AUC@3/5/10 | precision / correct | ScanNet AUC@5/10/20 |")
    print("|---:|---|---|---|---|")
    for r in rows:
        sc = "-" if r["scannet"] is None else " / ".join(f"{v:.1f}" for v in r["scannet"])
        print(f"| {r['step']} | {r['label']} | {' / '.join(f'{v:.1f}' for v in r['auc'])} | "
              f"{r['precision']:.3f} / {r['correct']:.0f} | {sc} |")
    target = float(np.mean([r["sift_auc10"] for r in rows]))
    est = estimate(rows, target, args.start_steps, args.min_step)
    print(f"\nSIFT AUC@10 {target:.1f}; fit AUC@10 = a + b log10(steps + {args.start_steps}) over "
          f"steps >= {args.min_step}: "
          + json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in est.items()}))
    if "steps_at_least" in est and args.seconds_per_step:
        print(f"compute to reach SIFT's AUC@10: at least {est['steps_at_least'] * args.seconds_per_step / 3600:.3g} "
              f"core-hours (the slope's optimistic one-s.e. end) at {args.seconds_per_step:g} s per step")
    if "steps_to_target" in est and args.seconds_per_step:
        h = args.seconds_per_step / 3600
        print(f"compute to reach SIFT's AUC@10: {est['steps_to_target'] * h:.3g} core-hours "
              f"(range {est['steps_low'] * h:.3g}-{est['steps_high'] * h:.3g}) at "
              f"{args.seconds_per_step:g} s per step")
    if args.out:
        print(f"wrote {svg(rows, args.out)}")


if __name__ == "__main__":
    main()
