"""What trained weights record and how they travel: exported files (fp16 state_dict + the
inference settings training fixed, ``train_size``, and their weights-table entry), durable
checkpoint writes, and weights loaded back to start a run.

A training conf's ``train_size`` is the long side whose 1/8 positions its pairs reach: the crop's
long side plus 8 px per token of ``position_offset`` (position-robust training).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from ..utils import io

logger = logging.getLogger("casp_hloc")


def crop_size(conf: dict) -> tuple[int, int]:
    """(W, H) of the training pairs the conf's dataset produces."""
    if conf["dataset"] in ("homography", "multiview"):  # multiview pairs take the homography size
        return tuple(conf["homography"]["size"])
    return tuple(conf[conf["dataset"]]["size"])


def trained_train_size(conf: dict) -> int:
    """The positional ``train_size`` that matches how ``conf`` trains: the longest side, in
    pixels, whose 1/8 positions the training pairs reach (crop long side + 8 * position_offset).
    Inference must build the model with it (:mod:`casp_hloc.weights`)."""
    return int(max(crop_size(conf)) + 8 * int(conf.get("position_offset", 0)))


def weights_metadata(conf: dict, step: int) -> dict:
    """What inference must know about weights trained with ``conf`` (stored in exported files)."""
    return {"model": conf["model"], "train_size": trained_train_size(conf), "step": int(step),
            "crop_size": list(crop_size(conf)), "position_offset": int(conf.get("position_offset", 0))}


def save_atomic(obj, path: Path) -> None:
    """``torch.save`` durably: fsync-ed temporary file renamed onto ``path``."""
    with io.atomic_path(path) as tmp:  # fsync-ed, then renamed onto path
        torch.save(obj, tmp)


def weights_file(state_dict: dict, meta: dict) -> dict:
    """The exported weights format: ``{"state_dict": fp16 tensors, "casp_hloc": meta}``
    (:func:`casp_hloc.weights.load_checkpoint` reads both; the official loaders unwrap
    ``state_dict``)."""
    sd = {k: (v.half() if v.is_floating_point() else v).cpu().clone() for k, v in state_dict.items()}
    return {"state_dict": sd, "casp_hloc": dict(meta)}


def export(checkpoint: Path, output: Path) -> Path:
    """Write the fp16 model state_dict of a training checkpoint (``last.pt``) to ``output``, with
    the inference settings training fixed (``train_size``), and beside it ``<output>.entry.json``:
    the :data:`casp_hloc.weights.WEIGHTS` entry that ships the file with those settings."""
    from ..weights import sha256sum

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if "model" not in ckpt:
        raise ValueError(f"{checkpoint} is not a casp_hloc training checkpoint (no 'model' entry)")
    conf = ckpt["conf"]
    meta = weights_metadata(conf, ckpt["step"])
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(weights_file(ckpt["model"], meta), output)
    entry = {"file": output.name, "sha256": sha256sum(output), "model": meta["model"],
             "train_size": meta["train_size"]}
    io.write_text(output.with_name(output.name + ".entry.json"), json.dumps(entry, indent=2) + "\n")
    logger.info("Exported step %d (%s, train_size %d) to %s (%.1f MB)", ckpt["step"], conf["model"],
                meta["train_size"], output, output.stat().st_size / 2**20)
    return output


def load_init_weights(model: torch.nn.Module, init_weights: str | Path, conf: dict) -> None:
    """Load a weights file or weights-table name into ``model`` (fine-tuning start)."""
    from ..weights import infer_model_name, load_state_dict, resolve_weights

    path, _ = resolve_weights(str(init_weights))
    sd = load_state_dict(path)
    held = infer_model_name(sd)
    if held != conf["model"] and not conf["model_overrides"]:
        raise ValueError(f"init_weights {path} hold a {held} model, the conf trains "
                         f"{conf['model']}")
    model.load_state_dict(sd)
    logger.info("Initialised the model from %s", path)
