"""The weights evaluation protocol: one command, one JSON and one table, SIFT always in the same run.

    python benchmarks/protocol.py --weights W --label NAME [--quick] [--outputs outputs/protocol]
    python benchmarks/protocol.py --compare outputs/protocol/*/protocol.json   # arms side by side

Parts (reference data from ``../shared``, never used for training):

| part | data | CasP vs SIFT |
|---|---|---|
| ``cmp``, ``evd`` | ``homography_cmp_homogr`` (11 pairs), ``homography_evd`` (10) | mean corner error AUC@3/5/10 px (``casp_hloc.eval.homography``, 640 px, RANSAC 3 px) |
| ``scannet`` | ``relpose_scannet_superglue_samples`` | relative pose AUC@5/10/20 deg (``casp_hloc.eval.relpose``) |
| ``sfm`` (not with ``--quick``) | sacre_coeur (10 photos), fountain-P11, Herz-Jesus-P8 | ``reconstruct`` registered / points / track, camera-centre and rotation errors against the Strecha ground truth (``benchmarks/bench_sfm.py``: COLMAP's SIFT pipeline beside it) |

``--quick`` (the matcher parts only, a few minutes on 2 cores) is what training arms are compared
with; the full protocol decides whether a checkpoint may become the default. The result records
the issue's acceptance checks (``checks``: each criterion, the measured value, pass / fail).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from casp_hloc.eval import homography, relpose
from casp_hloc.utils import io

ROOT = Path(__file__).resolve().parents[1]

logger = logging.getLogger("casp_hloc")
SHARED = ROOT.parent / "shared"
SFM_DATASETS = ("sacre_coeur", "fountain-P11", "Herz-Jesus-P8")


def run_matchers(weights: str | None, out: Path, resize_max: int) -> dict:
    parts = {}
    for name, mod, rel in (("cmp", homography, "data/homography_cmp_homogr"),
                           ("evd", homography, "data/homography_evd"),
                           ("scannet", relpose, "data/relpose_scannet_superglue_samples")):
        t0 = time.perf_counter()
        res = mod.main(SHARED / rel, weights=weights, resize_max=resize_max, json_path=out / f"{name}.json")
        parts[name] = {"methods": res["methods"], "n_pairs": res["n_pairs"],
                       "time_s": round(time.perf_counter() - t0, 1)}
        logger.info("%s done in %.0f s", name, parts[name]["time_s"])
    return parts


def run_sfm(weights: str | None, out: Path, num_threads: int = 2) -> list[dict]:
    import bench_sfm

    argv = ["--outputs", str(out / "sfm"), "--datasets", *SFM_DATASETS, "--methods", "sift", "casp",
            "--num_threads", str(num_threads)]
    if weights:
        argv += ["--weights", str(weights)]
    return bench_sfm.main(argv)


def checks(result: dict) -> list[dict]:
    """The acceptance criteria of the default weights, evaluated on this run."""
    m = result["parts"]
    out = []

    def add(name, value, ok):
        out.append({"criterion": name, "value": value, "pass": bool(ok)})

    if "cmp" in m:
        c, s = m["cmp"]["methods"]["casp"], m["cmp"]["methods"]["sift"]
        add("cmp AUC@3 above SIFT's", f"{c['auc@3']:.1f} vs {s['auc@3']:.1f}", c["auc@3"] > s["auc@3"])
        add("cmp AUC@10 >= 40", f"{c['auc@10']:.1f}", c["auc@10"] >= 40)
    if "evd" in m:
        c = m["evd"]["methods"]["casp"]
        add("evd AUC above 0", f"{c['auc@3']:.1f}/{c['auc@5']:.1f}/{c['auc@10']:.1f}", c["auc@10"] > 0)
    rows = {(r["dataset"], r["method"]): r for r in result.get("sfm", [])}
    sc = rows.get(("sacre_coeur", "casp"))
    if sc is not None:
        add("sacre_coeur registers >= 9 with >= 1000 points",
            f"{sc.get('num_reg_images', 0)} images, {sc.get('num_points3D', 0)} points "
            f"({sc.get('num_points3D_track3', '?')} seen in >= 3 images)",
            sc.get("num_reg_images", 0) >= 9 and (sc.get("num_points3D") or 0) >= 1000)
    for ds in ("fountain-P11", "Herz-Jesus-P8"):
        c, s = rows.get((ds, "casp")), rows.get((ds, "sift"))
        if c is not None and s is not None:
            ce, se = c.get("median_center_error"), s.get("median_center_error")
            add(f"{ds} median centre error <= SIFT's", f"{ce} vs {se} m",
                ce is not None and se is not None and ce <= se)
    return out


def summary_rows(result: dict) -> list[tuple[str, ...]]:
    rows = []
    for part, keys in (("cmp", ("auc@3", "auc@5", "auc@10")), ("evd", ("auc@3", "auc@5", "auc@10")),
                       ("scannet", ("auc@5", "auc@10", "auc@20"))):
        if part not in result["parts"]:
            continue
        for method, s in result["parts"][part]["methods"].items():
            prec = f"{s['precision@5']:.3f} / {s['correct@5']:.0f}" if "precision@5" in s else "-"
            rows.append((result["label"], part, method, *(f"{s[k]:.1f}" for k in keys),
                         f"{s['matches']:.0f}", prec, f"{s['time']:.2f}"))
    return rows


def table(results: list[dict]) -> str:
    head = ("label", "data", "method", "AUC a", "AUC b", "AUC c", "matches", "precision <5 px / correct", "s/pair")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        lines += ["| " + " | ".join(row) + " |" for row in summary_rows(r)]
    lines.append("")
    lines.append("AUC a/b/c: @3/5/10 px for cmp and evd, @5/10/20 deg for scannet. Precision: mean share of "
                 "matches within 5 px of the ground-truth warp (original pixels), correct: median count per pair.")
    for r in results:
        for c in r.get("checks", []):
            lines.append(f"{r['label']}: [{'pass' if c['pass'] else 'FAIL'}] {c['criterion']}: {c['value']}")
    return "\n".join(lines)


def main(weights: str | None, label: str, outputs: Path, quick: bool = False, resize_max: int = 640,
         num_threads: int = 2) -> Path:
    """Run the protocol; ``num_threads`` bounds torch and COLMAP (1 for arms run side by side)."""
    if not SHARED.exists():
        raise SystemExit(f"{SHARED} is not available: the protocol needs the reference data")
    import torch

    torch.set_num_threads(num_threads)
    out = Path(outputs) / label
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = {"label": label, "weights": weights, "quick": quick, "resize_max": resize_max,
              "num_threads": num_threads, "parts": run_matchers(weights, out, resize_max)}
    if not quick:
        result["sfm"] = run_sfm(weights, out, num_threads)
    result["checks"] = checks(result)
    result["time_s"] = round(time.perf_counter() - t0, 1)
    path = out / "protocol.json"
    io.write_json(path, result, indent=2, default=str)
    print(table([result]))
    return path


def cli(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=None, help="weights file or name (default: the shipped default)")
    p.add_argument("--label", default="default", help="names the output folder and the table rows")
    p.add_argument("--outputs", type=Path, default=ROOT / "outputs" / "protocol")
    p.add_argument("--quick", action="store_true", help="matcher parts only (no SfM)")
    p.add_argument("--resize_max", type=int, default=640)
    p.add_argument("--num_threads", type=int, default=2, help="torch and COLMAP threads")
    p.add_argument("--compare", nargs="+", type=Path, default=None, metavar="JSON",
                   help="print earlier protocol.json results side by side (runs nothing)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s %(levelname)s] %(message)s")
    if args.compare:
        print(table([json.loads(Path(f).read_text()) for f in args.compare]))
        return
    main(args.weights, args.label, args.outputs, args.quick, args.resize_max, args.num_threads)


if __name__ == "__main__":
    cli()
