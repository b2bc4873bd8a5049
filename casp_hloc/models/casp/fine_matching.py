"""Fine stage: FPN fusion to 1/2 with 5x5 window crops, pixel-level classification on an 8x8
grid, and one-shot 4-corner homography regression that refines image 1 to sub-pixel.

Coordinates: 1/8 token (r, c) is centred on pixel (8c, 8r) with pixel centres at integers; the
5x5 window position u (1/2-res pixel) maps to full-res 8c - 4 + 2u.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_block(cin: int, cmid: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cmid, 3, 1, 1, bias=False), nn.BatchNorm2d(cmid),
                         nn.LeakyReLU(0.01), nn.Conv2d(cmid, cout, 3, 1, 1, bias=False))


class FinePreprocess(nn.Module):
    """Fuse (1/8 RSCA, 1/4, 1/2) maps into a 1/2 map and crop one 5x5 window per match.

    ``sparse = True`` (inference only, set by ``CasP.fast()``): compute the fusion only at the
    positions that the match windows depend on (:class:`SparseFusion`) when they cover at most
    ``sparse_max_fraction`` of the 1/2 map; the windows equal the dense ones up to float
    summation order."""

    def __init__(self, dim_list: list[int], window_size: int = 5, stride: int = 4,
                 padding: int = 2):
        super().__init__()
        c2, c4, c8 = dim_list
        self.window_size, self.stride, self.padding = window_size, stride, padding
        self.projs = nn.ModuleList([nn.Conv2d(c2, c4, 1, bias=False), nn.Conv2d(c4, c8, 1, bias=False),
                                    nn.Conv2d(c8, c8, 1, bias=False)])
        self.fusions = nn.ModuleList([conv_block(c4, c4, c2), conv_block(c8, c8, c4)])
        self.sparse = False
        self.sparse_max_fraction = 0.5

    def fuse(self, x2: torch.Tensor, x4: torch.Tensor, x8: torch.Tensor) -> torch.Tensor:
        def up(t):
            return F.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=True)

        y = self.projs[2](x8)
        y = self._block(self.fusions[1], self.projs[1](x4).add_(up(y)))
        return self._block(self.fusions[0], self.projs[0](x2).add_(up(y)))

    @staticmethod
    def _block(block: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """conv -> BN -> LeakyReLU (in place) -> conv: the modules of :func:`conv_block`."""
        x = block[1](block[0](x))
        return block[3](F.leaky_relu(x, block[2].negative_slope, inplace=True))

    def crop(self, fmap: torch.Tensor, batch: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Windows of the (n,C,H/2,W/2) map around 1/8 tokens -> (M, C, 5, 5). Equal to the
        official unfold(5, stride 4, padding 2) selection, gathered directly; positions outside
        the map are zero (the unfold's padding) without building a padded copy of the map."""
        rows, cols, inside = self.window_positions(tokens, *fmap.shape[2:])
        return zero_outside(fmap[batch[:, None, None], :, rows, cols], inside)

    def window_positions(self, tokens: torch.Tensor, height: int, width: int):
        """The 1/2-map pixels under each token's 5x5 window: rows (M, 5, 1) and columns
        (M, 1, 5) clamped into the (height, width) map, and (M, 5, 5) True where the window
        position lies inside the map."""
        k, p, s = self.window_size, self.padding, self.stride
        w8 = width // s
        off = torch.arange(k, device=tokens.device) - p
        rows = (s * (tokens // w8))[:, None] + off                      # (M, 5) map rows
        cols = (s * (tokens % w8))[:, None] + off
        inside = (((rows >= 0) & (rows < height))[:, :, None]
                  & ((cols >= 0) & (cols < width))[:, None, :])
        return rows.clamp(0, height - 1)[:, :, None], cols.clamp(0, width - 1)[:, None, :], inside

    def forward(self, feats0: list[torch.Tensor], feats1: list[torch.Tensor],
                indices: torch.Tensor, images_per_call: int | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """feats = [x2, x4, x8_rsca] NCHW, indices (3,M) -> windows (M,C2,5,5) for both images.

        The 1/2 maps are fused ``images_per_call`` images at a time (None = a whole side at once)
        and cropped right away, so that only that many full-resolution fused maps exist at once
        (per-image convolutions equal the batched ones)."""
        b, i, j = indices
        return (self._fuse_and_crop(feats0, b, i, images_per_call),
                self._fuse_and_crop(feats1, b, j, images_per_call))

    def _fuse_and_crop(self, feats: list[torch.Tensor], batch: torch.Tensor, tokens: torch.Tensor,
                       images_per_call: int | None) -> torch.Tensor:
        if self.sparse and not self.training:
            sparse = SparseFusion(self, feats, batch, tokens)
            if sparse.fraction <= self.sparse_max_fraction:
                return sparse.windows()
        n = feats[0].shape[0]
        step = n if images_per_call is None else max(1, images_per_call)
        if step >= n:
            return self.crop(self.fuse(*feats), batch, tokens)
        wins = None
        for start in range(0, n, step):
            sel = (batch >= start) & (batch < start + step)
            fmap = self.fuse(*[f[start:start + step] for f in feats])
            part = self.crop(fmap, batch[sel] - start, tokens[sel])
            del fmap
            if wins is None:
                wins = part.new_empty((len(batch),) + part.shape[1:])
            wins[sel] = part
        return wins


class SparseFusion:
    """The fusion of :class:`FinePreprocess` evaluated only where the match windows need it.

    Each 3x3 convolution is computed at the positions its consumer reads (the windows, then one
    pixel of halo per convolution, then the bilinear up-sampling's source pixels one level down),
    as a gather of 3x3 neighbourhoods and one matmul. Values live in compact (K, C) tables with a
    per-level index map (-1 = not computed; out-of-map neighbours read a zero row, which is the
    convolutions' zero padding). Positions outside the map are never computed, so the results
    equal the dense path's up to summation order.
    """

    def __init__(self, pre: FinePreprocess, feats: list[torch.Tensor], batch: torch.Tensor,
                 tokens: torch.Tensor):
        self.pre = pre
        self.x2, self.x4, self.x8 = feats
        self.batch = batch
        n, _, h2, w2 = self.x2.shape
        self.rows, self.cols, self.inside = pre.window_positions(tokens, h2, w2)
        out2 = torch.zeros(n, h2, w2, dtype=torch.bool, device=tokens.device)
        out2[batch[:, None, None], self.rows, self.cols] = True
        self.out2 = out2
        self.mid2 = dilate(out2)
        self.in2 = dilate(self.mid2)
        self.fraction = float(self.in2.float().mean()) if out2.numel() else 1.0

    def windows(self) -> torch.Tensor:
        """(M, C2, 5, 5) windows of the fused 1/2 map (zero outside the map, as crop())."""
        pre = self.pre
        h2, w2 = self.x2.shape[2:]
        h4, w4 = self.x4.shape[2:]
        # positions of the 1/4 output that the 1/2 up-sampling reads
        b2, r2, c2 = self.in2.nonzero(as_tuple=True)
        (y4a, y4b, fy), (x4a, x4b, fx) = upsample_sources(r2, h2, h4), upsample_sources(c2, w2, w4)
        out4 = torch.zeros(self.x4.shape[0], h4, w4, dtype=torch.bool, device=r2.device)
        for yy in (y4a, y4b):
            for xx in (x4a, x4b):
                out4[b2, yy, xx] = True
        mid4 = dilate(out4)
        in4 = dilate(mid4)
        # 1/4 level: z4 = proj1(x4) + up(proj2(x8)) at in4, then the conv block down to out4
        y8 = pre.projs[2](self.x8)
        b4, r4, c4 = in4.nonzero(as_tuple=True)
        z4 = pointwise(pre.projs[1], self.x4[b4, :, r4, c4])
        z4 = z4 + lerp2(lambda y, x: y8[b4, :, y, x], upsample_sources(r4, h4, y8.shape[2]),
                        upsample_sources(c4, w4, y8.shape[3]))
        y4, idx4 = self._block(pre.fusions[1], in4, z4, mid4, out4)
        # 1/2 level: z2 = proj0(x2) + up(y4) at in2, then the conv block down to the windows
        z2 = pointwise(pre.projs[0], self.x2[b2, :, r2, c2])
        y4map = SparseMap(idx4, y4)
        z2 = z2 + y4map.bilinear(b2, (y4a, y4b, fy), (x4a, x4b, fx))
        y2v, idx2 = self._block(pre.fusions[0], self.in2, z2, self.mid2, self.out2)
        pos = idx2[self.batch[:, None, None], self.rows, self.cols]           # (M, 5, 5)
        return zero_outside(y2v[pos], self.inside).contiguous()

    @staticmethod
    def _block(block: nn.Sequential, where_in: torch.Tensor, z: torch.Tensor,
               where_mid: torch.Tensor, where_out: torch.Tensor):
        """conv -> BN -> LeakyReLU -> conv of conv_block on compact values z (at where_in) ->
        (values at where_out, index map of where_out)."""
        src = SparseMap.from_mask(where_in, z)
        mid = src.conv3x3(block[0], where_mid)
        mid = F.leaky_relu(F.batch_norm(mid, block[1].running_mean, block[1].running_var,
                                        block[1].weight, block[1].bias, False, 0.0, block[1].eps),
                           block[2].negative_slope)
        out = SparseMap.from_mask(where_mid, mid).conv3x3(block[3], where_out)
        return out, SparseMap.index_of(where_out)


class SparseMap:
    """Compact values (K, C) of a (N, H, W) map at the positions where ``index >= 0``."""

    def __init__(self, index: torch.Tensor, values: torch.Tensor):
        self.index, self.values = index, values

    @staticmethod
    def index_of(mask: torch.Tensor) -> torch.Tensor:
        index = torch.full(mask.shape, -1, dtype=torch.long, device=mask.device)
        index[mask] = torch.arange(int(mask.sum()), device=mask.device)
        return index

    @classmethod
    def from_mask(cls, mask: torch.Tensor, values: torch.Tensor) -> "SparseMap":
        return cls(cls.index_of(mask), values)

    def conv3x3(self, conv: nn.Conv2d, where: torch.Tensor) -> torch.Tensor:
        """conv (3x3, stride 1, zero padding 1) evaluated at the positions of mask ``where``
        (every in-map neighbour of which must be stored) -> (K_where, C_out)."""
        b, y, x = where.nonzero(as_tuple=True)
        padded = F.pad(self.index, (1, 1, 1, 1), value=-1)              # (N, H+2, W+2)
        d = torch.arange(3, device=y.device)
        nb = padded[b[:, None, None], (y[:, None] + d)[:, :, None], (x[:, None] + d)[:, None, :]]
        table = torch.cat([self.values, self.values.new_zeros(1, self.values.shape[1])])
        nb = torch.where(nb < 0, len(self.values), nb)                  # the zero row
        cols = table[nb.reshape(len(b), 9)].reshape(len(b), -1)        # (K, 9*C) y, x, c order
        weight = conv.weight.permute(0, 2, 3, 1).reshape(conv.out_channels, -1)
        out = cols @ weight.to(cols.dtype).t()
        return out if conv.bias is None else out + conv.bias.to(out.dtype)

    def bilinear(self, b: torch.Tensor, ys, xs) -> torch.Tensor:
        """Bilinear values at (b, source rows/cols from :func:`upsample_sources`) -> (K, C)."""
        return lerp2(lambda y, x: self.values[self.index[b, y, x]], ys, xs)


def dilate(mask: torch.Tensor) -> torch.Tensor:
    """3x3 dilation of a (N, H, W) boolean mask (the reads of a 3x3 convolution)."""
    return F.max_pool2d(mask[:, None].float(), 3, 1, 1)[:, 0] > 0


def upsample_sources(dst: torch.Tensor, out_size: int, in_size: int):
    """Source indices and weight of ``F.interpolate(scale_factor=2, align_corners=True)`` along
    one axis for output positions ``dst`` -> (lower index, upper index, fraction)."""
    scale = (in_size - 1) / (out_size - 1) if out_size > 1 else 0.0
    src = dst.to(torch.float32) * scale
    lo = src.floor().long().clamp(0, in_size - 1)
    hi = (lo + 1).clamp(max=in_size - 1)
    return lo, hi, src - lo.to(torch.float32)


def lerp2(at, ys, xs) -> torch.Tensor:
    """Bilinear interpolation from ``at(rows, cols) -> (K, C)`` values at the source pixels
    given per axis as :func:`upsample_sources` returns them -> (K, C)."""
    (ya, yb, fy), (xa, xb, fx) = ys, xs
    tl, tr, bl, br = at(ya, xa), at(ya, xb), at(yb, xa), at(yb, xb)
    fy, fx = fy[:, None].to(tl.dtype), fx[:, None].to(tl.dtype)
    top = tl * (1 - fx) + tr * fx
    bottom = bl * (1 - fx) + br * fx
    return top * (1 - fy) + bottom * fy


def pointwise(conv: nn.Conv2d, values: torch.Tensor) -> torch.Tensor:
    """A 1x1 convolution applied to compact (K, C) values."""
    out = values @ conv.weight[:, :, 0, 0].to(values.dtype).t()
    return out if conv.bias is None else out + conv.bias.to(out.dtype)


def zero_outside(win: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """(M, 5, 5, C) gathered windows -> (M, C, 5, 5), zero where ``inside`` is False (the
    official unfold's zero padding)."""
    return torch.where(inside[..., None], win, win.new_zeros(())).permute(0, 3, 1, 2)


def full_precision(ref: torch.Tensor):
    """Autocast off on ``ref``'s device: the fine stage's geometry and logits stay in the model's
    float dtype under mixed precision."""
    return torch.autocast(ref.device.type, enabled=False)


def fine_grid(window: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(window^2, 2) offsets (x, y) in {-(w-1)/2 .. (w-1)/2}, row-major (index = w*y + x)."""
    r = torch.arange(window, device=device, dtype=dtype) - (window - 1) / 2
    yy, xx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([xx, yy], dim=-1).reshape(-1, 2)


class FineMatching(nn.Module):
    """Pixel-level classification: dual-softmax between the two windows resampled on an 8x8 grid."""

    def __init__(self, window_size: int = 8):
        super().__init__()
        self.window_size = window_size
        self.register_buffer("grid", fine_grid(window_size), persistent=False)

    def forward(self, w0: torch.Tensor, w1: torch.Tensor) -> dict:
        """w0, w1 (M,C,5,5) -> fine_cls_sim/heatmap (M,64,64), fine_cls_indices (3,M),
        fine_cls_biases0/1 (M,2) offsets in full-res pixels."""
        m, c = w0.shape[:2]
        with full_precision(w0):  # logits reach ~250: bf16 would round them to whole units
            g = self.grid
            w0, w1 = w0.to(g.dtype), w1.to(g.dtype)
            norm = (g / 4).reshape(1, self.window_size, self.window_size, 2).expand(m, -1, -1, -1)
            f0 = F.grid_sample(w0, norm, mode="bilinear", align_corners=True).flatten(2)
            f1 = F.grid_sample(w1, norm, mode="bilinear", align_corners=True).flatten(2)
            sim = f0.transpose(1, 2) @ f1 / c                     # (M, 64, 64)
            heat = sim.softmax(dim=1) * sim.softmax(dim=2)
        n = g.shape[0]
        flat = heat.detach().reshape(m, -1).argmax(dim=-1)
        i, j = flat // n, flat % n
        return {"fine_cls_sim": sim, "fine_cls_heatmap": heat,
                "fine_cls_indices": torch.stack([torch.arange(m, device=w0.device), i, j]),
                "fine_cls_biases0": g[i], "fine_cls_biases1": g[j]}


class HomographyCNN(nn.Module):
    def __init__(self, cin: int = 20, width: int = 128):
        super().__init__()
        self.layer1 = nn.Sequential(nn.Conv2d(cin, width, 3, 1, 1), nn.GroupNorm(width // 8, width),
                                    nn.ReLU(), nn.MaxPool2d(2))
        self.layer10 = nn.Sequential(nn.Conv2d(width, width, 3, 1, 1),
                                     nn.GroupNorm(width // 8, width), nn.ReLU(),
                                     nn.Conv2d(width, 2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer10(self.layer1(x))


class UpdateBlock(nn.Module):
    def __init__(self):
        super().__init__()
        self.cnn = HomographyCNN()


def perspective_from_corners(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """(M,4,2) -> (M,3,3) homographies with h33 = 1 (8x8 DLT solve). A degenerate quadrilateral
    (singular system; the official code raises there and loses the whole pair) gets the
    translation by its mean corner displacement instead."""
    x, y = src[..., 0], src[..., 1]
    u, v = dst[..., 0], dst[..., 1]
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    rows_u = torch.stack([x, y, one, zero, zero, zero, -x * u, -y * u], dim=-1)
    rows_v = torch.stack([zero, zero, zero, x, y, one, -x * v, -y * v], dim=-1)
    a = torch.stack([rows_u, rows_v], dim=2).reshape(-1, 8, 8)
    b = torch.stack([u, v], dim=2).reshape(-1, 8, 1)
    h, info = torch.linalg.solve_ex(a, b)
    bad = (info != 0) | ~torch.isfinite(h).all(dim=(1, 2))
    if bool(bad.any()):  # degenerate corners (3 collinear): the mean corner shift as a translation
        # solve again with those systems replaced by the identity, so that no NaN reaches backward
        eye = torch.eye(8, device=a.device, dtype=a.dtype).expand_as(a)
        h = torch.linalg.solve(torch.where(bad[:, None, None], eye, a), torch.where(bad[:, None, None], 0, b))
        shift = a.new_tensor([1.0, 0, 0, 0, 1, 0, 0, 0]).repeat(len(a), 1)
        shift[:, [2, 5]] = (dst - src).mean(dim=1)                  # h13, h23 = mean corner shift
        h = torch.where(bad[:, None, None], shift[..., None], h)
    h = h[..., 0]
    return torch.cat([h, torch.ones_like(h[:, :1])], dim=-1).reshape(-1, 3, 3)


class FineHomo(nn.Module):
    """Regress a 4-corner homography between the 5x5 windows from a 2-level correlation pyramid
    sampled at the identity flow; warp image 0's pixel-level point into image 1."""

    def __init__(self, window_size: int = 5, radius: int = 1, levels: int = 2):
        super().__init__()
        self.window_size, self.radius, self.levels = window_size, radius, levels
        self.update_block_4 = UpdateBlock()

    def correlation_features(self, w0: torch.Tensor, w1: torch.Tensor) -> torch.Tensor:
        """(M,C,W,W) pair -> (M, levels*(2r+1)^2, W, W) correlation lookups at zero flow."""
        m, c, s, _ = w0.shape
        corr = w0.flatten(2).transpose(1, 2) @ w1.flatten(2)          # (M, W*W, W*W) raw
        corr = corr.reshape(m * s * s, 1, s, s)
        r = self.radius
        d = torch.arange(-r, r + 1, device=w0.device, dtype=w0.dtype)
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        delta = torch.stack([dx, dy], dim=-1).reshape(1, -1, 2)        # (1, K, 2) dy outer
        ys, xs = torch.meshgrid(torch.arange(s, device=w0.device, dtype=w0.dtype),
                                torch.arange(s, device=w0.device, dtype=w0.dtype), indexing="ij")
        centre = torch.stack([xs, ys], dim=-1).reshape(1, s * s, 1, 2).expand(m, -1, -1, -1)
        centre = centre.reshape(m * s * s, 1, 2)
        feats = []
        level = corr
        for lvl in range(self.levels):
            if lvl > 0:
                level = F.avg_pool2d(level, 2, 2)
            size = level.shape[-1]
            pts = centre / 2 ** lvl + delta                            # (M*W*W, K, 2)
            norm = 2 * pts / (size - 1) - 1 if size > 1 else pts * 0
            sampled = F.grid_sample(level, norm[:, None], mode="bilinear", align_corners=True)
            feats.append(sampled.reshape(m, s, s, -1))
        out = torch.cat(feats, dim=-1).permute(0, 3, 1, 2)             # (M, 18, W, W)
        flow = torch.zeros(m, 2, s, s, device=w0.device, dtype=w0.dtype)
        return torch.cat([out, flow], dim=1)

    def forward(self, w0: torch.Tensor, w1: torch.Tensor, bias0: torch.Tensor,
                bias1: torch.Tensor) -> dict:
        """w0, w1 (M,C,5,5); bias0/1 (M,2) pixel-level offsets -> fine_reg_four_point (M,2,2,2),
        fine_reg_biases (M,2) in half-resolution window units, fine_reg_homography (M,3,3)."""
        four = self.update_block_4.cnn(self.correlation_features(w0, w1))  # (M,2,2,2)
        with full_precision(four):
            return self._warp(four.to(bias0.dtype), bias0, bias1)

    def _warp(self, four: torch.Tensor, bias0: torch.Tensor, bias1: torch.Tensor) -> dict:
        e = float(self.window_size - 1)
        corners = torch.tensor([[0.0, 0.0], [e, 0.0], [0.0, e], [e, e]],
                               device=four.device, dtype=four.dtype)
        disp = four.flatten(2).transpose(1, 2)                          # (M, 4, 2) TL TR BL BR
        homography = perspective_from_corners(corners.expand(len(four), -1, -1), corners + disp)
        half = self.window_size // 2
        p0 = half * 2 * (bias0 / 8 + 0.5)                               # window units
        p1 = half * 2 * (bias1 / 8 + 0.5)
        q = homography @ torch.cat([p0, torch.ones_like(p0[:, :1])], dim=-1)[..., None]
        q = q[:, :2, 0] / (q[:, 2:, 0] + 1e-8)
        return {"fine_reg_four_point": four, "fine_reg_biases": (q - p1) / 2,
                "fine_reg_homography": homography}
