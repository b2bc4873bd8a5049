"""CasPMatcher: numpy images in, hloc-convention keypoints out.

Coordinates: inputs are any-size numpy images; outputs ``keypoints0/1`` are (N, 2) float32 in the
ORIGINAL images' pixels with pixel centres at integers (hloc). Images are resized so the long side
is at most ``resize_max`` and each side is floored to a multiple of 32 (the official CasP rule),
and points are mapped back with ``(x + 0.5) * s - 0.5`` per axis (casp_hloc.utils.pixels).
CasP refines only image 1 to sub-pixel; ``keypoints0`` lie on a 1-px lattice of the resized
image 0 (and are symmetric to that lattice in original pixels).
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..conf import merge, to_json
from ..models.casp import CasP, casp_config
from ..utils.image import (MIN_NETWORK_SIDE, NETWORK_FACTOR, fits_network, network_size,
                           resize_gray, to_gray_float)
from ..utils.pixels import resized_to_original
from ..weights import (OFFICIAL_TRAIN_SIZE, infer_model_name, inference_settings,
                       load_checkpoint, resolve_weights, sha256sum)

logger = logging.getLogger("casp_hloc")


@dataclass(frozen=True)
class Preprocessor:
    """CasP's input rule, picklable (DataLoader workers call it; no model inside): images are
    resized by ``resize_max`` / ``resize_force`` (:func:`casp_hloc.utils.image.network_size`) and
    every network side must lie in [``MIN_NETWORK_SIDE``, ``max_side``] (the network's limit)."""
    resize_max: int | None
    resize_force: bool
    max_side: int

    def network_size(self, width: int, height: int) -> tuple[int, int]:
        """(W, H) fed to the network for an image of ``width`` x ``height`` (unchecked)."""
        return network_size(width, height, self.resize_max, resize_force=self.resize_force)

    def fits(self, size: tuple[int, int]) -> bool:
        """The network-size rule: whether CasP accepts an input of ``size`` (W, H)."""
        return fits_network(size, self.max_side)

    def check_sizes(self, sizes: Mapping[str, tuple[int, int]]) -> dict[str, tuple[int, int]]:
        """Network size of every image of ``sizes`` (name -> (width, height)); raises one error
        listing the images CasP cannot take."""
        net = {name: self.network_size(*size) for name, size in sizes.items()}
        bad = [f"{n} ({sizes[n][0]}x{sizes[n][1]} -> {net[n][0]}x{net[n][1]})" for n in net
               if not self.fits(net[n])]
        if bad:
            raise ValueError(f"{len(bad)} image(s) cannot be fed to CasP at resize_max="
                             f"{self.resize_max} (each network side must be in "
                             f"[{MIN_NETWORK_SIDE}, {self.max_side}]): " + ", ".join(bad[:20]))
        return net

    def __call__(self, image: np.ndarray, name: str = "image") -> tuple[np.ndarray, np.ndarray]:
        """numpy image -> ((h, w) float32 network input, (sx, sy) original/resized scale)."""
        gray = to_gray_float(image)
        h, w = gray.shape
        nw, nh = self.network_size(w, h)
        if not self.fits((nw, nh)):
            if min(nw, nh) < MIN_NETWORK_SIDE:
                raise ValueError(f"{name} is too small for CasP: {w}x{h} becomes {nw}x{nh} at the "
                                 f"network (each side must be >= {MIN_NETWORK_SIDE} after flooring "
                                 f"to a multiple of {NETWORK_FACTOR})")
            raise ValueError(f"{name} is too large for CasP: {w}x{h} -> {nw}x{nh}; the long "
                             f"side must be <= {self.max_side} (set resize_max)")
        return resize_gray(gray, (nw, nh)), np.array([w / nw, h / nh], np.float32)


class CasPMatcher:
    default_conf: dict[str, Any] = {
        "model": None,            # casp_lite | casp_full; None = inferred from the weights
        "resize_max": 1024,       # long side fed to the network (None = keep size)
        "resize_force": False,    # also upscale images smaller than resize_max
        "threshold": None,        # coarse confidence threshold; None = the weights' recommended
                                  # value (official default 0.2, see casp_hloc.weights.WEIGHTS)
        "train_size": None,       # positional rule: long side (px) the weights were trained at,
                                  # the table is rescaled above it; None = the weights' own
                                  # (weights table / exported file; official checkpoints 832)
        "topk": 8,                # 1/16 priors per token
        "border_removal": 2,      # 1/8 tokens this close to the border cannot match
        "batch_size": 4,          # pairs per forward when network sizes agree
        "mixed_precision": "fp16",  # on CUDA: fp16 | bf16 | None (CPU always fp32)
        "fast": False,            # CasP.fast(): fused RepVGG, SDPA, sparse fine fusion,
                                  # channels_last, bf16 autocast on CPUs with native bf16
                                  # (faster, not bit-exact)
        "fuse_repvgg": False,     # fold RepVGG branches only (not bit-exact)
        "sdpa": False,            # fused attention kernels only (not bit-exact)
        "official_scaling": False,  # map points back with p * s (official) instead of hloc's rule
        "seed": 0,                # only for weights="random"
    }

    def __init__(self, weights: str | None = None, resize_max: int | None | str = "default",
                 device: str | torch.device | None = None, **conf: Any):
        if resize_max != "default":
            conf["resize_max"] = resize_max
        self.conf = merge(self.default_conf, conf)
        self.device = torch.device(device if device is not None else
                                   ("cuda" if torch.cuda.is_available() else "cpu"))
        if weights == "random":
            if self.conf["threshold"] is None:
                self.conf["threshold"] = 0.2
            # deterministic random weights (tests, benchmarks): PyTorch's default init drawn
            # from a private RNG stream; the global RNG state is left untouched
            name = self.conf["model"] or "casp_lite"
            if self.conf["train_size"] is None:
                self.conf["train_size"] = OFFICIAL_TRAIN_SIZE
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(self.conf["seed"]))
                model = CasP(self._model_config(name))
            self.weights_id = f"random:{name}:{self.conf['seed']}"
        else:
            path, entry = resolve_weights(weights)
            state, meta = load_checkpoint(path)
            if self.conf["threshold"] is None:
                self.conf["threshold"] = entry.threshold if entry else 0.2
            if self.conf["train_size"] is None:
                self.conf["train_size"] = inference_settings(entry, meta)["train_size"]
            name = self.conf["model"] or (entry.model if entry else infer_model_name(state))
            model = CasP(self._model_config(name))
            model.load_state_dict(state)
            self.weights_id = f"{path.name}:{sha256sum(path)[:16]}"
        self.model_name = name
        self.model = model.eval().to(self.device)
        if self.conf["fast"]:
            self.model.fast()
        if self.conf["fuse_repvgg"]:
            self.model.fuse_repvgg()
        if self.conf["sdpa"]:
            self.model.use_sdpa(True)

    def _model_config(self, name: str) -> dict:
        train_size = int(self.conf["train_size"])
        if train_size < 64:
            raise ValueError(f"train_size must be an image side in pixels >= 64, got {train_size}")
        return casp_config(name, threshold=self.conf["threshold"], topk=self.conf["topk"],
                           border_removal=self.conf["border_removal"], train_size=train_size)

    @property
    def fingerprint(self) -> str:
        """Identifies the weights and every setting that changes results."""
        blob = self.weights_id + to_json({k: v for k, v in self.conf.items() if k != "batch_size"})
        if self.model.precision != "fp32":  # the fast mode's precision depends on the CPU
            blob += self.model.precision
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ preprocessing
    @property
    def preprocessor(self) -> Preprocessor:
        """This matcher's input rule (its conf's resize rule, its network's size limit), as a
        picklable object that DataLoader workers can call."""
        return Preprocessor(self.conf["resize_max"], self.conf["resize_force"],
                            self.model.max_side)

    def prepare(self, image: np.ndarray, name: str = "image") -> tuple[np.ndarray, np.ndarray]:
        """numpy image -> ((h, w) float32 network input, (sx, sy) original/resized scale)."""
        return self.preprocessor(image, name)

    # ------------------------------------------------------------------ matching
    def _autocast(self):
        mp = self.conf["mixed_precision"]
        if self.device.type != "cuda" or mp is None:
            return contextlib.nullcontext()
        dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}[mp]
        return torch.autocast("cuda", dtype=dtype)

    @torch.inference_mode()
    def match_prepared(self, batch: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
                       ) -> list[dict[str, np.ndarray]]:
        """Pairs already prepared (img0, scale0, img1, scale1) with equal sizes -> results."""
        img0 = torch.from_numpy(np.stack([b[0] for b in batch]))[:, None].to(self.device)
        img1 = torch.from_numpy(np.stack([b[2] for b in batch]))[:, None].to(self.device)
        with self._autocast():
            out = self.model({"image0": img0, "image1": img1})
        return self._results(out, [(b[1], b[3]) for b in batch])

    # ------------------------------------------------------------------ encode once, match often
    @property
    def cache_key(self) -> str:
        """What an image's encoded features depend on besides the image and its size: the
        weights, every setting that changes results and the model's execution mode (features
        cached under another key are never reused)."""
        return self.fingerprint + repr(self.model.mode())

    def feature_bytes(self, size: tuple[int, int]) -> int:
        """Bytes of one image's encoded features at network size (W, H), float32."""
        return self.model.feature_bytes(int(size[1]), int(size[0]))

    @torch.inference_mode()
    def encode_prepared(self, image: np.ndarray) -> dict[str, torch.Tensor]:
        """One prepared network input (h, w) -> its per-image features on the matcher's
        device (:meth:`CasP.encode_image`), to be matched by :meth:`match_encoded`."""
        x = torch.from_numpy(np.ascontiguousarray(image))[None, None].to(self.device)
        with self._autocast():
            return self.model.encode_image(x)

    @torch.inference_mode()
    def match_encoded(self, batch: Sequence[tuple[dict, np.ndarray, dict, np.ndarray]]
                      ) -> list[dict[str, np.ndarray]]:
        """Pairs of encoded images (feats0, scale0, feats1, scale1), equal network sizes per
        side -> the same results as :meth:`match_prepared` of the images (up to float
        rounding of batched kernels)."""
        def stack(side: int) -> dict[str, torch.Tensor]:
            if len(batch) == 1:
                return batch[0][side]
            return {k: torch.cat([b[side][k] for b in batch]) for k in batch[0][side]}

        with self._autocast():
            out = self.model.match_encoded(stack(0), stack(2))
        return self._results(out, [(b[1], b[3]) for b in batch])

    def _results(self, out: dict, scales: Sequence[tuple[np.ndarray, np.ndarray]]
                 ) -> list[dict[str, np.ndarray]]:
        """The model's batched output split per pair, points in original-image pixels."""
        bidx = out["coarse_indices"][0].cpu().numpy()
        p0 = out["points0_subpixel"].float().cpu().numpy()
        p1 = out["points1_subpixel"].float().cpu().numpy()
        sc = out["scores"].float().cpu().numpy()
        results = []
        for k, (s0, s1) in enumerate(scales):
            sel = bidx == k
            if self.conf["official_scaling"]:
                k0, k1 = p0[sel] * s0, p1[sel] * s1
            else:
                k0, k1 = resized_to_original(p0[sel], s0), resized_to_original(p1[sel], s1)
            results.append({"keypoints0": k0.astype(np.float32).reshape(-1, 2),
                            "keypoints1": k1.astype(np.float32).reshape(-1, 2),
                            "scores": sc[sel].astype(np.float32).reshape(-1)})
        return results

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Match two numpy images (any size, gray or colour, uint8 or float in [0,1]).

        Returns keypoints0, keypoints1 (N, 2) float32 in original-image pixels (pixel centres at
        integers) and scores (N,) float32. keypoints1 is the sub-pixel refined view.
        """
        return self.match_many([(image0, image1)])[0]

    def match_many(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[dict]:
        """Match several pairs; pairs whose network sizes agree run in one batch."""
        prepared = [(*self.prepare(a, f"pair {i} image0"), *self.prepare(b, f"pair {i} image1"))
                    for i, (a, b) in enumerate(pairs)]
        results: list[dict | None] = [None] * len(prepared)
        groups: dict[tuple, list[int]] = {}
        for i, p in enumerate(prepared):
            groups.setdefault((p[0].shape, p[2].shape), []).append(i)
        bs = max(1, int(self.conf["batch_size"]))
        for idx in groups.values():
            for start in range(0, len(idx), bs):
                chunk = idx[start:start + bs]
                for i, r in zip(chunk, self.match_prepared([prepared[i] for i in chunk])):
                    results[i] = r
        return results  # type: ignore[return-value]
