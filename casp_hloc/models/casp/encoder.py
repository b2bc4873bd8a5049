"""Feature encoders of CasP.

* :class:`LowLevelEncoder` — RepVGG CNN (training form, three branches) giving maps at 1/2, 1/4, 1/8.
* :class:`HighLevelEncoder` — two stride-2 convolutions, each followed by self context-cluster
  blocks (Self-CoC), giving channel-last maps at 1/16 and 1/32.

Deviation from the paper, as in the official code: the sigmoid is applied to
``alpha * cos + beta`` before clustering, so aggregation and dispatch both use the sigmoid
similarity; anchors are adaptive-max-pooled points and values.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvBN(nn.Sequential):
    """Conv (no bias) followed by BatchNorm; state-dict names ``conv`` and ``bn``."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int, padding: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride, padding, bias=False)
        self.bn = nn.BatchNorm2d(cout)


class RepVGGBlock(nn.Module):
    """``ReLU(BN(conv3x3 x) + BN(conv1x1 x) [+ BN(x)])``; identity branch iff cin == cout, stride 1.

    :meth:`fuse` folds the branches into one 3x3 conv used in eval mode. The fused conv is not a
    registered submodule (the state_dict keeps the training form that checkpoints use); it follows
    ``.to()`` / ``.half()`` through :meth:`_apply`, and loading a state_dict drops it.
    """

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.rbr_identity = nn.BatchNorm2d(cin) if cin == cout and stride == 1 else None
        self.rbr_dense = ConvBN(cin, cout, 3, stride, 1)
        self.rbr_1x1 = ConvBN(cin, cout, 1, stride, 0)
        self.fused: nn.Conv2d | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused is not None and not self.training:
            return F.relu(self.fused(x), inplace=True)
        # accumulated in place: same additions in the same order as d + o + i, fewer live maps
        y = self.rbr_dense(x)
        y += self.rbr_1x1(x)
        if self.rbr_identity is not None:
            y += self.rbr_identity(x)
        return F.relu(y, inplace=True)

    @torch.no_grad()
    def fuse(self) -> None:
        """Fold the three branches into one 3x3 conv (faster; NOT bit-exact, off by default).
        The folding is computed in float64 and rounded once to the weights' dtype."""
        def fold(kernel, bn):
            scale = bn.weight.double() / (bn.running_var.double() + bn.eps).sqrt()
            return (kernel.double() * scale.reshape(-1, 1, 1, 1),
                    bn.bias.double() - bn.running_mean.double() * scale)

        dense = self.rbr_dense.conv
        k3, b3 = fold(dense.weight, self.rbr_dense.bn)
        k1, b1 = fold(self.rbr_1x1.conv.weight, self.rbr_1x1.bn)
        kernel, bias = k3 + F.pad(k1, [1, 1, 1, 1]), b3 + b1
        if self.rbr_identity is not None:
            cin = k3.shape[1]
            eye = torch.zeros_like(k3)
            eye[torch.arange(cin), torch.arange(cin), 1, 1] = 1.0
            ki, bi = fold(eye, self.rbr_identity)
            kernel, bias = kernel + ki, bias + bi
        conv = nn.Conv2d(dense.in_channels, dense.out_channels, 3, dense.stride, 1, bias=True,
                         device=dense.weight.device, dtype=dense.weight.dtype)
        conv.weight.copy_(kernel)
        conv.bias.copy_(bias)
        conv.requires_grad_(False)
        object.__setattr__(self, "fused", conv)  # plain attribute: not in the state_dict

    def unfuse(self) -> None:
        object.__setattr__(self, "fused", None)

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        if self.fused is not None:
            self.fused._apply(fn, recurse)
        return self

    def _load_from_state_dict(self, *args, **kwargs):
        self.unfuse()  # new weights: the fused conv would be stale
        super()._load_from_state_dict(*args, **kwargs)


