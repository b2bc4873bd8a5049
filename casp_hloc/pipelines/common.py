"""Helpers shared by the benchmark pipelines: per-step wall times, the run record that makes a
resumed run refuse another conf, and JSON outputs written atomically."""
from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from ..conf import merge
from ..datasets.common import read_manifest
from ..evaluate import THRESHOLDS, evaluate
from ..utils import io, records
from ..utils.poses import read_poses
from ..utils.cli import run_cli

logger = logging.getLogger("casp_hloc")


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (one trailing newline), atomically and durably."""
    return io.write_json(path, data, end="\n", indent=2, default=str)


class StepTimer:
    """Times the pipeline's steps (wall seconds) and rewrites ``path`` after each one, so an
    interrupted run still leaves the times of the finished steps."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.times: dict[str, float] = {}
        self.skipped: list[str] = []
        self._t0 = time.perf_counter()

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        logger.info("== step %s ==", name)
        t0 = time.perf_counter()
        yield
        self.times[name] = round(time.perf_counter() - t0, 3)
        logger.info("== step %s done in %.1f s ==", name, self.times[name])
        self.write()

    def skip(self, name: str) -> None:
        """Record a step skipped because its output exists (0 s)."""
        self.times[name] = 0.0
        self.skipped.append(name)
        logger.info("== step %s: output exists, skipped ==", name)
        self.write()

    def write(self) -> Path:
        data = {**self.times, "total": round(time.perf_counter() - self._t0, 3)}
        if self.skipped:
            data["skipped_steps"] = list(self.skipped)
        return write_json(self.path, data)


def resolve_conf(confs: Mapping[str, Mapping], conf: str | Mapping | None, mini: bool,
                 mini_preset: str, default_preset: str, what: str) -> tuple[str, dict]:
    """(preset name, resolved conf) from a preset name of ``confs``, a conf dict (overrides of
    ``default_preset``) or None (``mini_preset`` on the embedded dataset, else
    ``default_preset``)."""
    if conf is None:
        conf = mini_preset if mini else default_preset
    if isinstance(conf, str):
        if conf not in confs:
            raise ValueError(f"Unknown {what} pipeline conf {conf!r}; choose from {list(confs)}")
        return conf, merge(confs[conf], {})
    return "custom", merge(confs[default_preset], conf)


def resolve_dataset(dataset: Path | None, generate: Callable[[], Path], generator_id: str,
                    what: str, timer: StepTimer) -> tuple[Path, dict | None]:
    """The dataset folder (``generate()``, timed as step "dataset", when ``dataset`` is None)
    and its mini-dataset manifest (None for a real dataset); refuses another generator's
    mini dataset."""
    if dataset is None:
        with timer.step("dataset"):
            dataset = generate()
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise FileNotFoundError(f"The {what} dataset folder does not exist: {dataset}")
    manifest = read_manifest(dataset)
    if manifest is not None and manifest.get("generator") != generator_id:
        raise ValueError(f"{dataset} is a {manifest.get('generator')} dataset, not the {what} "
                         "dataset expected")
    return dataset, manifest


