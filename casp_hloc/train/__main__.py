"""``python -m casp_hloc.train``: train / resume CasP, or export a checkpoint as fp16 weights."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..conf import merge, parse_overrides
from .trainer import confs, default_conf, export, main
from ..utils.cli import parse_args, run as run_cli_main


def cli(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m casp_hloc.train", description=__doc__)
    p.add_argument("--conf", default="lite_homography_cpu", choices=sorted(confs))
    p.add_argument("--data_dir", type=Path, help="folder of photos (homography) or MegaDepth root")
    p.add_argument("--run_dir", type=Path, help="output folder (last.pt, latest_fp16.pth, log.jsonl, conf.json)")
    p.add_argument("--scene_info_dir", type=Path, default=None, help="MegaDepth scene-info .npz folder")
    p.add_argument("--time_budget", type=float, default=None, help="seconds; stop cleanly and save")
    p.add_argument("--cpu_budget", type=float, default=None,
                   help="CPU seconds of the whole run (across resumes); stop cleanly and save")
    p.add_argument("--max_steps", type=int, default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--device", default=None)
    p.add_argument("--num_threads", type=int, default=None)
    p.add_argument("--export_path", type=Path, default=None, help="write fp16 weights here at the end")
    p.add_argument("--init_weights", default=None,
                   help="start from these weights (file or weights-table name) with a fresh optimizer")
    p.add_argument("--lr_on_extend", choices=["continue", "restart"], default="continue",
                   help="a resumed run with a larger --max_steps: decay from the current lr (continue) "
                        "or recompute warm-up + cosine over the new horizon (restart)")
    p.add_argument("--export_checkpoint", type=Path, default=None,
                   help="only export this checkpoint to --export_path (no training)")
    p.add_argument("overrides", nargs="*", help="conf overrides key.sub=value, e.g. lr=5e-4 homography.size=[320,320]")
    args = parse_args(p, argv)
    if args.export_checkpoint is not None:
        if args.export_path is None:
            p.error("--export_checkpoint needs --export_path")
        print(export(args.export_checkpoint, args.export_path))
        return
    if args.data_dir is None or args.run_dir is None:
        p.error("--data_dir and --run_dir are required for training")
    conf = merge(merge(default_conf, confs[args.conf]), parse_overrides(args.overrides))
    out = main(conf, args.data_dir, args.run_dir, scene_info_dir=args.scene_info_dir,
               time_budget=args.time_budget, max_steps=args.max_steps, resume=args.resume,
               overwrite=args.overwrite, device=args.device, num_threads=args.num_threads,
               export_path=args.export_path, init_weights=args.init_weights, lr_on_extend=args.lr_on_extend,
               cpu_budget=args.cpu_budget)
    print(out)


if __name__ == "__main__":
    run_cli_main(cli)
