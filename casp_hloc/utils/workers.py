"""DataLoader worker processes: how they start, their threads, and that they end with their parent.

Workers decode and resize images (numpy + OpenCV) while the main process runs the network. They
are forked from one fork server (:func:`worker_context`), run one thread each
(:func:`casp_hloc.utils.cpu.worker_init`) and end when the process that started them dies, also
by SIGKILL (:func:`die_with_parent`). They never run the caller's main module
(:func:`iterate`): a plain script without a main guard works, and
``python -m casp_hloc.<step>`` prints no runpy warnings.
"""
from __future__ import annotations

import ctypes
import functools
import multiprocessing
import multiprocessing.context
import os
import signal
import sys
import threading
import time
import types
from contextlib import contextmanager
from typing import Iterator, Sequence

import torch

from . import cpu


def _identity(x):
    return x


def _worker_init(parent_pid: int, worker_id: int) -> None:
    cpu.worker_init(worker_id)
    die_with_parent(parent_pid)


def die_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """End this (worker) process when ``parent_pid`` (the matching process) dies, also by
    SIGKILL: the kernel's parent-death signal on Linux, and a watchdog thread everywhere. Under
    "forkserver" the direct parent is the fork server (which exits with the matching process);
    the watchdog checks both the direct parent and ``parent_pid``."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    direct = os.getppid()

    def orphaned() -> bool:
        if os.getppid() != direct:        # the direct parent died (we were re-parented)
            return True
        if direct == parent_pid:
            return False
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            pass
        return False

    if direct == 1 or orphaned():  # the parent died before the signal was armed
        os._exit(1)

    def watch():
        while True:
            time.sleep(poll_s)
            if orphaned():
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def worker_context(preload: Sequence[str] = ()) -> multiprocessing.context.BaseContext:
    """Start method of the DataLoader workers: "forkserver" where available (one server process,
    started once and preloaded with the modules ``preload`` (those whose objects the workers
    unpickle), forks every later worker in milliseconds; the server never ran OpenMP / OpenCV
    threads, so forking it is safe), else "spawn" (forking the matching process itself can
    deadlock in OpenCV's / OpenMP's thread pools, and CUDA forbids it)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    return ctx


def loader(dataset, num_workers: int, preload: Sequence[str] = ()) -> torch.utils.data.DataLoader:
    """The items of ``dataset`` in order, one at a time (no collation), computed by
    ``num_workers`` worker processes (0: in this process); ``preload`` see
    :func:`worker_context`."""
    return torch.utils.data.DataLoader(
        dataset, batch_size=None, shuffle=False, num_workers=num_workers, collate_fn=_identity,
        worker_init_fn=functools.partial(_worker_init, os.getpid()) if num_workers else None,
        multiprocessing_context=worker_context(preload) if num_workers else None)


@contextmanager
def main_module_hidden() -> Iterator[None]:
    """While worker processes start: ``__main__`` is a bare module, so that "spawn" and
    "forkserver" children do not re-run the caller's script (or re-import the ``-m`` module).

    The workers unpickle only objects of this package (datasets, init functions), never
    something of ``__main__``, so they need nothing of it; without this a script with top-level
    calls and no main guard would run again in every worker (and start workers itself)."""
    real = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if real is None:
            sys.modules.pop("__main__", None)
        else:
            sys.modules["__main__"] = real


def iterate(dataset, num_workers: int, preload: Sequence[str] = ()) -> Iterator:
    """The items of ``dataset`` in order, computed by ``num_workers`` worker processes (see
    :func:`loader`), started without the caller's main module (:func:`main_module_hidden`)."""
    data = loader(dataset, num_workers, preload)
    with main_module_hidden():
        items = iter(data)  # starts the workers (and the fork server, once per process)
    yield from items