def check_single_process(readme: str) -> None:
    """The pipelines run in one process; under ``torchrun`` (WORLD_SIZE > 1) they refuse, since
    only :mod:`casp_hloc.match_pairs` shards its work (run its steps with torchrun first, then
    the pipeline, which finds the pairs matched)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        raise RuntimeError(f"The pipelines are not launched with torchrun (WORLD_SIZE={world}). "
                           "Run the matching steps with `torchrun -m casp_hloc.match_pairs ...` "
                           f"writing the same files, then the pipeline in one process ({readme}, "
                           "'Several GPUs').")


def check_run_record(path: Path, record: Mapping, overwrite: bool) -> None:
    """Write the run record (resolved conf + inputs) or, if one exists, refuse to continue a run
    made with another conf unless ``overwrite`` (the finished steps are never mixed)."""
    records.save_record(path, record, overwrite, subject=Path(path).parent,
                        action="redo it, or use another --outputs folder")


def recall_table(groups: Mapping[str, list[float]], thresholds) -> str:
    """A small text table: one row per query group, recall in percent per threshold."""
    head = "".join(f"{f'{t:g}m,{r:g}deg':>14}" for t, r in thresholds)
    rows = [f"{'':8}{head}"]
    for g, vals in groups.items():
        rows.append(f"{g:8}" + "".join(f"{100 * v:>13.1f}%" for v in vals))
    return "\n".join(rows)


def print_summary(results: Path, outputs: Path, thresholds) -> None:
    """CLI summary: the submission file, the recall table (when evaluated), wall time per step."""
    print(f"Submission file: {results}")
    eval_path = Path(outputs) / "eval.json"
    if eval_path.exists():
        ev = json.loads(eval_path.read_text())
        groups = {k: v for k, v in ev.items() if k != "thresholds"}
        print("Recall (fraction of queries within (m, deg)):")
        print(recall_table(groups, thresholds))
    timings = Path(outputs) / "timings.json"
    if timings.exists():
        print("Wall time per step (s): " + ", ".join(
            f"{k} {v:.1f}" for k, v in json.loads(timings.read_text()).items()
            if isinstance(v, (int, float))))


def evaluate_groups(dataset: Path, ground_truth: Mapping[str, str], results: Path, path: Path,
                    kind: str) -> dict:
    """Evaluate ``results`` against each group's ground-truth poses (``{group: file relative to
    dataset}``, in that order) with ``kind``'s thresholds (``"aachen"`` | ``"inloc"``); writes
    the recall to ``path`` and per-query errors beside it (``eval_details.json``)."""
    groups, details = {}, {}
    poses = read_poses(results)  # basenames, like the ground truth
    for group, gt_file in ground_truth.items():
        gt = read_poses(Path(dataset) / gt_file)
        if not gt:
            logger.warning("No %s queries in the ground truth %s: %s is not evaluated.", group,
                           gt_file, group)
            continue
        report = evaluate({k: v for k, v in poses.items() if k in gt}, gt, kind)
        groups[group] = report["recall"]
        details[group] = {k: report[k] for k in ("num_queries", "num_localized", "missing",
                                                   "median_rotation_deg", "median_translation_m")}
        details[group]["errors_deg_m"] = {k: list(v) for k, v in report["errors"].items()}
    write_json(path, {"thresholds": [list(t) for t in THRESHOLDS[kind]], **groups})
    write_json(Path(path).with_name("eval_details.json"), details)
    return groups


def finish(timer: StepTimer, results: Path, benchmark: str, kind: str, dataset: Path,
           manifest: Mapping | None, eval_path: Path) -> Path:
    """The pipelines' last steps: name the submission file, evaluate it when the dataset ships
    ground truth (the embedded mini datasets), write the step times; returns ``results``."""
    logger.info("Submission file (visuallocalization.net, %s): %s", benchmark, results)
    if manifest is not None and manifest.get("ground_truth"):
        with timer.step("evaluate"):
            groups = evaluate_groups(dataset, manifest["ground_truth"], results, eval_path, kind)
        logger.info("Recall on %s:\n%s", Path(dataset).name, recall_table(groups, THRESHOLDS[kind]))
    timer.write()
    return results


def add_common_arguments(parser, default_outputs: Path, confs, variants, mini_conf: str,
                         full_conf: str, default_variant: str = "default") -> None:
    """Arguments both pipeline CLIs share (their ``main`` keywords of the same names)."""
    parser.add_argument("--outputs", type=Path, default=default_outputs,
                        help="output folder, default: %(default)s")
    parser.add_argument("--conf", default=None, choices=list(confs),
                        help=f"preset (default: {mini_conf} on the mini dataset, else {full_conf})")
    parser.add_argument("--weights", default=None,
                        help="CasP weights: path or name (default: the shipped casp_hloc_lite)")
    parser.add_argument("--overwrite", action="store_true", help="redo every step")
    parser.add_argument("--dataset_root", "--dataset-root", type=Path, default=None,
                        help="where the embedded dataset is cached (default: <repo>/datasets)")
    parser.add_argument("--variant", default=default_variant, choices=list(variants),
                        help="size of the embedded dataset, default: %(default)s")
    parser.add_argument("overrides", nargs="*", default=[], help="conf overrides key.sub=value")


def pipeline_cli(parser, main, resolve_conf, is_mini, kind: str, argv=None,
                 report: Callable[[Any, dict], None] | None = None) -> Path:
    """Parse ``argv``, fold trailing ``key=value`` overrides into the resolved preset, run
    ``main`` and print the summary (``report(result, args)`` when given, else
    :func:`print_summary`)."""
    def conf_with_overrides(args: dict, overrides: dict) -> None:
        if overrides:
            mini = args["dataset"] is None or is_mini(args["dataset"])
            _, base = resolve_conf(args["conf"], mini)
            args["conf"] = merge(base, overrides)

    def summary(results: Path, args: dict) -> None:
        print_summary(results, Path(args["outputs"]), THRESHOLDS[kind])

    return run_cli(parser, main, conf_with_overrides, report or summary, argv)
