"""CPU policy: bf16 support and thread counts (torch, OpenCV) for the main process and for
DataLoader workers.

A forward pass uses ``num_threads`` torch threads in the main process; DataLoader workers only
decode and resize images, each with one thread (torch and OpenCV), so that workers and the
forward's thread pool do not oversubscribe the cores.
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path

import torch

logger = logging.getLogger("casp_hloc")

_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=1)
def has_fast_bf16() -> bool:
    """True when this CPU computes bfloat16 matrix products natively (AMX-BF16 or AVX512-BF16),
    i.e. when bf16 autocast is expected to be faster than float32."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        try:
            for line in cpuinfo.read_text().splitlines():
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return any(f in flags for f in _BF16_FLAGS)
        except OSError:
            pass
    try:  # other systems: oneDNN's own check
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def describe() -> str:
    """This CPU for benchmark tables: model name, native bf16 or not, logical cores."""
    import os
    import platform

    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        try:
            for line in cpuinfo.read_text().splitlines():
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
    bf16 = "native bf16 (AMX / AVX512-BF16)" if has_fast_bf16() else "no native bf16"
    return f"{model}, {bf16}, {os.cpu_count()} logical cores"


def configure_main_threads(num_threads: int | None) -> int:
    """Torch intra-op threads of this process (None = keep torch's default, which follows
    OMP_NUM_THREADS); returns the count in use."""
    if num_threads is not None:
        if int(num_threads) < 1:
            raise ValueError(f"num_threads must be >= 1, got {num_threads}")
        torch.set_num_threads(int(num_threads))
    return torch.get_num_threads()


def worker_init(_worker_id: int | None = None) -> None:
    """DataLoader ``worker_init_fn``: one torch thread, OpenCV sequential (no thread pool)."""
    torch.set_num_threads(1)
    try:
        import cv2
    except ImportError:
        return
    cv2.setNumThreads(0)
