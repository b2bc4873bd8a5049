"""Hybrid interaction at 1/16 (and 1/32): merge, cross context-cluster, aggregated self- and
cross-attention. Every block is shared by both images and applied sequentially (image 1 sees the
already updated image 0). Tensors are channel-last (n, h, w, C).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .encoder import cosine_sigmoid
from .position_encoding import apply_rope


def upsample2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 (align_corners=False) of a channel-last map."""
    y = F.interpolate(x.permute(0, 3, 1, 2), scale_factor=2.0, mode="bilinear", align_corners=False)
    return y.permute(0, 2, 3, 1)


def maxpool2(x: torch.Tensor) -> torch.Tensor:
    """2x2 max-pool of a channel-last map."""
    return F.max_pool2d(x.permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1)


class MergeBlock(nn.Module):
    """Fuse 1/32 into 1/16 and back: m = LN(MLP([x16, up(x32)])); x16 += m; x32 += maxpool(m)."""

    def __init__(self, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x16: torch.Tensor, x32: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = self.norm(self.mlp(torch.cat([x16, upsample2(x32)], dim=-1)))
        return x16 + m, x32 + maxpool2(m)


class CrossContextCluster(nn.Module):
    """Each 1/16 token of x0 takes the value of its most similar 1/32 token of x1 (per head)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.proj0 = nn.Linear(dim, dim)
        self.proj1 = nn.Linear(dim, 2 * dim)
        self.out_proj = nn.Linear(dim, dim)
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.zeros(1))

    def forward(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        """x0 (n,h,w,C), x1 (n,h',w',C) -> message (n,h,w,C)."""
        n, h, w, c = x0.shape
        heads, hd = self.num_heads, c // self.num_heads
        p0 = self.proj0(x0).reshape(n, h * w, heads, hd).transpose(1, 2).flatten(0, 1)
        z1 = self.proj1(x1).reshape(n, -1, heads, 2 * hd).transpose(1, 2).flatten(0, 1)
        p1, v1 = z1[..., :hd], z1[..., hd:]
        sim = cosine_sigmoid(p0, p1, self.alpha, self.beta)      # (n*heads, L0, L1)
        best, assign = sim.max(dim=-1)                           # first maximum on ties
        msg = best[..., None] * torch.gather(v1, 1, assign[..., None].expand(-1, -1, hd))
        msg = msg.reshape(n, heads, h, w, hd).permute(0, 2, 3, 1, 4).reshape(n, h, w, c)
        return self.out_proj(msg)


class CrossCoCBlock(nn.Module):
    """x0 + LN(Conv3x3(GELU(Linear([x0, LN(CrossContextCluster(x0, x1))]))))."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.context_cluster = CrossContextCluster(dim, num_heads)
        self.norm1 = nn.LayerNorm(dim)
        self.linear = nn.Linear(2 * dim, 2 * dim)
        self.conv = nn.Conv2d(2 * dim, dim, 3, 1, 1)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        m = self.norm1(self.context_cluster(x0, x1))
        t = F.gelu(self.linear(torch.cat([x0, m], dim=-1)))
        t = self.conv(t.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return x0 + self.norm2(t)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, num_heads: int,
              use_sdpa: bool = False) -> torch.Tensor:
    """Multi-head attention on (..., L, C) tensors; heads are contiguous channel groups."""
    *batch, lq, c = q.shape
    hd = c // num_heads

    def split(t):
        return t.reshape(*t.shape[:-1], num_heads, hd).transpose(-2, -3)

    q, k, v = split(q), split(k), split(v)
    if use_sdpa:
        out = F.scaled_dot_product_attention(q, k, v)
    else:
        out = torch.softmax((q * hd ** -0.5) @ k.transpose(-1, -2), dim=-1) @ v
    return out.transpose(-2, -3).reshape(*batch, lq, c)


class AggregatedAttentionBlock(nn.Module):
    """Attention on 2x2-aggregated tokens (depthwise conv for queries, max-pool for keys/values),
    message upsampled back to 1/16 and fused with a concat-MLP. RoPE when a table is given."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.use_sdpa = False
        self.patch_embed0 = nn.Conv2d(dim, dim, 2, 2, groups=dim, bias=False)
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.out_proj = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(),
                                 nn.Linear(2 * dim, dim, bias=False))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor,
                rope: torch.Tensor | None = None) -> torch.Tensor:
        """x0 (n,h,w,C) queries, x1 (n,h',w',C) keys/values, rope (h/2,w/2,C) or None."""
        n, h, w, c = x0.shape
        qsrc = self.patch_embed0(x0.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)  # (n,h/2,w/2,C)
        kvsrc = maxpool2(x1)
        q, k, v = self.q_proj(qsrc), self.k_proj(kvsrc), self.v_proj(kvsrc)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        msg = attention(q.flatten(1, 2), k.flatten(1, 2), v.flatten(1, 2), self.num_heads,
                        self.use_sdpa)
        m = self.norm1(self.out_proj(msg)).reshape(n, h // 2, w // 2, c)
        m = upsample2(m)
        return x0 + self.norm2(self.mlp(torch.cat([x0, m], dim=-1)))


class HybridInteraction(nn.Module):
    """num_layers x (merge, cross-CoC, self-attention with RoPE, cross-attention)."""

    def __init__(self, dim: int, num_heads: int, num_layers: int):
        super().__init__()
        self.merge_blocks = nn.ModuleList([MergeBlock(dim) for _ in range(num_layers)])
        self.cross_coc_blocks = nn.ModuleList(
            [CrossCoCBlock(dim, num_heads) for _ in range(num_layers)])
        self.self_attention_blocks = nn.ModuleList(
            [AggregatedAttentionBlock(dim, num_heads) for _ in range(num_layers)])
        self.cross_attention_blocks = nn.ModuleList(
            [AggregatedAttentionBlock(dim, num_heads) for _ in range(num_layers)])

    def forward(self, feats0: list[torch.Tensor], feats1: list[torch.Tensor],
                rope0: torch.Tensor, rope1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats = [x16 (n,h16,w16,C), x32 (n,h32,w32,C)], rope (h32,w32,C) -> x16_0, x16_1 NCHW."""
        (x0, y0), (x1, y1) = feats0, feats1
        for merge, ccoc, sa, ca in zip(self.merge_blocks, self.cross_coc_blocks,
                                       self.self_attention_blocks, self.cross_attention_blocks):
            x0, y0 = merge(x0, y0)
            x1, y1 = merge(x1, y1)
            x0 = ccoc(x0, y1)
            x1 = ccoc(x1, y0)
            x0 = sa(x0, x0, rope0)
            x1 = sa(x1, x1, rope1)
            x0 = ca(x0, x1)
            x1 = ca(x1, x0)
        return x0.permute(0, 3, 1, 2), x1.permute(0, 3, 1, 2)
