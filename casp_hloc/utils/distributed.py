"""torch.distributed as one small facade: the same calls in a torchrun rank and in one process.

Launched by torchrun (``WORLD_SIZE`` > 1) the facade joins (or reuses) the process group, and its
calls are collectives; otherwise it is rank 0 of a world of one and every call is a no-op.
"""
from __future__ import annotations

import contextlib
import datetime
import os
from pathlib import Path
from typing import Iterator, Sequence

import torch

from . import io


class Dist:
    """torch.distributed when launched by torchrun (WORLD_SIZE > 1), a no-op otherwise."""

    def __init__(self):
        world = int(os.environ.get("WORLD_SIZE", "1"))
        self.enabled = world > 1
        self.owns_group = False
        if self.enabled and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            if backend == "nccl":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
            torch.distributed.init_process_group(backend, timeout=datetime.timedelta(hours=12))
            self.owns_group = True
        self.rank = torch.distributed.get_rank() if self.enabled else 0
        self.world = torch.distributed.get_world_size() if self.enabled else 1

    def device(self) -> str | None:
        """This rank's GPU under torchrun with CUDA; None (the caller's default) otherwise."""
        if self.enabled and torch.cuda.is_available():
            return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        return None

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def gather(self, obj) -> list:
        """``obj`` of every rank, in rank order (``[obj]`` in one process)."""
        if not self.enabled:
            return [obj]
        out = [None] * self.world
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group:
            torch.distributed.destroy_process_group()


@contextlib.contextmanager
def own_outputs(outputs: Sequence[Path], dist: Dist, what: str = "run") -> Iterator[None]:
    """Rank 0 holds the lock (:class:`casp_hloc.utils.io.OutputLock`) of an output set for the
    whole block; every rank learns whether it got it (a refusal ends all ranks with the same
    message)."""
    lock = io.OutputLock(outputs, what)
    error = None
    if dist.rank == 0:
        try:
            lock.acquire()
        except (io.OutputsBusyError, OSError) as err:
            error = str(err)
    errors = [e for e in dist.gather(error) if e]
    if errors:
        lock.release()
        raise io.OutputsBusyError(errors[0])
    try:
        yield
    finally:
        lock.release()
