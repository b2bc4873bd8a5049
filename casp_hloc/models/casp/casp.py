"""CasP: Improving Semi-Dense Feature Matching Pipeline Leveraging Cascaded Correspondence Priors
for Guidance (Chen et al., ICCV 2025) — a re-implementation of the official inference path.

Loads official checkpoints unchanged (same state_dict keys and shapes; one leading ``net.`` is
stripped) and reproduces the official float32 forward. Differences from the paper follow the
official code: positional encoding (additive at 1/8 + RoPE),
sigmoid before clustering, 1/16 similarity divided by C8, partial softmax with temperature 0.1,
border removal, homography regressed at the identity flow, only image 1 refined to sub-pixel.

Deviations from the official code (results identical): sparse partial-softmax lookup instead of the
dense L8 x L8 scatter, RSCA keys / values projected per cell before gathering, direct 5x5 window
gathering instead of a full unfold, no FineHomo zero padding, the rescaled positional table cached
per size, full-resolution stages run image by image above ``chunk_pixels``, zero matches return
empty tensors (the official code crashes), no mask / padding path. Optional, not bit-exact:
``fast()`` (fused RepVGG branches, SDPA attention, the fine fusion computed only around the
match windows, bf16 autocast on CPUs with native bf16, channels_last convolutions), or each
alone (``fuse_repvgg()``, ``use_sdpa(True)``).
"""
from __future__ import annotations

import contextlib
import copy
from typing import Any

import torch
from torch import nn

from ...conf import merge
from .coarse_matching import CoarseMatching
from .encoder import HighLevelEncoder, LowLevelEncoder, RepVGGBlock
from .fine_matching import FineHomo, FineMatching, FinePreprocess
from .interaction import AggregatedAttentionBlock, HybridInteraction
from .position_encoding import SinusoidalPositionalEncoding


def _official_config(dim_list: list[int]) -> dict[str, Any]:
    c2, c4, c8, d16, d32 = dim_list
    return {
        "train_size": 832,      # long side seen in training; PE frequencies rescaled above it
        "test_size": None,      # if set (> train_size) rescale the PE table once, at build time
        "topk": 8,              # 1/16 correspondence priors per token, each direction
        "threshold": 0.2,       # coarse confidence threshold (strict >) on the 1/8 product
        "border_removal": 2,    # 1/8 tokens this close to a border cannot match
        "scales": [8, 2],       # coarse stride, fine-feature stride
        "data_mode": "gray",    # one input channel
        "data_factor": 32,      # both image sides must be multiples of this
        "dim_list": list(dim_list),  # C2, C4, C8, D(1/16), D(1/32)
        "low_level_encoder": {"dim_list": [c2, c4, c8], "num_blocks_list": [2, 4, 4]},
        "high_level_encoder": {"dim_list": [c8, d16, d32], "num_blocks_list": [2, 2],
                               "num_heads_list": [8, 8], "num_anchors_list": [4, 2]},
        "positional_encoding": {"dim": d16, "train_size": 832, "test_size": None},
        "coarse_module": {"dim": d16, "num_heads": 8, "num_layers": 2},
        "coarse_matching": {"dim_list": [c8, d16], "num_heads": 8, "num_layers": 2, "topk": 8,
                            "threshold": 0.2, "border_removal": 2},
        "fine_preprocess": {"dim_list": [c2, c4, c8], "window_size": 5, "stride": 4, "padding": 2},
        "fine_cls_matching": {"window_size": 8},
        "fine_reg_matching": {"window_size": 5},
    }


CONFIGS = {
    "casp_full": _official_config([64, 128, 192, 256, 256]),   # official demo checkpoints
    "casp_lite": _official_config([64, 64, 128, 256, 256]),    # paper's lite model
}


