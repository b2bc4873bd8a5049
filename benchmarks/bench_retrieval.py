"""Retrieval pairs vs exhaustive matching: recall of the covisible pairs and the time saved.

    python benchmarks/bench_retrieval.py [--scenes lund_street fountain-P11 Herz-Jesus-P25]
        [--k 3 5 10] [--min_shared 30] [--outputs outputs/retrieval]

Ground truth per scene: the covisible pairs of a COLMAP SIFT reconstruction of its photos
(pairs sharing at least ``--min_shared`` 3D points; ``colmap_sift.sift_reconstruct``, made once
into ``--outputs``), or, where that model registers under 80 % of the images, the pairs that
exhaustive SIFT matching verified with at least ``--min_shared`` inliers (the table names the
rule). For each k (``casp_hloc.extract_global`` + ``casp_hloc.pairs_from_retrieval``, a pair counts
in either direction): precision = covisible among the retrieved pairs, recall of the k best =
found among each image's k most covisible partners (what an ideal top-k could return), recall
of all = covisible pairs found (bounded by the pair count where most pairs overlap), the
number of pairs to match against exhaustive matching, and the descriptor time; with
``--pair_seconds`` (the measured matching time per pair of the reconstruct preset on this
machine) also the matching time of exhaustive and top-k pairs.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from casp_hloc.utils.image import list_images

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
logger = logging.getLogger("casp_hloc")

SCENES = {
    "lund_street": SHARED / "data" / "multiview_lund_street" / "images",
    "fountain-P11": SHARED / "data" / "multiview_strecha" / "fountain-P11" / "images",
    "Herz-Jesus-P25": SHARED / "data" / "multiview_strecha" / "Herz-Jesus-P25" / "images",
    "sacre_coeur": SHARED / "datasets" / "sacre_coeur" / "mapping",
}


def covisible_pairs(images: Path, out: Path, min_shared: int, threads: int = 2
                    ) -> tuple[dict, int, str]:
    """Unordered covisible pairs ``{(a, b): shared points or inliers}`` and the number of images
    the SIFT model registers. The pairs:
    those sharing at least ``min_shared`` 3D points of the largest SIFT model when it registers
    at least 80 % of the images; otherwise (e.g. a forward-moving street sequence where
    COLMAP's initialisation finds no wide enough pair) the pairs that exhaustive SIFT matching
    verified with at least ``min_shared`` inliers. The third value names the rule used."""
    from casp_hloc import colmap

    done = out / "largest.txt"
    if not done.exists():
        from colmap_sift import sift_reconstruct

        res = sift_reconstruct(images, out, num_threads=threads)
        best = max(res["models"], key=lambda m: m[1]["num_reg_images"]) if res["models"] else None
        done.write_text(str(best[0]) if best else "")
    n = len(list_images(images))
    model = done.read_text().strip()
    rec = colmap.read_model(model) if model else None
    n_reg = sum(im.registered for im in rec.images.values()) if rec is not None else 0
    if rec is None or n_reg < 0.8 * n:
        pairs = colmap.verified_pairs(out / "database.db", min_shared)
        return pairs, n_reg, f"SIFT-verified pairs, >= {min_shared} inliers"
    seen = {im.name: set(im.point3D_ids[im.point3D_ids >= 0].tolist())
            for im in rec.images.values() if im.registered}
    names = sorted(seen)
    shared = {(a, b): len(seen[a] & seen[b]) for i, a in enumerate(names) for b in names[i + 1:]}
    pairs = {p: n for p, n in shared.items() if n >= min_shared}
    return pairs, n_reg, f"SIFT model, >= {min_shared} shared points"


def oracle_pairs(truth: dict, k: int) -> set:
    """Each image's ``k`` most covisible partners (most shared points / inliers): the pairs an
    ideal top-k retrieval would return (the bar that top-k can reach at all)."""
    partners: dict[str, list] = {}
    for (a, b), n in truth.items():
        partners.setdefault(a, []).append((-n, b))
        partners.setdefault(b, []).append((-n, a))
    return {tuple(sorted((a, b))) for a, lst in partners.items() for _, b in sorted(lst)[:k]}


def run_scene(name: str, images: Path, out: Path, ks: list[int], min_shared: int,
              threads: int = 2) -> dict:
    from casp_hloc import extract_global, pairs_from_retrieval
    from casp_hloc.utils.parsers import parse_retrieval

    truth, n_reg, rule = covisible_pairs(images, out / "sift", min_shared, threads)
    n = len(list_images(images))
    t0 = time.perf_counter()
    desc = extract_global.main({}, images, out, overwrite=True)
    t_desc = time.perf_counter() - t0
    row = {"scene": name, "images": n, "sift_registered": n_reg, "truth": rule,
           "covisible_pairs": len(truth),
           "exhaustive_pairs": n * (n - 1) // 2, "descriptor_s": round(t_desc, 1), "k": {}}
    for k in ks:
        got = parse_retrieval(pairs_from_retrieval.main(desc, out / f"pairs-top{k}.txt", k))
        found = {tuple(sorted((q, d))) for q, dbs in got.items() for d in dbs}
        best = oracle_pairs(truth, k)
        row["k"][k] = {"pairs": len(found), "recall": len(found & set(truth)) / max(len(truth), 1),
                       "precision": len(found & set(truth)) / max(len(found), 1),
                       "recall_best": len(found & best) / max(len(best), 1)}
    logger.info("%s: %s", name, row)
    return row


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", nargs="+", default=["lund_street", "fountain-P11", "Herz-Jesus-P25"],
                   choices=sorted(SCENES))
    p.add_argument("--k", type=int, nargs="+", default=[3, 5, 10])
    p.add_argument("--min_shared", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--outputs", type=Path, default=ROOT / "outputs" / "retrieval")
    p.add_argument("--pair_seconds", type=float, default=None,
                   help="matching seconds per pair on this machine (adds matching-time columns)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(levelname)s] %(message)s")
    import torch

    torch.set_num_threads(args.threads)
    rows = [run_scene(s, SCENES[s], args.outputs / s, args.k, args.min_shared, args.threads)
            for s in args.scenes]
    from casp_hloc.utils import io

    io.write_text(args.outputs / "retrieval.json", json.dumps(rows, indent=1))
    ks, t = args.k, args.pair_seconds
    from casp_hloc.utils import cpu

    print(f"CPU: {cpu.describe()}")
    print("| scene | images | covisible pairs (rule) | exhaustive pairs | "
          + " | ".join(f"top-{k}: pairs / precision / recall of the {k} best / recall of all"
                       for k in ks) + " | descriptors (s) |"
          + ("".join([" matching exhaustive (min) |"] + [f" matching top-{k} (min) |" for k in ks])
             if t else ""))
    print("|" + "---|" * (5 + len(ks) + ((1 + len(ks)) if t else 0)))
    for r in rows:
        cells = [f"{c['pairs']} / {c['precision']:.2f} / {c['recall_best']:.2f} / {c['recall']:.2f}"
                 for c in (r["k"][k] for k in ks)]
        line = (f"| {r['scene']} | {r['images']} | {r['covisible_pairs']} ({r['truth']}) | "
                f"{r['exhaustive_pairs']} | " + " | ".join(cells) + f" | {r['descriptor_s']} |")
        if t:
            line += "".join(f" {n * t / 60:.1f} |" for n in
                            [r["exhaustive_pairs"]] + [r["k"][k]["pairs"] for k in ks])
        print(line)
    return rows


if __name__ == "__main__":
    main()
