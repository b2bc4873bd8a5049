"""Cascaded coarse matching: one-to-many priors at 1/16, region-selective cross-attention (RSCA)
and one-to-one matching at 1/8 with the partial softmax.

The partial-softmax lookup is sparse here (exactly equal products to the official dense
L8 x L8 scatter, without its O(L8^2) memory): the reverse probability of a candidate is found
at the cell level (is this cell among the priors of its prior cell, and at which rank). RSCA
keys and values are projected once per cell and then gathered (the official code gathers the
cells and projects every gathered copy: the same rows, k times over).
"""
from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn

from .fine_matching import full_precision


def patchify(x: torch.Tensor) -> torch.Tensor:
    """(n, C, h8, w8) -> (n, L16, 4, C): cell k = 1/16 token k, members (dy, dx) row-major."""
    n, c, h, w = x.shape
    x = x.reshape(n, c, h // 2, 2, w // 2, 2).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(n, (h // 2) * (w // 2), 4, c)


def unpatchify(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (n, L16, 4, C) -> (n, C, h8, w8)."""
    n, _, _, c = x.shape
    x = x.reshape(n, h // 2, w // 2, 2, 2, c).permute(0, 5, 1, 3, 2, 4)
    return x.reshape(n, c, h, w)


def cells_to_raster(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(n, L16, 4, K) per-cell rows -> (n, L8, K) in 1/8 raster order."""
    n, _, _, k = x.shape
    x = x.reshape(n, h // 2, w // 2, 2, 2, k).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(n, h * w, k)


def gather_cells(cells: torch.Tensor, priors: torch.Tensor) -> torch.Tensor:
    """cells (n, L16', 4, C), priors (n, L16, k) -> (n, L16, 4k, C) ordered (prior rank, member).
    Whole cells are copied by index (one index per cell, not one per element)."""
    n, l, k = priors.shape
    rows = (priors + cells.shape[1] * torch.arange(n, device=priors.device)[:, None, None])
    out = cells.flatten(0, 1).index_select(0, rows.flatten())        # (n*L16*k, 4, C)
    return out.reshape(n, l, 4 * k, cells.shape[-1])


def split_heads(cells: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(n, L, 4, C) -> (n, heads, L, 4, C/heads), contiguous."""
    n, l, m, c = cells.shape
    return cells.reshape(n, l, m, num_heads, c // num_heads).permute(0, 3, 1, 2, 4).contiguous()


def cell_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, priors: torch.Tensor
                   ) -> torch.Tensor:
    """Head-split region attention: q (n, h, L, 4, d) attends, per cell, to the 4k tokens of
    the prior cells of k / v (n, h, L', 4, d) -> (n, h, L, 4, d). The keys and values are
    gathered straight into the head-split layout, so no gathered copy is re-laid out."""
    n, h, d = k.shape[0], k.shape[1], k.shape[-1]
    heads_priors = priors[:, None].expand(-1, h, -1, -1).flatten(0, 1)   # (n*h, L, k)

    def gather(t):  # (n, h, L', 4, d) -> (n, h, L, 4k, d): the cells of every head at once
        return gather_cells(t.flatten(0, 1), heads_priors).unflatten(0, (n, h))

    kg, vg = gather(k), gather(v)
    return torch.softmax((q * d ** -0.5) @ kg.transpose(-1, -2), dim=-1) @ vg


def prior_candidates(priors: torch.Tensor, w16_other: int) -> torch.Tensor:
    """(n, L16, k) 1/16 priors of the other image -> (n, L16, 4k) 1/8 token indices there."""
    row, col = priors // w16_other, priors % w16_other
    dy = torch.tensor([0, 0, 1, 1], device=priors.device)
    dx = torch.tensor([0, 1, 0, 1], device=priors.device)
    cand = (2 * row[..., None] + dy) * (2 * w16_other) + (2 * col[..., None] + dx)
    return cand.flatten(-2)


class RegionSelectiveBlock(nn.Module):
    """Each 1/8 cell (4 tokens) attends to the 4k tokens of its prior cells; conv FFN on the map.
    The gathered keys / values are built for ``gathered_elements`` values at a time."""

    gathered_elements = 1 << 22

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.out_proj = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Conv2d(2 * dim, 2 * dim, 1, bias=False), nn.ReLU(),
                                 nn.Conv2d(2 * dim, dim, 3, 1, 1, bias=False))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, other: torch.Tensor, priors: torch.Tensor, h: int,
                w: int) -> torch.Tensor:
        """x (n, L16, 4, C) cells attend to the cells of ``other`` (n, L16', 4, C) named by
        ``priors`` (n, L16, k) -> (n, L16, 4, C)."""
        heads = self.num_heads
        kc, vc = split_heads(self.k_proj(other), heads), split_heads(self.v_proj(other), heads)
        q = split_heads(self.q_proj(x), heads)                         # (n, h, L16, 4, d)
        n, _, l, _, d = q.shape
        c = heads * d
        step = max(1, self.gathered_elements // (4 * priors.shape[-1] * c))
        parts = []
        for s in range(0, l, step):  # cells are independent: bounded memory, same results
            parts.append(cell_attention(q[:, :, s:s + step], kc, vc, priors[:, s:s + step]))
        msg = parts[0] if len(parts) == 1 else torch.cat(parts, dim=2)
        del parts, kc, vc, q
        msg = msg.permute(0, 2, 3, 1, 4).reshape(n, l, 4, c)
        m = self.norm1(self.out_proj(msg))
        t = unpatchify(torch.cat([x, m], dim=-1), h, w)
        del m
        t = patchify(self.mlp(t))
        return x + self.norm2(t)


class RegionSelectiveTransformer(nn.Module):
    """RSCA: fuse 1/8 and 1/16 maps, then alternate region-selective blocks over both images."""

    def __init__(self, dim_list: list[int], num_heads: int, num_layers: int):
        super().__init__()
        c8, d = dim_list
        self.proj0 = nn.Conv2d(c8, d, 1, bias=False)
        self.proj1 = nn.Conv2d(d, d, 1, bias=False)
        self.fusion = nn.Sequential(
            nn.Conv2d(d, d, 3, 1, 1, bias=False), nn.BatchNorm2d(d), nn.LeakyReLU(0.01),
            nn.Conv2d(d, c8, 3, 1, 1, bias=False))
        self.layers = nn.ModuleList(
            [RegionSelectiveBlock(c8, num_heads) for _ in range(num_layers)])

    def fuse(self, x8: torch.Tensor, x16: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(self.proj1(x16), scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.fusion(self.proj0(x8) + up)


class CoarseMatching(nn.Module):
    """1/16 top-k priors -> RSCA -> 1/8 partial softmax -> thresholded mutual nearest neighbours."""

    def __init__(self, dim_list: list[int], num_heads: int, num_layers: int, topk: int,
                 threshold: float, border_removal: int, temperature: float = 0.1):
        super().__init__()
        self.topk = topk
        self.threshold = threshold
        self.border_removal = border_removal
        self.temperature = temperature
        self.region_selective_module = RegionSelectiveTransformer(dim_list, num_heads, num_layers)
        offsets = torch.tensor([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=torch.long)
        self.register_buffer("grid", offsets, persistent=False)  # (dy, dx) cell members
        # under autocast: take the 1/16 top-k and the 1/8 partial softmax in full precision
        # (low-precision products reorder near-tied priors and candidates)
        self.decisions_full_precision = False

    def priors(self, f0: torch.Tensor, f1: torch.Tensor, c: int, spv0=None, spv1=None):
        """f0 (n,D,h,w), f1 (n,D,h',w') -> sim16 (n,L0,L1), priors0->1 (n,L0,k), priors1->0."""
        sim = f0.flatten(2).transpose(1, 2) @ f1.flatten(2) / c
        k0 = min(self.topk, sim.shape[2])
        k1 = min(self.topk, sim.shape[1])
        if k0 < self.topk or k1 < self.topk:
            raise ValueError(f"Images too small for top-{self.topk} priors at 1/16: "
                             f"{sim.shape[1]} and {sim.shape[2]} tokens")
        v01, p01 = sim.topk(self.topk, dim=-1)
        v10, p10 = sim.transpose(1, 2).topk(self.topk, dim=-1)
        if spv0 is not None:
            p01 = inject_ground_truth(p01, spv0)
        if spv1 is not None:
            p10 = inject_ground_truth(p10, spv1)
        return sim, (p01, v01), (p10, v10)

    def forward(self, x8_0, x8_1, x16_0, x16_1, spv_prior0to1=None, spv_prior1to0=None) -> dict:
        """Inputs NCHW: x8_* (n,C8,h8,w8) raw encoder maps, x16_* (n,D,h16,w16) interaction maps.

        Returns a dict: sim16, prior_topk0_to_1/1_to_0 (n,L16,k) and their similarity values
        prior_topk_values*, rsca_fused_8x0/1, rsca_8x0/1
        (n,C8,h8,w8), coarse_candidates0_to_1 (n,L8_0,4k), coarse_candidates1_to_0 (n,4k,L8_1),
        coarse_logits0 (n,L8_0,4k), coarse_logits1 (n,4k,L8_1), coarse_heatmap0_to_1/1_to_0,
        coarse_indices (3,M) int64 (b, i, j), scores (M,).
        """
        c = x8_0.shape[1]
        (h0, w0), (h1, w1) = x8_0.shape[2:], x8_1.shape[2:]
        with self._decision_precision(x8_0):
            sim16, (p01, v01), (p10, v10) = self.priors(
                *self._full(x16_0, x16_1), c, spv_prior0to1, spv_prior1to0)

        rsca = self.region_selective_module
        if x8_0.shape == x8_1.shape and x16_0.shape == x16_1.shape:
            fused0, fused1 = rsca.fuse(torch.cat([x8_0, x8_1]), torch.cat([x16_0, x16_1])).chunk(2)
        else:
            fused0, fused1 = rsca.fuse(x8_0, x16_0), rsca.fuse(x8_1, x16_1)
        cells0, cells1 = patchify(fused0), patchify(fused1)
        for block in rsca.layers:
            cells0 = block(cells0, cells1, p01, h0, w0)
            cells1 = block(cells1, cells0, p10, h1, w1)

        # partial softmax over the 4k candidates of each cell (cell layout (n, L16, 4, 4k))
        with self._decision_precision(x8_0):
            cf0, cf1 = self._full(cells0, cells1)
            g1, g0 = gather_cells(cf1, p01), gather_cells(cf0, p10)
            logits0 = cf0 @ g1.transpose(-1, -2) / c / self.temperature
            logits1 = cf1 @ g0.transpose(-1, -2) / c / self.temperature
            del g0, g1, cf0, cf1
            q0, q1 = logits0.softmax(-1), logits1.softmax(-1)
            heat01 = cells_to_raster(q0 * reverse_probabilities(q1, p01, p10), h0, w0)
            heat10 = cells_to_raster(q1 * reverse_probabilities(q0, p10, p01), h1, w1)
            del q0, q1
        logits0, logits1 = cells_to_raster(logits0, h0, w0), cells_to_raster(logits1, h1, w1)
        cand01 = cells_to_raster(prior_candidates(p01, w1 // 2)[:, :, None].expand(-1, -1, 4, -1),
                                 h0, w0)                      # (n, L8_0, 4k) image1 tokens
        cand10 = cells_to_raster(prior_candidates(p10, w0 // 2)[:, :, None].expand(-1, -1, 4, -1),
                                 h1, w1)                      # (n, L8_1, 4k) image0 tokens

        out = {
            "sim16": sim16, "prior_topk0_to_1": p01, "prior_topk1_to_0": p10,
            "prior_topk_values0_to_1": v01, "prior_topk_values1_to_0": v10,
            "rsca_fused_8x0": fused0, "rsca_fused_8x1": fused1,
            "rsca_8x0": unpatchify(cells0, h0, w0), "rsca_8x1": unpatchify(cells1, h1, w1),
            "coarse_candidates0_to_1": cand01, "coarse_candidates1_to_0": cand10.transpose(1, 2),
            "coarse_logits0": logits0, "coarse_logits1": logits1.transpose(1, 2),
            "coarse_heatmap0_to_1": heat01, "coarse_heatmap1_to_0": heat10.transpose(1, 2),
        }
        with torch.no_grad():
            indices, scores = self.extract_matches(heat01, heat10, cand01, cand10, (h0, w0), (h1, w1))
        out.update(coarse_indices=indices, scores=scores)
        return out

    def _decision_precision(self, ref: torch.Tensor):
        return full_precision(ref) if self.decisions_full_precision else contextlib.nullcontext()

    def _full(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        """The tensors in (at least) float32 when decisions are kept in full precision."""
        if not self.decisions_full_precision:
            return list(tensors)
        return [t.to(torch.promote_types(t.dtype, torch.float32)) for t in tensors]

    def extract_matches(self, heat01, heat10, cand01, cand10, size0, size1):
        """Mutual nearest neighbours above threshold, away from the border -> (3, M), (M,)."""
        score, a = heat01.max(dim=-1)                          # (n, L8_0)
        best1 = torch.gather(cand01, 2, a[..., None])[..., 0]  # (n, L8_0) image1 token
        b = heat10.argmax(dim=-1)                              # (n, L8_1)
        best0 = torch.gather(cand10, 2, b[..., None])[..., 0]  # (n, L8_1) image0 token
        r = self.border_removal
        if r > 0:
            best1 = best1.masked_fill(border_mask(*size0, r, best1.device), 0)
            best0 = best0.masked_fill(border_mask(*size1, r, best0.device), 0)
        keep = torch.gather(best0, 1, best1) == torch.arange(best1.shape[1], device=best1.device)
        if r > 0:
            keep[:, 0] = False
        keep &= score > self.threshold
        bi, ii = keep.nonzero(as_tuple=True)
        jj = best1[bi, ii]
        return torch.stack([bi, ii, jj]), score[bi, ii]


def border_mask(h: int, w: int, r: int, device) -> torch.Tensor:
    """(h*w,) True for 1/8 tokens within r of the border."""
    mask = torch.zeros(h, w, dtype=torch.bool, device=device)
    mask[:r], mask[-r:], mask[:, :r], mask[:, -r:] = True, True, True, True
    return mask.flatten()


def reverse_probabilities(q_other: torch.Tensor, priors: torch.Tensor,
                          priors_other: torch.Tensor) -> torch.Tensor:
    """Probabilities of the reverse direction for every candidate, in cell layout.

    q_other (n, L16', 4, 4k): the other image's partial softmax (cell, member, candidate
    (rank, member)); priors (n, L16, k) this image's prior cells in the other image;
    priors_other (n, L16', k) the other image's prior cells here. For token (cell c, member m0)
    and candidate (rank r, member m), i.e. member m of cell c' = priors[c, r], the result is
    q_other[c', m, 4 r' + m0] where priors_other[c', r'] == c, or 0 if c is not a prior of c'
    (-> (n, L16, 4, 4k)). Top-k priors are distinct, so at most one r' matches: the value is
    selected, never summed, and equals the official dense L8 x L8 lookup exactly.
    """
    n, l, k = priors.shape
    back = torch.gather(priors_other, 1, priors.reshape(n, l * k, 1).expand(-1, -1, k))
    hit = back.reshape(n, l, k, k) == torch.arange(l, device=priors.device).reshape(1, l, 1, 1)
    found = hit.any(-1)                                            # (n, l, k)
    rank = hit.to(torch.uint8).argmax(-1)                          # (n, l, k) r'
    member = torch.arange(4, device=priors.device)
    m0, m = member.reshape(1, 1, 4, 1, 1), member.reshape(1, 1, 1, 1, 4)
    idx = (priors[:, :, None, :, None] * 4 + m) * (4 * k) + rank[:, :, None, :, None] * 4 + m0
    vals = torch.gather(q_other.reshape(n, -1), 1, idx.reshape(n, -1)).reshape(n, l, 4, k, 4)
    vals = torch.where(found[:, :, None, :, None], vals, vals.new_zeros(()))
    return vals.reshape(n, l, 4, 4 * k)


def inject_ground_truth(priors: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Put the ground-truth priors into the top-k (training; paper: "inject one-to-many
    ground-truth correspondences"). ``gt`` (n, L, r) destinations, -1 = none (or (n, L): one
    each). The result holds every ground-truth destination (r <= k) and fills the remaining
    slots with the best predicted priors not among them, without duplicates."""
    if gt.dim() == priors.dim() - 1:
        gt = gt[..., None]
    k = priors.shape[-1]
    if gt.shape[-1] > k:
        raise ValueError(f"{gt.shape[-1]} ground-truth priors per token do not fit the top-{k}")
    predicted_new = ~(priors[..., :, None] == gt[..., None, :]).any(-1)
    cat = torch.cat([gt, priors], dim=-1)
    valid = torch.cat([gt >= 0, predicted_new], dim=-1)
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[..., :k]
    return torch.gather(cat, -1, order)