def casp_config(name: str = "casp_lite", **overrides: Any) -> dict[str, Any]:
    """Official-style config dict by name; ``threshold=`` / ``topk=`` / ``border_removal=`` are
    propagated to the coarse-matching sub-config and ``train_size=`` / ``test_size=`` to the
    positional encoding, as the official yaml interpolation does."""
    if name not in CONFIGS:
        raise ValueError(f"Unknown CasP config '{name}'; choose from {sorted(CONFIGS)}")
    conf = copy.deepcopy(CONFIGS[name])
    for key in ("threshold", "topk", "border_removal"):
        if key in overrides:
            conf["coarse_matching"][key] = overrides[key]
    for key in ("train_size", "test_size"):  # the positional table's rescaling rule
        if key in overrides:
            conf["positional_encoding"][key] = overrides[key]
    return merge(conf, overrides)


# stages that fast() runs under bf16 autocast (measured: >= 97 % of the matches within 1 px)
BF16_STAGES = ("coarse_matching", "fine_preprocess", "fine_reg_matching")


class CasP(nn.Module):
    """The CasP matcher. ``CasP(config)`` takes an official-style config dict (see ``CONFIGS``)."""

    def __init__(self, config: dict[str, Any] | None = None):
        super().__init__()
        conf = copy.deepcopy(config) if config is not None else casp_config("casp_full")
        self.config = conf
        factor = conf.get("data_factor", 32)
        if factor % 32:
            raise ValueError(f"data_factor must be a multiple of 32, got {factor}")
        self.low_level_encoder = LowLevelEncoder(**conf["low_level_encoder"])
        self.high_level_encoder = HighLevelEncoder(**conf["high_level_encoder"])
        self.positional_encoding = SinusoidalPositionalEncoding(**conf["positional_encoding"])
        self.coarse_module = HybridInteraction(**conf["coarse_module"])
        self.coarse_matching = CoarseMatching(**conf["coarse_matching"])
        self.fine_preprocess = FinePreprocess(**conf["fine_preprocess"])
        self.fine_cls_matching = FineMatching(**conf["fine_cls_matching"])
        self.fine_reg_matching = FineHomo(**conf["fine_reg_matching"])
        self.max_side = 8 * self.positional_encoding.encoding.shape[0]
        # full-resolution stages run on at most this many pixels' worth of images per call
        # (bounds peak memory; results are the same as one batched call); None = no limit
        self.chunk_pixels: int | None = 1 << 20
        self.autocast_dtype: torch.dtype | None = None   # fast mode on CPU (see fast())
        self.autocast_stages: tuple[str, ...] = ()
        self.channels_last = False

    # ------------------------------------------------------------------ loading / options
    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Strict load; one leading ``net.`` (Lightning checkpoints) is stripped from every key.
        A ``{"state_dict": ...}`` wrapper is unwrapped."""
        if isinstance(state_dict, dict) and "state_dict" in state_dict and not any(
                k.endswith(".weight") for k in state_dict):
            state_dict = state_dict["state_dict"]
        state_dict = {(k[4:] if k.startswith("net.") else k): v for k, v in state_dict.items()}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def fuse_repvgg(self) -> "CasP":
        """Fold RepVGG branches (faster on CPU, not bit-exact; changes a few matches)."""
        for m in self.modules():
            if isinstance(m, RepVGGBlock):
                m.fuse()
        return self

    def use_sdpa(self, enabled: bool = True) -> "CasP":
        """Use scaled_dot_product_attention in the 1/16 attention blocks (not bit-exact)."""
        for m in self.modules():
            if isinstance(m, AggregatedAttentionBlock):
                m.use_sdpa = enabled
        return self

    def fast(self, enabled: bool = True, *, bf16: bool | None = None, sdpa: bool = True,
             fuse: bool = True, sparse_fine: bool = True, channels_last: bool = True,
             compile: bool = False,
             bf16_stages: tuple[str, ...] = BF16_STAGES) -> "CasP":
        """Inference speed-ups that change the results slightly (not bit-exact); returns self.

        fuse: fold the RepVGG branches into one conv each. sdpa: fused attention kernels in the
        1/16 attention blocks. sparse_fine: the fine fusion evaluated only where the match
        windows read it (:class:`~.fine_matching.SparseFusion`; dense when the windows cover
        more than half of the 1/2 map). bf16: bfloat16 autocast of the ``bf16_stages`` (child module
        names) for CPU inputs; None = when the CPU has AMX-BF16 / AVX512-BF16
        (:func:`casp_hloc.utils.cpu.has_fast_bf16`). The default stages are those whose bf16
        rounding keeps the matches (RSCA, fine fusion, homography CNN); the 1/16 top-k, the 1/8
        partial softmax and the pixel-level / homography geometry stay in float32 inside them.
        bf16 in the encoders or the 1/16 interaction moves a third of the matches (their
        argmax decisions flip). channels_last: NHWC memory format for the convolutions (measured
        0.79x the time of NCHW in fast mode, lite 1152, 2 threads).
        compile: ``torch.compile`` the encoders and the 1/16 interaction (the first call per
        input size compiles). ``fast(False)`` restores the exact mode (a compiled module stays
        compiled).
        """
        if not enabled:
            for m in self.modules():
                if isinstance(m, RepVGGBlock):
                    m.unfuse()
            self.use_sdpa(False)
            self.fine_preprocess.sparse = False
            self.autocast_dtype, self.autocast_stages = None, ()
            self.coarse_matching.decisions_full_precision = False
            if self.channels_last:
                self.to(memory_format=torch.contiguous_format)
            self.channels_last = False
            return self
        from ...utils.cpu import has_fast_bf16

        if fuse:
            self.fuse_repvgg()
        self.use_sdpa(sdpa)
        self.fine_preprocess.sparse = bool(sparse_fine)
        use_bf16 = has_fast_bf16() if bf16 is None else bool(bf16)
        unknown = set(bf16_stages) - {n for n, _ in self.named_children()}
        if unknown:
            raise ValueError(f"Unknown bf16 stages {sorted(unknown)}")
        self.autocast_dtype = torch.bfloat16 if use_bf16 else None
        self.autocast_stages = tuple(bf16_stages) if use_bf16 else ()
        self.coarse_matching.decisions_full_precision = use_bf16
        if channels_last:
            self.to(memory_format=torch.channels_last)
            self.channels_last = True
        if compile:
            for m in (self.low_level_encoder, self.high_level_encoder, self.coarse_module):
                m.compile(dynamic=True)
        return self

    @property
    def precision(self) -> str:
        """'fp32' (the model's dtype) or the CPU autocast dtype of the fast mode."""
        return "bf16-autocast" if self.autocast_dtype is not None else "fp32"

    def _autocast(self, stage: str, ref: torch.Tensor):
        if stage not in self.autocast_stages or ref.device.type != "cpu":
            return contextlib.nullcontext()
        return torch.autocast("cpu", dtype=self.autocast_dtype)

    @property
    def threshold(self) -> float:
        return self.coarse_matching.threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        self.coarse_matching.threshold = float(value)

    # ------------------------------------------------------------------ forward
    def check_inputs(self, image0: torch.Tensor, image1: torch.Tensor) -> None:
        for name, img in (("image0", image0), ("image1", image1)):
            if img.ndim != 4 or img.shape[1] != 1:
                raise ValueError(f"{name} must be (N,1,H,W) gray, got shape {tuple(img.shape)}")
            h, w = img.shape[2:]
            if h % 32 or w % 32:
                raise ValueError(f"{name} sides must be multiples of 32, got {w}x{h}")
            if max(h, w) > self.max_side:
                raise ValueError(f"{name} is {w}x{h}; the long side must be <= {self.max_side}")
            if min(h, w) < 64:
                raise ValueError(f"{name} is {w}x{h}; both sides must be >= 64")
        if image0.shape[0] != image1.shape[0]:
            raise ValueError("image0 and image1 must have the same batch size")

    def images_per_call(self, height: int, width: int) -> int | None:
        """How many images of this size the full-resolution stages (low-level encoder, fine
        fusion) process per call: as many as fit ``chunk_pixels`` (at least one); None = all."""
        if self.chunk_pixels is None:
            return None
        return max(1, int(self.chunk_pixels) // (height * width))

    def encode(self, image0: torch.Tensor, image1: torch.Tensor):
        """Low-level maps of both images: [(x2_0, x2_1), (x4_0, x4_1), (x8_0, x8_1)]. Equal sizes
        run as one batch of 2N images when that fits :meth:`images_per_call`, else each side in
        calls of that many images (the per-image results are the same)."""
        per_call = self.images_per_call(*image0.shape[2:])
        if image0.shape == image1.shape and (per_call is None or per_call >= 2 * image0.shape[0]):
            with self._autocast("low_level_encoder", image0):
                feats = self.low_level_encoder(torch.cat([image0, image1]))
            return [f.chunk(2) for f in feats]
        with self._autocast("low_level_encoder", image0):
            f0, f1 = self._encode_chunked(image0), self._encode_chunked(image1)
        return list(zip(f0, f1))

    def encode_image(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """The per-image part of the forward (low- and high-level encoders, no pair interaction)
        of (N, 1, H, W) images, as the pair forward computes it for each side:

            feat_2x, feat_4x, feat_8x: (N, C, H/2, W/2), (N, C, H/4, W/4), (N, C8, H/8, W/8)
            selfcoc_16x, selfcoc_32x:  (N, H/16, W/16, D16), (N, H/32, W/32, D32)

        :meth:`match_encoded` matches two such dicts (an image encoded once serves every pair
        it is in; the results equal the pair forward's up to float rounding of batched kernels)."""
        self.check_inputs(image, image)
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        with self._autocast("low_level_encoder", image):
            x2, x4, x8 = self._encode_chunked(image)
        s16, s32 = self._high_level(x8, image.shape[2:])
        return {"feat_2x": x2, "feat_4x": x4, "feat_8x": x8, "selfcoc_16x": s16,
                "selfcoc_32x": s32}

    def feature_bytes(self, height: int, width: int) -> int:
        """Bytes of one image's :meth:`encode_image` output at this input size (float32)."""
        c2, c4, c8 = self.config["low_level_encoder"]["dim_list"]
        _, d16, d32 = self.config["high_level_encoder"]["dim_list"]
        per_level = ((c2, 2), (c4, 4), (c8, 8), (d16, 16), (d32, 32))
        return 4 * sum(c * (height // s) * (width // s) for c, s in per_level)

    def mode(self) -> tuple:
        """What of the model's execution changes its outputs besides weights and config: RepVGG
        fusion, attention kernels, sparse fine fusion, CPU autocast, memory format."""
        fused = any(m.fused is not None for m in self.modules() if isinstance(m, RepVGGBlock))
        sdpa = any(m.use_sdpa for m in self.modules() if isinstance(m, AggregatedAttentionBlock))
        return (fused, sdpa, bool(self.fine_preprocess.sparse), str(self.autocast_dtype),
                self.autocast_stages, self.channels_last)

    def _encode_chunked(self, images: torch.Tensor) -> list[torch.Tensor]:
        n = images.shape[0]
        step = self.images_per_call(*images.shape[2:]) or n
        if step >= n:
            return self.low_level_encoder(images)
        outs: list[torch.Tensor] = []
        for start in range(0, n, step):
            part = self.low_level_encoder(images[start:start + step])
            if not outs:
                outs = [p.new_empty((n,) + p.shape[1:]) for p in part]
            for o, p in zip(outs, part):
                o[start:start + step] = p
            del part
        return outs

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, Any]:
        """Match a batch of image pairs.

        Input keys:
            image0, image1: (N, 1, H, W) float32 gray in [0, 1], sides multiples of 32.
            scale0, scale1 (optional): (N, 2) original/resized ratio; points are multiplied by it
                (the official rule, ``p * scale``).
            spv_prior0to1 / spv_prior1to0 (training only): (N, L16[, r]) int64 ground-truth
                priors (one-to-many, best first, -1 = none), injected into the top-k.
            spv_coarse_indices (training only): (3, M) int64 ground-truth 1/8 matches used by the
                fine stage instead of the predicted ones.
            pe_offset0, pe_offset1 (optional, position-robust training): (row, col) offset in
                1/8 tokens at which the additive 1/8 positional table is read (default (0, 0),
                the official rule); the 1/32 RoPE, which only sees relative positions, is unchanged.
        Output keys (M = number of matches over the batch):
            points0, points1: (M, 2) float32 (x, y) in input pixels, pixel centres at integers
                (times scale0/scale1 if given); only points1 is sub-pixel.
            scores: (M,) coarse confidence.
            coarse_indices: (3, M) int64 (batch, i, j) 1/8 tokens, sorted by batch then i
                (alias coarse_cls_indices).
            points0_coarse / points1_coarse, points0_pixel / points1_pixel (M, 2).
            fine_cls_heatmap (M,64,64), fine_cls_indices (3,M), fine_cls_biases0/1 (M,2),
            fine_reg_four_point (M,2,2,2), fine_reg_biases (M,2).
            intermediates: feat_2x/4x/8x{0,1}, selfcoc_16x/32x{0,1}, interaction_16x{0,1}
                (NCHW), prior_topk*, rsca_*, coarse_candidates*, coarse_heatmap*.
            training only: sim16 (N,L16_0,L16_1), feat8_0/feat8_1 (N,L8,C8), fine_cls_sim (M,64,64).
        """
        image0, image1 = data["image0"], data["image1"]
        self.check_inputs(image0, image1)
        if self.channels_last:
            image0 = image0.contiguous(memory_format=torch.channels_last)
            image1 = image1.contiguous(memory_format=torch.channels_last)
        out: dict[str, Any] = {}
        x2, x4, x8 = self._encode_into(out, image0, image1)
        high = (self._high_level(x8[0], image0.shape[2:], data.get("pe_offset0")),
                self._high_level(x8[1], image1.shape[2:], data.get("pe_offset1")))
        return self._pair_stages(out, data, x2, x4, x8, high)

    def match_encoded(self, feats0: dict[str, torch.Tensor], feats1: dict[str, torch.Tensor]
                      ) -> dict[str, Any]:
        """The pair part of the forward on two :meth:`encode_image` outputs of equal batch size
        N (image n of ``feats0`` is matched with image n of ``feats1``); the output keys are
        those of :meth:`forward` (without ``scale0`` / ``scale1``: points in input pixels)."""
        if feats0["feat_8x"].shape[0] != feats1["feat_8x"].shape[0]:
            raise ValueError("feats0 and feats1 must have the same batch size")
        out: dict[str, Any] = {}
        x2, x4, x8 = ((feats0[k], feats1[k]) for k in ("feat_2x", "feat_4x", "feat_8x"))
        out.update(feat_2x0=x2[0], feat_2x1=x2[1], feat_4x0=x4[0], feat_4x1=x4[1],
                   feat_8x0=x8[0], feat_8x1=x8[1])
        high = ((feats0["selfcoc_16x"], feats0["selfcoc_32x"]),
                (feats1["selfcoc_16x"], feats1["selfcoc_32x"]))
        return self._pair_stages(out, {}, x2, x4, x8, high)

    def _pair_stages(self, out: dict, data: dict, x2, x4, x8, high) -> dict[str, Any]:
        """Everything after the per-image encoders: the 1/16 interaction, the 1/8 matches and the
        fine stages, from each side's maps (pairs (image0, image1))."""
        hw0 = tuple(8 * v for v in x8[0].shape[2:])
        i16 = self._interact_into(out, high, x8)
        coarse = self._match_coarse_into(out, data, x8, i16)
        # point geometry in float32 (float64 in a float64 model) even under autocast: bf16 / fp16
        # would round coordinates >= 256 / 2048 to whole (or coarser) pixels
        pdt = torch.promote_types(x8[0].dtype, torch.float32)
        pts0, pts1 = self._coarse_points_into(out, x8, pdt)
        self._match_fine_into(out, coarse, x2, x4, x8[0], hw0)
        self._points_into(out, data, pts0, pts1, pdt)
        return out

    def _encode_into(self, out: dict, image0: torch.Tensor, image1: torch.Tensor):
        """The 1/2, 1/4 and 1/8 CNN features, each a pair (image0, image1)."""
        (x2_0, x2_1), (x4_0, x4_1), (x8_0, x8_1) = self.encode(image0, image1)
        out.update(feat_2x0=x2_0, feat_2x1=x2_1, feat_4x0=x4_0, feat_4x1=x4_1,
                   feat_8x0=x8_0, feat_8x1=x8_1)
        return (x2_0, x2_1), (x4_0, x4_1), (x8_0, x8_1)

    def _high_level(self, x8: torch.Tensor, hw, offset=None):
        """The 1/16 and 1/32 self-attention levels of one side's 1/8 maps (the additive
        positional table read at ``offset``, see :meth:`_pe_window`): (s16, s32) channels last."""
        pe = self.positional_encoding(*hw).to(x8.dtype)
        with self._autocast("high_level_encoder", x8):
            return self.high_level_encoder(x8 + self._pe_window(pe, x8.shape[1:], offset))

    def _interact_into(self, out: dict, high, x8):
        """The 1/16 interaction of the two images' self-attention levels (RoPE at 1/32);
        returns the interaction pair."""
        (s16_0, s32_0), (s16_1, s32_1) = high
        out.update(selfcoc_16x0=s16_0.permute(0, 3, 1, 2), selfcoc_32x0=s32_0.permute(0, 3, 1, 2),
                   selfcoc_16x1=s16_1.permute(0, 3, 1, 2), selfcoc_32x1=s32_1.permute(0, 3, 1, 2))
        rope0, rope1 = (self.positional_encoding(8 * x.shape[2], 8 * x.shape[3])[
            : s32.shape[1], : s32.shape[2]].to(x.dtype) for x, s32 in zip(x8, (s32_0, s32_1)))
        with self._autocast("coarse_module", s16_0):
            i16_0, i16_1 = self.coarse_module(high[0], high[1], rope0, rope1)
        out.update(interaction_16x0=i16_0, interaction_16x1=i16_1)
        return i16_0, i16_1

    def _match_coarse_into(self, out: dict, data: dict, x8, i16) -> dict:
        """The 1/8 matches (``coarse_indices``; the ground-truth ones in training when given)."""
        training = self.training
        with self._autocast("coarse_matching", x8[0]):
            coarse = self.coarse_matching(
                x8[0], x8[1], i16[0], i16[1],
                data.get("spv_prior0to1") if training else None,
                data.get("spv_prior1to0") if training else None)
        out.update(coarse)
        if training:
            out["feat8_0"] = coarse["rsca_8x0"].flatten(2).transpose(1, 2)
            out["feat8_1"] = coarse["rsca_8x1"].flatten(2).transpose(1, 2)
            if "spv_coarse_indices" in data:
                out["coarse_indices"] = data["spv_coarse_indices"]
        out["coarse_cls_indices"] = out["coarse_indices"]
        return coarse

    @staticmethod
    def _coarse_points_into(out: dict, x8, pdt: torch.dtype):
        """Input-pixel positions of the 1/8 tokens of the matches (``points*_coarse``)."""
        _, i, j = out["coarse_indices"]
        w8_0, w8_1 = x8[0].shape[3], x8[1].shape[3]
        pts0 = 8 * torch.stack([i % w8_0, i // w8_0], dim=-1).to(pdt)
        pts1 = 8 * torch.stack([j % w8_1, j // w8_1], dim=-1).to(pdt)
        out.update(points0_coarse=pts0, points1_coarse=pts1)
        return pts0, pts1

    def _match_fine_into(self, out: dict, coarse: dict, x2, x4, x8_0, image_hw) -> None:
        """The pixel-level (classification) and sub-pixel (regression) refinement windows."""
        indices = out["coarse_indices"]
        if indices.shape[1] == 0:
            out.update(self._empty_fine(x8_0))
            return
        with self._autocast("fine_preprocess", x8_0):
            w0, w1 = self.fine_preprocess([x2[0], x4[0], coarse["rsca_8x0"]],
                                          [x2[1], x4[1], coarse["rsca_8x1"]], indices,
                                          self.images_per_call(*image_hw))
        out.update(fine_window0=w0, fine_window1=w1)
        with self._autocast("fine_cls_matching", x8_0):
            out.update(self.fine_cls_matching(w0, w1))
        with self._autocast("fine_reg_matching", x8_0):
            out.update(self.fine_reg_matching(w0, w1, out["fine_cls_biases0"],
                                              out["fine_cls_biases1"]))

    @staticmethod
    def _points_into(out: dict, data: dict, pts0, pts1, pdt: torch.dtype) -> None:
        """Pixel and sub-pixel points, and the output points (times ``scale0``/``scale1``)."""
        b = out["coarse_indices"][0]
        bias0, bias1 = out["fine_cls_biases0"].to(pdt), out["fine_cls_biases1"].to(pdt)
        out["points0_pixel"] = pts0 + bias0
        out["points1_pixel"] = pts1 + bias1
        out["points0_subpixel"] = out["points0_pixel"]
        out["points1_subpixel"] = out["points1_pixel"] + 4 * out["fine_reg_biases"].to(pdt)
        p0, p1 = out["points0_subpixel"], out["points1_subpixel"]
        if "scale0" in data:
            p0 = p0 * data["scale0"][b]
        if "scale1" in data:
            p1 = p1 * data["scale1"][b]
        out["points0"], out["points1"] = p0, p1

    @staticmethod
    def _pe_window(pe: torch.Tensor, chw: tuple[int, int, int], offset=None) -> torch.Tensor:
        """(C8, h8, w8) window of the (T, T, D) positional table starting at ``offset`` (row, col)
        in 1/8 tokens (None = the official (0, 0))."""
        c8, h8, w8 = chw
        oy, ox = (0, 0) if offset is None else (int(v) for v in offset)
        if oy < 0 or ox < 0 or oy + h8 > pe.shape[0] or ox + w8 > pe.shape[1]:
            raise ValueError(f"pe_offset {(oy, ox)} puts a {h8}x{w8} token map outside the "
                             f"{pe.shape[0]}x{pe.shape[1]} positional table")
        return pe.permute(2, 0, 1)[:c8, oy:oy + h8, ox:ox + w8]

    @staticmethod
    def _empty_fine(ref: torch.Tensor) -> dict[str, torch.Tensor]:
        z2 = ref.new_zeros(0, 2)
        return {"fine_cls_sim": ref.new_zeros(0, 64, 64), "fine_cls_heatmap": ref.new_zeros(0, 64, 64),
                "fine_cls_indices": torch.zeros(3, 0, dtype=torch.long, device=ref.device),
                "fine_cls_biases0": z2, "fine_cls_biases1": z2.clone(),
                "fine_reg_four_point": ref.new_zeros(0, 2, 2, 2), "fine_reg_biases": z2.clone(),
                "fine_reg_homography": ref.new_zeros(0, 3, 3)}
