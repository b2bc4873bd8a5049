"""Sinusoidal 2-D positional table of CasP, used additively at 1/8 and as RoPE at 1/32.

Built exactly as the official code does (float32, fixed 256 x 256 table, positions start at 1,
channel layout [sin y, cos y, sin x, cos x] per frequency); long sides above ``train_size`` get
frequencies rescaled per input (cached per size here, the official code rebuilds every call).
"""
from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalPositionalEncoding(nn.Module):
    def __init__(self, dim: int = 256, train_size: int = 832, test_size: int | None = None,
                 max_tokens: int = 256):
        super().__init__()
        self.dim = dim
        self.train_size = train_size
        self.test_size = test_size
        omega = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 4).float() / dim)
        ones = torch.ones(max_tokens, max_tokens)
        y = ones.cumsum(0)[..., None]                    # (T, T, 1) rows 1..T
        x = ones.cumsum(1)[..., None]                    # (T, T, 1) cols 1..T
        freqs_y, freqs_x = y * omega, x * omega          # (T, T, dim/4) angles
        if test_size is not None and test_size > train_size:
            freqs_y = freqs_y * (train_size - 1) / (test_size - 1)
            freqs_x = freqs_x * (train_size - 1) / (test_size - 1)
        self.register_buffer("freqs_y", freqs_y, persistent=False)
        self.register_buffer("freqs_x", freqs_x, persistent=False)
        self.register_buffer("encoding", self._table(freqs_y, freqs_x), persistent=False)
        self._cache: dict[tuple, torch.Tensor] = {}

    @staticmethod
    def _table(freqs_y: torch.Tensor, freqs_x: torch.Tensor) -> torch.Tensor:
        """(T, T, F) angle grids -> (T, T, 4F) table [sin y, cos y, sin x, cos x] per frequency."""
        table = torch.stack([freqs_y.sin(), freqs_y.cos(), freqs_x.sin(), freqs_x.cos()], dim=-1)
        return table.flatten(-2)

    def forward(self, height: int, width: int) -> torch.Tensor:
        """Table for an input image of ``height`` x ``width`` pixels -> (T, T, dim) channel-last."""
        size = max(height, width)
        if self.test_size is not None or size <= self.train_size:
            return self.encoding
        key = (size, self.encoding.device, self.encoding.dtype)
        if key not in self._cache:
            fy = (self.freqs_y * (self.train_size - 1)) / (size - 1)
            fx = (self.freqs_x * (self.train_size - 1)) / (size - 1)
            self._cache.clear()  # keep one rescaled table (bounded memory)
            self._cache[key] = self._table(fy, fx).to(self.encoding.dtype)
        return self._cache[key]

    def _apply(self, fn, recurse=True):
        self._cache = {}
        return super()._apply(fn, recurse)


def apply_rope(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Rotary embedding on channel pairs (2p, 2p+1) with sin = table[..., 2p], cos = table[..., 2p+1].

    x: (N, h, w, C); table: (h, w, C).
    """
    sin = table[..., 0::2].repeat_interleave(2, dim=-1)
    cos = table[..., 1::2].repeat_interleave(2, dim=-1)
    rotated = torch.stack([-x[..., 1::2], x[..., 0::2]], dim=-1).flatten(-2)
    return x * cos + rotated * sin