def _stage(cin: int, cout: int, num_blocks: int, stride: int) -> nn.Sequential:
    blocks = [RepVGGBlock(cin, cout, stride)]
    blocks += [RepVGGBlock(cout, cout, 1) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


class LowLevelEncoder(nn.Module):
    """RepVGG encoder: 7x7/2 stem, stage1 (1/2), stage2 (1/4), stage3 (1/8)."""

    def __init__(self, dim_list: list[int], num_blocks_list: list[int]):
        super().__init__()
        c2, c4, c8 = dim_list
        n1, n2, n3 = num_blocks_list
        # registration order reproduces the official state_dict order (stage2, stage3, stem, stage1)
        self.stage2 = _stage(c2, c4, n2, 2)
        self.stage3 = _stage(c4, c8, n3, 2)
        self.conv = nn.Conv2d(1, c2, 7, 2, 3, bias=False)
        self.norm = nn.BatchNorm2d(c2)
        self.stage1 = _stage(c2, c2, n1, 1)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image (N,1,H,W) -> [x_2x (N,C2,H/2,W/2), x_4x (N,C4,H/4,W/4), x_8x (N,C8,H/8,W/8)]."""
        x2 = self.stage1(F.relu(self.norm(self.conv(image))))
        x4 = self.stage2(x2)
        x8 = self.stage3(x4)
        return [x2, x4, x8]


def cosine_sigmoid(points: torch.Tensor, anchors: torch.Tensor, alpha: torch.Tensor,
                   beta: torch.Tensor) -> torch.Tensor:
    """sigmoid(alpha * cos(points_i, anchors_j) + beta): (B, L, d), (B, A, d) -> (B, L, A)."""
    cos = F.normalize(points, dim=-1) @ F.normalize(anchors, dim=-1).transpose(-1, -2)
    if torch.is_grad_enabled() and (cos.requires_grad or alpha.requires_grad):
        return torch.sigmoid(alpha * cos + beta)
    return cos.mul_(alpha).add_(beta).sigmoid_()  # the same ops in place: one (B, L, A) buffer


class SelfContextCluster(nn.Module):
    """Cluster tokens around adaptive-max-pooled anchors, aggregate, and dispatch back."""

    def __init__(self, dim: int, num_heads: int, num_anchors: int):
        super().__init__()
        self.num_heads = num_heads
        self.num_anchors = num_anchors
        self.proj = nn.Linear(dim, 2 * dim)
        self.out_proj = nn.Linear(dim, dim)
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (n,h,w,C) channel-last -> message (n,h,w,C)."""
        n, h, w, c = x.shape
        heads, hd = self.num_heads, c // self.num_heads
        z = self.proj(x).reshape(n, h, w, heads, 2 * hd).permute(0, 3, 4, 1, 2)
        z = z.reshape(n * heads, 2 * hd, h, w)                     # (n*heads, 2hd, h, w)
        anchors = F.adaptive_max_pool2d(z, self.num_anchors).flatten(2).transpose(1, 2)
        z = z.flatten(2).transpose(1, 2)                          # (n*heads, L, 2hd)
        points, values = z[..., :hd], z[..., hd:]
        anchor_points, anchor_values = anchors[..., :hd], anchors[..., hd:]
        sim = cosine_sigmoid(points, anchor_points, self.alpha, self.beta)  # (B, L, A)
        best, assign = sim.max(dim=-1)                            # first maximum on ties
        mask = torch.zeros_like(sim).scatter_(-1, assign[..., None], 1.0)
        weights = sim * mask                                      # (B, L, A) one non-zero per row
        centers = (weights.transpose(1, 2) @ values + anchor_values) / (
            weights.sum(dim=1)[..., None] + 1.0)                  # (B, A, hd)
        out = weights @ centers                                   # (B, L, hd) = s_i * A_j*(i)
        out = out.reshape(n, heads, h, w, hd).permute(0, 2, 3, 1, 4).reshape(n, h, w, c)
        return self.out_proj(out)


class SelfCoCBlock(nn.Module):
    """x + LN(MLP([x, LN(SelfContextCluster(x))]))."""

    def __init__(self, dim: int, num_heads: int, num_anchors: int):
        super().__init__()
        self.context_cluster = SelfContextCluster(dim, num_heads, num_anchors)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = self.norm1(self.context_cluster(x))
        return x + self.norm2(self.mlp(torch.cat([x, m], dim=-1)))


class HighLevelEncoder(nn.Module):
    """Self-CoC encoder: 1/8 (NCHW, with PE) -> [x_16x (n,h16,w16,D), x_32x (n,h32,w32,D)]."""

    def __init__(self, dim_list: list[int], num_blocks_list: list[int], num_heads_list: list[int],
                 num_anchors_list: list[int]):
        super().__init__()
        cin, d16, d32 = dim_list
        self.patch_embeds = nn.ModuleList(
            [nn.Conv2d(cin, d16, 3, 2, 1), nn.Conv2d(d16, d32, 3, 2, 1)])
        self.layers = nn.ModuleList([
            nn.Sequential(*[SelfCoCBlock(d, heads, anchors) for _ in range(blocks)])
            for d, blocks, heads, anchors in zip(
                [d16, d32], num_blocks_list, num_heads_list, num_anchors_list)
        ])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for embed, layer in zip(self.patch_embeds, self.layers):
            x = layer(embed(x).permute(0, 2, 3, 1))
            outs.append(x)
            x = x.permute(0, 3, 1, 2)
        return outs
