"""CasP training loop: AdamW, warm-up + cosine LR, fixed seeds, resumable checkpoints.

The data order is a pure function of ``(seed, step)``, so a run resumed from a checkpoint (model,
optimizer, step and RNG states) continues exactly as the uninterrupted run would have.
Checkpoints are written atomically and durably (:mod:`casp_hloc.utils.io`); ``time_budget`` stops cleanly and saves.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import random
import signal
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..conf import fingerprint, merge
from ..utils import io, records
from . import supervision
from .data import HomographyPairs, MegaDepthPairs, MixedPairs, SyntheticScenePairs, collate, homography_defaults
from .losses import casp_loss, loss_defaults
from .multiview import TrackPairs, multiview_defaults
from .teachers import distill_defaults
from .weights_io import crop_size, export, load_init_weights, save_atomic, weights_file, weights_metadata

logger = logging.getLogger("casp_hloc")

default_conf = {
    "model": "casp_lite",
    "model_overrides": {},  # passed to casp_config(...) overrides (tests: tiny models)
    "dataset": "homography",  # "homography" | "megadepth" | "synthetic" | "multiview"
    "homography": dict(homography_defaults),
    "megadepth": {"size": (320, 256), "min_overlap": 0.1, "max_overlap": 0.7, "max_pairs_per_scene": None},
    "synthetic": {"size": (256, 192), "num_scenes": 8, "views_per_scene": 16,
                  "photo_textures": False},  # textures cut from the data_dir photos (else procedural)
    "mix_synthetic": 0.0,  # homography dataset: fraction of pairs replaced by 3D scene pairs
                           # (rendered at the homography size, real parallax and occlusion)
    "multiview": dict(multiview_defaults),  # real photo pairs with sparse ground truth: the
                                            # tracks of COLMAP models (casp_hloc.train.multiview)
    "mix_multiview": 0.0,  # homography dataset: fraction of pairs replaced by multiview pairs
    "pairs_per_photo": 1000,  # virtual dataset length = photos * this (homography)
    "batch_size": 1,
    "lr": 3e-4,  # for batch 1 (larger rates diverge early at this batch size)
    "min_lr_ratio": 0.05,
    "warmup_steps": 200,
    "max_steps": 20000,  # also the cosine horizon
    "weight_decay": 0.05,
    "grad_clip": 1.0,
    "max_fine": 128,  # GT coarse matches per pair sent to the fine stage
    "position_offset": 0,  # position-robust training: each image reads the 1/8 positional table at
                           # a random (row, col) offset in [0, this] tokens, so small crops see the
                           # table's positions up to crop/8 + this (0: the official (0, 0) window)
    "freeze": [],  # top-level model modules kept fixed (weights and BatchNorm statistics), e.g. the
                   # coarse part for a fine-stage-only phase: no backward through them (faster steps)
    "num_workers": 0,  # data worker processes (0: in the training process); any value gives the same batches
    "loss": dict(loss_defaults),
    "distill": dict(distill_defaults),  # teacher feature distillation (training only, the train extra)
    "seed": 0,
    "amp": "bf16",  # CUDA only: "bf16" | "fp16" | None
    "cpu_amp": None,  # CPU autocast: "bf16" pays off on CPUs with AMX / AVX512-BF16 (1.35x here), None: float32
    "log_every": 10,
    "checkpoint_every_s": 600.0,
    "checkpoint_every_steps": None,
    "keep_steps": [],  # steps whose fp16 weights are also kept as run_dir/keep/step_NNNNNN.pth
                       # (checkpoints for a learning curve; last.pt is overwritten)
}

confs = {
    # lite model on synthetic homographies of photos, sized for ~1.5 CPU cores
    "lite_homography_cpu": {"model": "casp_lite", "batch_size": 1,
                            "homography": {"size": (256, 256)}, "lr": 3e-4, "warmup_steps": 200,
                            "max_steps": 5000},
    # same data, bigger crops and batches for one GPU
    "lite_homography_gpu": {"model": "casp_lite", "batch_size": 8,
                            "homography": {"size": (480, 480)}, "lr": 1e-3, "warmup_steps": 300,
                            "max_steps": 20000, "max_fine": 512, "checkpoint_every_s": 120.0,
                            "num_workers": 8},
    "lite_megadepth": {"model": "casp_lite", "dataset": "megadepth", "batch_size": 2, "lr": 5e-4,
                       "max_steps": 100000, "max_fine": 256},
}


def lr_at(step: int, conf: dict, segment: dict | None = None) -> float:
    """Linear warm-up then cosine decay to ``min_lr_ratio * lr`` at ``max_steps``.

    ``segment`` ``{"start_step": s, "start_lr": l}`` (set when a resumed run extends ``max_steps``)
    replaces that by a cosine from ``l`` at step ``s`` down to the same floor at ``max_steps``, so an
    extension continues at the learning rate it stopped at instead of jumping back up.
    """
    base, warm, total = conf["lr"], max(1, conf["warmup_steps"]), max(1, conf["max_steps"])
    if segment is None and step < warm:
        return base * (step + 1) / warm
    s0, top = (warm, base) if segment is None else (int(segment["start_step"]), float(segment["start_lr"]))
    t = min(1.0, max(0.0, (step - s0) / max(1, total - s0)))
    lo = base * conf["min_lr_ratio"]
    return lo + 0.5 * (top - lo) * (1 + math.cos(math.pi * t))


def build_model(conf: dict):
    from ..models.casp import CasP, casp_config

    cfg = casp_config(conf["model"], **conf["model_overrides"]) if conf["model_overrides"] else casp_config(conf["model"])
    return CasP(cfg)


def pe_offsets(step: int, conf: dict) -> dict:
    """``{"pe_offset0": (row, col), "pe_offset1": ...}`` of training step ``step`` (a pure function
    of the seed and the step, so resumed runs draw the same); empty when position_offset is 0."""
    top = int(conf["position_offset"])
    if top <= 0:
        return {}
    o = np.random.default_rng([conf["seed"], step, 8]).integers(0, top + 1, size=(2, 2))
    return {"pe_offset0": tuple(int(v) for v in o[0]), "pe_offset1": tuple(int(v) for v in o[1])}


def batchnorm_eval(module: torch.nn.Module) -> None:
    """Put every BatchNorm layer of ``module`` in eval mode (running statistics used, not updated)."""
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def freeze_modules(model: torch.nn.Module, names) -> list[str]:
    """Fix the parameters of the named top-level modules (``requires_grad=False``) and put their
    BatchNorm layers in eval mode (call again after every ``model.train()``). Returns the names."""
    children = dict(model.named_children())
    unknown = [n for n in names if n not in children]
    if unknown:
        raise ValueError(f"freeze: unknown model modules {unknown}; the model has {sorted(children)}")
    for n in names:
        children[n].requires_grad_(False)
        batchnorm_eval(children[n])
    return list(names)


def build_dataset(conf: dict, data_dir: Path, scene_info_dir: Path | None = None):
    syn = conf["synthetic"]

    def scenes(size) -> SyntheticScenePairs:
        return SyntheticScenePairs(size=size, num_scenes=syn["num_scenes"], views_per_scene=syn["views_per_scene"],
                                   seed=conf["seed"], photo_dir=data_dir if syn["photo_textures"] else None)

    if conf["dataset"] == "homography":
        files = HomographyPairs(data_dir, conf["homography"]).files
        base = HomographyPairs(data_dir, conf["homography"], length=len(files) * conf["pairs_per_photo"])
        if conf["mix_synthetic"] > 0:
            base = MixedPairs(base, scenes(base.size), conf["mix_synthetic"], conf["seed"])
        if conf["mix_multiview"] > 0:
            real = TrackPairs(conf["multiview"], base.size, length=len(base))
            base = MixedPairs(base, real, conf["mix_multiview"], conf["seed"] + 1)
        return base
    if conf["dataset"] == "megadepth":
        if scene_info_dir is None:
            raise ValueError("dataset 'megadepth' needs scene_info_dir (LoFTR-style scene-info .npz folder)")
        m = conf["megadepth"]
        return MegaDepthPairs(data_dir, scene_info_dir, size=m["size"], min_overlap=m["min_overlap"],
                              max_overlap=m["max_overlap"], max_pairs_per_scene=m["max_pairs_per_scene"],
                              seed=conf["seed"])
    if conf["dataset"] == "synthetic":
        return scenes(syn["size"])
    if conf["dataset"] == "multiview":
        return TrackPairs(conf["multiview"], conf["homography"]["size"],
                          repeats=conf["pairs_per_photo"])
    raise ValueError(f"Unknown dataset '{conf['dataset']}' (homography | megadepth | synthetic | "
                     "multiview)")


def build_distillation(conf: dict, model: torch.nn.Module, dev: torch.device):
    """``(teacher, heads)`` for ``conf['distill']`` (both None when no teacher is set)."""
    d = conf["distill"]
    if not d["teacher"]:
        return None, None
    from .teachers import DistillHeads, load_teacher, student_channels

    teacher = load_teacher(d["teacher"]).to(dev)
    heads = DistillHeads(student_channels(model, d["levels"]), teacher.channels).to(dev)
    logger.info("Distilling %s into CasP levels %s (weight %g)", d["teacher"], list(d["levels"]), d["weight"])
    return teacher, heads


def distillation_loss(teacher, heads, data: dict, out: dict, dconf: dict, logs: dict) -> torch.Tensor:
    """Weighted sum of the per-level cosine losses; adds ``dist<stride>`` terms to ``logs``."""
    from .teachers import student_maps

    target = torch.cat([teacher(data["image0"]), teacher(data["image1"])])
    losses = heads(student_maps(out, dconf["levels"]), target)
    for s, v in losses.items():
        logs[f"dist{s}"] = float(v.detach())
    total = sum(losses.values())
    logs["loss"] = logs["loss"] + dconf["weight"] * float(total.detach())
    return dconf["weight"] * total


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> list[int]:
    """Dataset indices of batch ``step``: epochs of seeded permutations, a pure function of step."""
    out = []
    for k in range(step * batch_size, (step + 1) * batch_size):
        epoch, pos = divmod(k, n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.append(int(perm[pos]))
    return out


class StepBatches(torch.utils.data.Dataset):
    """Item ``k`` = the batch and supervision of training step ``first_step + k``: a pure function
    of the step, so worker processes produce exactly the batches of the in-process loop."""

    def __init__(self, dataset, conf: dict, first_step: int):
        self.dataset, self.conf, self.first_step = dataset, conf, first_step

    def __len__(self) -> int:
        return max(0, self.conf["max_steps"] - self.first_step)

    def __getitem__(self, k: int) -> tuple[dict, dict]:
        step = self.first_step + k
        c = self.conf
        batch = collate([self.dataset[i] for i in batch_indices(step, len(self.dataset), c["batch_size"], c["seed"])])
        spv = supervision.build(batch["samples"], self.dataset.size, c["max_fine"],
                                np.random.default_rng([c["seed"], step]))
        return batch, spv


def step_batches(dataset, conf: dict, first_step: int):
    """Iterator over ``(batch, spv)`` from ``first_step`` on, with ``conf['num_workers']`` workers."""
    items = StepBatches(dataset, conf, first_step)
    if not conf["num_workers"]:
        return (items[k] for k in range(len(items)))
    loader = torch.utils.data.DataLoader(items, batch_size=None, shuffle=False, num_workers=conf["num_workers"],
                                         prefetch_factor=4, persistent_workers=False)
    return iter(loader)


def _set_seeds(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def resume_state(ckpt_path: Path, conf: dict, model: torch.nn.Module, heads, opt, overwrite: bool,
                 lr_on_extend: str) -> tuple[int, dict | None, float]:
    """Restore model, distillation heads, optimizer and RNG states from ``ckpt_path`` (refusing
    another conf unless ``overwrite``); returns ``(step, lr segment, CPU seconds so far)``
    (see :func:`lr_at`; checkpoints older than the CPU count say 0)."""
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    try:  # keys added to the defaults since the checkpoint was written take their defaults
        old = merge(default_conf, ckpt["conf"])
    except ValueError:
        old = dict(ckpt["conf"])
    old = {k: v for k, v in old.items() if k != "max_steps"}
    new = {k: v for k, v in conf.items() if k != "max_steps"}
    if not overwrite:
        records.refuse_changed(old, new, ckpt_path, action="continue anyway (conf fingerprint "
                               f"{fingerprint(old)} != {fingerprint(new)})")
    model.load_state_dict(ckpt["model"])
    if heads is not None:
        heads.load_state_dict(ckpt["distill_heads"])
    opt.load_state_dict(ckpt["optimizer"])
    step = int(ckpt["step"])
    segment = ckpt.get("lr_segment")
    old_max = int(ckpt["conf"]["max_steps"])
    if conf["max_steps"] > old_max and step > 0 and lr_on_extend == "continue":
        stopped_at = lr_at(step - 1, ckpt["conf"], segment)
        segment = {"start_step": step, "start_lr": stopped_at}
        logger.info("max_steps %d -> %d: the lr decays from %.3g (where it stopped) to the floor",
                    old_max, conf["max_steps"], stopped_at)
    elif lr_on_extend == "restart":  # the conf's warm-up + cosine, also over an earlier extension
        segment = None
    torch.set_rng_state(ckpt["rng"]["torch"])
    np.random.set_state(ckpt["rng"]["numpy"])
    random.setstate(ckpt["rng"]["python"])
    cpu_seconds = float(ckpt.get("cpu_seconds", 0.0))
    logger.info("Resumed %s at step %d (%.2f CPU-hours so far)", ckpt_path, step, cpu_seconds / 3600)
    return step, segment, cpu_seconds


def amp_setup(conf: dict, dev: torch.device):
    """``(autocast dtype or None, GradScaler or None)`` for the device and the conf's AMP keys."""
    if conf["cpu_amp"] not in (None, "bf16"):
        raise ValueError(f"cpu_amp must be None or 'bf16', not {conf['cpu_amp']!r}")
    amp = conf["amp"] if dev.type == "cuda" else conf["cpu_amp"] if dev.type == "cpu" else None
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
    scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None
    return amp_dtype, scaler


