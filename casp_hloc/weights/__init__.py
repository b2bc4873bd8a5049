"""Known CasP weights and their resolution.

``resolve_weights(spec)`` accepts an explicit file path, or a name from :data:`WEIGHTS`, looked
up (in this order) in ``$CASP_HLOC_WEIGHTS``, ``~/.cache/casp_hloc`` and the package's own
``casp_hloc/weights/`` folder (where the trained weights ship). Nothing is downloaded:
a missing file raises an error that says where the weights come from and how to point at them.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import torch

PACKAGE_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class WeightsEntry:
    file: str            # file name looked up in the search folders
    sha256: str | None   # expected sha256 of the file (None: not verified)
    model: str           # casp_full | casp_lite
    source: str          # where a user gets the file
    threshold: float = 0.2  # recommended coarse threshold for these weights
    preliminary: bool = False  # True: known to be under-trained (see the model card)
    # positional rule the weights were trained with: the long side (px) whose 1/8 positions
    # training reached; the table is rescaled for inputs above it (official checkpoints: 832)
    train_size: int = 832


WEIGHTS: dict[str, WeightsEntry] = {
    # project-trained lite model, shipped inside the package (see weights/README.md)
    "casp_hloc_lite": WeightsEntry(
        "casp_hloc_lite_v4_fp16.pth",
        "c421e10d08d607d4cafacd4886c5789babaf68d7d5e846e591e7c7bd6c1fd0e2", "casp_lite",
        "shipped with the casp_hloc package (casp_hloc/weights/); reinstall casp-hloc if missing",
        preliminary=True, train_size=256),  # trained on 256 x 256 crops (model card)
    # official checkpoints (full model), distributed by the CasP authors through their demo only
    "casp_outdoor": WeightsEntry(
        "casp_outdoor.pth", None, "casp_full",
        "the CasP authors (pq-chen/CasP, online demo); request the file from them"),
    "casp_minima": WeightsEntry(
        "casp_minima.pth", None, "casp_full",
        "the CasP authors (pq-chen/CasP, online demo); request the file from them"),
}
DEFAULT_WEIGHTS = "casp_hloc_lite"
OFFICIAL_TRAIN_SIZE = 832  # the official configs' train_size (official checkpoints)


def search_dirs() -> list[Path]:
    dirs = []
    if os.environ.get("CASP_HLOC_WEIGHTS"):
        dirs.append(Path(os.environ["CASP_HLOC_WEIGHTS"]).expanduser())
    dirs.append(Path.home() / ".cache" / "casp_hloc")
    dirs.append(PACKAGE_DIR)
    return dirs


def sha256sum(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_weights(spec: str | os.PathLike | None) -> tuple[Path, WeightsEntry | None]:
    """Return (path, table entry or None) for a weights name or an explicit path."""
    spec = DEFAULT_WEIGHTS if spec is None else spec
    path = Path(spec).expanduser()
    if path.suffix in (".pth", ".pt", ".ckpt") or path.exists() or os.sep in str(spec):
        if not path.exists():
            raise FileNotFoundError(f"Weights file does not exist: {path}")
        return path, None
    name = str(spec)
    if name not in WEIGHTS:
        raise ValueError(f"Unknown weights '{name}'. Known names: {sorted(WEIGHTS)}; "
                         "or pass a path to a .pth file.")
    entry = WEIGHTS[name]
    for d in search_dirs():
        candidate = d / entry.file
        if candidate.exists():
            if entry.sha256 is not None and sha256sum(candidate) != entry.sha256:
                raise ValueError(f"Checksum mismatch for {candidate} (expected {entry.sha256}); "
                                 "the file is corrupt or a different version")
            return candidate, entry
    looked = "\n  ".join(str(d / entry.file) for d in search_dirs())
    raise FileNotFoundError(
        f"Weights '{name}' ({entry.file}) not found. Looked in:\n  {looked}\n"
        f"This tool never downloads. Get the file from {entry.source}, then either copy it to "
        f"~/.cache/casp_hloc/{entry.file}, set CASP_HLOC_WEIGHTS to its folder, or pass the path "
        "directly (--weights /path/to/file.pth).")


def load_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(float32 state_dict, metadata) of a weights file: a plain state_dict, ``{'state_dict':
    ...}`` or 'net.'-prefixed (official; metadata ``{}``), or a ``casp_hloc.train`` export, whose
    ``casp_hloc`` entry records what inference must reuse (``train_size``, ``model``)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - report the file
        raise ValueError(f"Cannot read weights file {path}: {err}") from err
    meta = obj.get("casp_hloc", {}) if isinstance(obj, dict) else {}
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: its 'casp_hloc' entry is not a dict")
    return _state_dict(path, obj), meta


def inference_settings(entry: WeightsEntry | None, meta: dict) -> dict:
    """Settings training fixed for these weights: ``{"train_size": int}`` from the weights-table
    entry, else from the file's metadata, else the official value."""
    if entry is not None:
        return {"train_size": int(entry.train_size)}
    return {"train_size": int(meta.get("train_size", OFFICIAL_TRAIN_SIZE))}


def load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Load a checkpoint file (plain state_dict, {'state_dict': ...} or 'net.'-prefixed), as
    float32 tensors."""
    return load_checkpoint(path)[0]


def _state_dict(path: Path, obj) -> dict[str, torch.Tensor]:
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise ValueError(f"{path} does not contain a state_dict")
    return {(k[4:] if k.startswith("net.") else k):
            (v.float() if torch.is_tensor(v) and v.is_floating_point() else v)
            for k, v in obj.items()}


def infer_model_name(state_dict: dict[str, torch.Tensor]) -> str:
    """casp_full or casp_lite from the stage-2 width of a state_dict."""
    key = "low_level_encoder.stage2.0.rbr_dense.conv.weight"
    if key not in state_dict:
        raise ValueError("Not a CasP state_dict (missing low-level encoder keys)")
    return {128: "casp_full", 64: "casp_lite"}.get(int(state_dict[key].shape[0]), "unknown")
