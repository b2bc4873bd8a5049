"""Global image descriptors for retrieval, from CasP's own encoders -> an hloc global-features h5.

    python -m casp_hloc.extract_global --image_dir images/ --export_dir outputs/ [--conf casp_gem]
    python -m casp_hloc.pairs_from_retrieval --descriptors outputs/global-feats-casp_gem.h5 \\
        --output pairs.txt --num_matched 10

No downloaded network: the descriptor pools the per-image features the matcher computes anyway
(the self-CoC maps at 1/16 and 1/32 of the CasP weights in use): per level, a generalised mean
(GeM, power ``p``) of the per-token L2-normalised feature magnitudes, L2-normalised; the levels
concatenated and normalised again. The file holds one group per image with
``global_descriptor`` (D,) float32, the format hloc's ``pairs_from_retrieval`` reads. Images
already in the file are kept and skipped, so a folder can grow; the file is replaced atomically.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .conf import merge
from .utils import h5, io
from .utils.cli import add_image_dir, parse_args, run as run_cli_main
from .utils.image import list_images, read_image

logger = logging.getLogger("casp_hloc")

confs: dict[str, dict[str, Any]] = {
    # CasP self-CoC maps at 1/16 and 1/32 of the shipped weights, GeM p=3, 512 px
    "casp_gem": {"output": "global-feats-casp_gem", "weights": None, "resize_max": 512,
                 "levels": ["selfcoc_16x", "selfcoc_32x"], "p": 3.0},
}


def gem(tokens: torch.Tensor, p: float) -> torch.Tensor:
    """(L, D) local features -> (D,) generalised mean of the per-token L2-normalised magnitudes."""
    t = torch.nn.functional.normalize(tokens.float(), dim=-1).abs().clamp_min(1e-6)
    return t.pow(p).mean(0).pow(1.0 / p)


class GlobalDescriptor:
    """One image (numpy, any size) -> (D,) float32 unit vector, from a CasPMatcher's network."""

    def __init__(self, conf: dict, device: str | None = None):
        from .matchers import CasPMatcher

        self.conf = conf
        self.matcher = CasPMatcher(conf["weights"], resize_max=conf["resize_max"], device=device)

    @torch.inference_mode()
    def __call__(self, image: np.ndarray, name: str = "image") -> np.ndarray:
        net_input, _ = self.matcher.prepare(image, name)
        x = torch.from_numpy(net_input)[None, None].to(self.matcher.device)
        maps = self.matcher.model.encode_image(x)
        parts = [torch.nn.functional.normalize(gem(maps[k][0].flatten(0, 1), self.conf["p"]), dim=0)
                 for k in self.conf["levels"]]
        return torch.nn.functional.normalize(torch.cat(parts), dim=0).cpu().numpy()


def main(conf: dict, image_dir: Path, export_dir: Path | None = None,
         image_list: list[str] | None = None, features_path: Path | None = None,
         overwrite: bool = False) -> Path:
    """Write the global descriptor of every image (``image_list`` or all below ``image_dir``) to
    ``features_path`` (default ``export_dir/<conf output>.h5``); returns that path."""
    conf = merge(confs["casp_gem"], conf)
    if features_path is None:
        if export_dir is None:
            raise ValueError("Give export_dir or features_path")
        features_path = Path(export_dir) / f"{conf['output']}.h5"
    features_path = Path(features_path)
    names = list(image_list) if image_list is not None else list_images(image_dir)
    if not names:
        raise ValueError(f"No images to describe in {image_dir}")
    kept: dict[str, np.ndarray] = {}
    if features_path.exists() and not overwrite:
        kept = dict(zip(*h5.read_global_descriptors(features_path)))
    todo = [n for n in names if n not in kept]
    logger.info("Global descriptors (%s): %d images, %d already in %s", conf["output"], len(names),
                len(names) - len(todo), features_path)
    if not todo:
        return features_path
    describe = GlobalDescriptor(conf)
    for name in tqdm(todo, desc="global descriptors", unit="image", mininterval=5.0):
        kept[name] = describe(read_image(Path(image_dir) / name), name)
    features_path.parent.mkdir(parents=True, exist_ok=True)
    with io.atomic_path(features_path) as tmp, h5.open_h5(tmp, "w") as hfile:
        for name in sorted(kept):
            h5.write_global_descriptor(hfile, name, kept[name])
    return features_path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m casp_hloc.extract_global",
                                description=__doc__.split("\n")[0])
    add_image_dir(p, "image root")
    p.add_argument("--export_dir", type=Path, default=None, help="writes <conf output>.h5 here")
    p.add_argument("--features_path", type=Path, default=None, help="or this exact file")
    p.add_argument("--conf", default="casp_gem", choices=sorted(confs))
    p.add_argument("--overwrite", action="store_true", help="recompute images already in the file")
    return p


def cli(argv=None) -> Path:
    args = parse_args(build_parser(), argv)
    out = main(confs[args.conf], args.image_dir, args.export_dir,
               features_path=args.features_path, overwrite=args.overwrite)
    print(out)
    return out


if __name__ == "__main__":
    run_cli_main(cli)