def update(loss: torch.Tensor, params, opt, scaler, grad_clip: float, logs: dict, where: str) -> None:
    """One optimiser step on ``loss`` (gradient clipping, fp16 scaling when ``scaler``); skipped
    with a message when the loss is not finite or nothing trainable was supervised (e.g. a frozen
    coarse part and no fine match). Adds ``grad_norm`` to ``logs``."""
    opt.zero_grad(set_to_none=True)
    if not torch.isfinite(loss):
        logger.warning("Non-finite loss at %s; skipping the update", where)
        return
    if not loss.requires_grad:
        logger.debug("No trainable term at %s; skipping the update", where)
        return
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
    else:
        loss.backward()
    logs["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, grad_clip))
    if scaler is not None:
        scaler.step(opt)
        scaler.update()
    else:
        opt.step()


def check_conf(conf: dict, max_steps: int | None, lr_on_extend: str) -> dict:
    """The merged training conf (``max_steps`` overriding it), its positional window checked."""
    if lr_on_extend not in ("continue", "restart"):
        raise ValueError(f"lr_on_extend must be 'continue' or 'restart', not {lr_on_extend!r}")
    conf = merge(default_conf, conf)
    if max_steps is not None:
        conf["max_steps"] = int(max_steps)
    tokens = max(crop_size(conf)) // 8 + int(conf["position_offset"])
    if int(conf["position_offset"]) < 0 or tokens > 256:
        raise ValueError(f"position_offset={conf['position_offset']}: must be >= 0 with crop/8 + "
                         f"offset <= 256 tokens (the positional table), got {tokens}")
    return conf


class TrainRun:
    """The state of one training run: model (+ distillation teacher and heads), optimizer, step
    and lr segment, and the files of ``run_dir`` (``last.pt``, ``latest_fp16.pth``,
    ``conf.json``, ``log.jsonl``)."""

    def __init__(self, conf: dict, run_dir: Path, device: str | None, num_threads: int | None):
        self.conf, self.run_dir = conf, Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.run_dir / "last.pt"
        if num_threads:
            torch.set_num_threads(int(num_threads))
        self.dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        _set_seeds(conf["seed"])
        self.model = build_model(conf).to(self.dev)
        self.teacher, self.heads = build_distillation(conf, self.model, self.dev)
        self.params = list(self.model.parameters()) + ([] if self.heads is None
                                                       else list(self.heads.parameters()))
        self.opt = torch.optim.AdamW(self.params, lr=conf["lr"], weight_decay=conf["weight_decay"])
        self.step = 0
        self.segment = None  # lr schedule segment of an extended run (see lr_at)
        self.cpu_before = 0.0  # CPU seconds of the earlier calls of a resumed run
        self.cpu_t0 = time.process_time()
        self.amp_dtype = self.scaler = None

    def start(self, resume: bool, overwrite: bool, init_weights, lr_on_extend: str) -> None:
        """Fine-tuning weights, or the resumed checkpoint (refusing another conf unless
        ``overwrite``); then ``conf.json`` (atomically and durably)."""
        ckpt_path, conf = self.ckpt_path, self.conf
        if init_weights is not None and not (resume and ckpt_path.exists()):
            load_init_weights(self.model, init_weights, conf)
        if ckpt_path.exists() and not (resume or overwrite):
            raise FileExistsError(f"{ckpt_path} exists: pass resume=True (--resume) or overwrite=True (--overwrite)")
        if resume and not ckpt_path.exists():
            logger.warning("resume=True but %s does not exist: starting from scratch", ckpt_path)
        if ckpt_path.exists() and resume:
            self.step, self.segment, self.cpu_before = resume_state(
                ckpt_path, conf, self.model, self.heads, self.opt, overwrite, lr_on_extend)
        io.write_json(self.run_dir / "conf.json",
                      {**conf, "init_weights": None if init_weights is None else str(init_weights)},
                      indent=2, default=str)

    def cpu_seconds(self) -> float:
        """CPU time of the whole run, across resumes: this process's user + system time (all its
        threads) since it built the run, plus the earlier calls'. Data worker processes
        (``num_workers`` > 0) are not counted."""
        return self.cpu_before + time.process_time() - self.cpu_t0

    def save(self) -> None:
        """The resumable checkpoint and the fp16 weights of the current step (each atomic)."""
        save_atomic({"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                      "step": self.step, "conf": self.conf, "lr_segment": self.segment,
                      "cpu_seconds": self.cpu_seconds(),
                      **({} if self.heads is None else {"distill_heads": self.heads.state_dict()}),
                      "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                              "python": random.getstate()}}, self.ckpt_path)
        save_atomic(weights_file(self.model.state_dict(), weights_metadata(self.conf, self.step)),
                     self.run_dir / "latest_fp16.pth")
        logger.info("Saved checkpoint at step %d to %s", self.step, self.ckpt_path)

    def keep(self) -> Path:
        """The fp16 weights of the current step, kept as ``keep/step_NNNNNN.pth`` (atomic)."""
        path = self.run_dir / "keep" / f"step_{self.step:06d}.pth"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_atomic(weights_file(self.model.state_dict(), weights_metadata(self.conf, self.step)), path)
        logger.info("Kept the weights of step %d as %s", self.step, path)
        return path

    def prepare(self) -> None:
        """AMP for the device, frozen modules, training mode."""
        self.amp_dtype, self.scaler = amp_setup(self.conf, self.dev)
        self.model.train()
        if self.conf["freeze"]:
            freeze_modules(self.model, self.conf["freeze"])
            n_train = sum(p.numel() for p in self.model.parameters() if p.requires_grad)
            logger.info("Frozen modules %s: %d trainable parameters", self.conf["freeze"], n_train)

    def train_step(self, batch: dict, spv: dict) -> tuple[float, dict]:
        """One optimiser step on a batch; returns ``(lr, loss terms)``."""
        conf, dev, step = self.conf, self.dev, self.step
        data = {"image0": batch["image0"].to(dev), "image1": batch["image1"].to(dev),
                "spv_prior0to1": spv["spv_prior0to1"].to(dev), "spv_prior1to0": spv["spv_prior1to0"].to(dev),
                "spv_coarse_indices": spv["spv_coarse_indices"].to(dev), **pe_offsets(step, conf)}
        lr = lr_at(step, conf, self.segment)
        for g in self.opt.param_groups:
            g["lr"] = lr
        with torch.autocast(dev.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None):
            out = self.model(data)
        loss, logs = casp_loss(out, spv, conf["loss"])
        if self.teacher is not None:
            loss = loss + distillation_loss(self.teacher, self.heads, data, out, conf["distill"], logs)
        update(loss, self.params, self.opt, self.scaler, conf["grad_clip"], logs,
               f"step {step} ({batch['samples'][0]['name']})")
        self.step += 1
        return lr, logs


@contextlib.contextmanager
def sigterm_flag() -> Iterator[dict]:
    """``{"signal": None}``, set to the signal number on SIGTERM (main thread only), so that the
    loop finishes its step, saves and exits; the old handler comes back afterwards."""
    stop = {"signal": None}
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGTERM, lambda signum, frame: stop.update(signal=signum))
    try:
        yield stop
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)


def train_loop(run: TrainRun, dataset, start_time: float, time_budget: float | None,
               cpu_budget: float | None = None) -> bool:
    """Train until ``max_steps`` (returns True), SIGTERM, the time budget or the run's CPU budget
    (False),
    appending the averaged loss terms to ``log.jsonl`` every ``log_every`` steps (appended and
    flushed, not made durable: a log line lost in a crash only thins the log) and saving every
    ``checkpoint_every_s`` / ``checkpoint_every_steps``; Ctrl-C saves before it propagates."""
    from tqdm import tqdm

    conf = run.conf
    last_ckpt_time, last_ckpt_step = time.time(), run.step
    acc: dict[str, list[float]] = {}
    pbar = tqdm(total=conf["max_steps"], initial=run.step, desc="train", mininterval=5.0)
    batches = step_batches(dataset, conf, run.step)
    keep_steps = {int(k) for k in conf["keep_steps"]}
    with open(run.run_dir / "log.jsonl", "a") as log_f, sigterm_flag() as stop:
        try:
            while run.step < conf["max_steps"]:
                if stop["signal"] is not None:
                    logger.warning("SIGTERM received: stopping at step %d", run.step)
                    return False
                if time_budget is not None and time.time() - start_time > time_budget:
                    logger.info("Time budget of %.0f s reached at step %d", time_budget, run.step)
                    return False
                if cpu_budget is not None and run.cpu_seconds() >= cpu_budget:
                    logger.info("CPU budget of %.2f CPU-hours reached at step %d", cpu_budget / 3600, run.step)
                    return False
                t0 = time.time()
                lr, logs = run.train_step(*next(batches))
                step = run.step
                pbar.update(1)
                logs["time"] = time.time() - t0
                for k, v in logs.items():
                    acc.setdefault(k, []).append(v)
                if step % conf["log_every"] == 0 or step == conf["max_steps"]:
                    rec = {"step": step, "lr": lr, "elapsed": round(time.time() - start_time, 1)}
                    rec.update({k: round(float(np.mean(v)), 5) for k, v in acc.items()})
                    log_f.write(json.dumps(rec) + "\n")
                    log_f.flush()
                    pbar.set_postfix(loss=rec["loss"], l8=rec["l8"], acc8=rec.get("acc8", 0.0))
                    logger.debug("step %d %s", step, rec)
                    acc = {}
                if step in keep_steps:
                    run.keep()
                due_t = time.time() - last_ckpt_time > conf["checkpoint_every_s"]
                due_s = conf["checkpoint_every_steps"] and step - last_ckpt_step >= conf["checkpoint_every_steps"]
                if due_t or due_s:
                    run.save()
                    last_ckpt_time, last_ckpt_step = time.time(), step
        except KeyboardInterrupt:
            logger.warning("Interrupted at step %d: saving before exiting", run.step)
            run.save()
            raise
        finally:
            pbar.close()
    return True


def main(conf: dict, data_dir: Path, run_dir: Path, scene_info_dir: Path | None = None,
         time_budget: float | None = None, max_steps: int | None = None, resume: bool = False,
         overwrite: bool = False, device: str | None = None, num_threads: int | None = None,
         export_path: Path | None = None, init_weights: str | Path | None = None,
         lr_on_extend: str = "continue", cpu_budget: float | None = None) -> Path:
    """Train (or resume) a CasP model; returns the path of the last checkpoint (``run_dir/last.pt``).

    ``time_budget`` (seconds of this call) stops cleanly at the deadline and saves; ``cpu_budget``
    (CPU seconds of the whole run, across resumes: :meth:`TrainRun.cpu_seconds`) does the same at
    that much compute, the equal budget of training arms run beside other work; ``max_steps``
    overrides the conf's step count; ``export_path`` writes the fp16 state_dict at the end;
    ``init_weights`` (a weights file or a name of the weights table) starts a new run from those
    weights with a fresh optimizer and schedule (fine-tuning; ignored when resuming).
    ``lr_on_extend`` says what a resumed run whose ``max_steps`` grew does with the learning rate:
    ``"continue"`` decays from the rate it stopped at to the floor at the new ``max_steps``;
    ``"restart"`` re-evaluates the whole warm-up + cosine over the new horizon (the rate jumps up).
    """
    conf = check_conf(conf, max_steps, lr_on_extend)
    start_time = time.time()
    run = TrainRun(conf, run_dir, device, num_threads)
    run.start(resume, overwrite, init_weights, lr_on_extend)
    dataset = build_dataset(conf, Path(data_dir), scene_info_dir)
    logger.info("Training %s on %s (%d samples), %s, batch %d, steps %d -> %d", conf["model"], conf["dataset"],
                len(dataset), run.dev, conf["batch_size"], run.step, conf["max_steps"])
    run.prepare()
    finished = train_loop(run, dataset, start_time, time_budget, cpu_budget)
    run.save()
    if export_path is not None:
        export(run.ckpt_path, Path(export_path))
    if finished:
        logger.info("Finished %d steps", run.step)
    return run.ckpt_path
