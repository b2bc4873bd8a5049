"""casp_hloc.utils.workers: DataLoader workers start from one fork server and end with their
parent (end to end, with real kills: test_match_pairs_integrity.py; threads: test_threads.py)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from casp_hloc.utils import workers

REPO = Path(__file__).resolve().parents[1]


def _call_die_with_parent(parent_pid: int) -> subprocess.CompletedProcess:
    code = ("import sys; from casp_hloc.utils.workers import die_with_parent; "
            f"die_with_parent({parent_pid}); print('alive')")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_a_worker_whose_parent_is_gone_exits_at_once():
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    proc = _call_die_with_parent(gone.pid)  # the pid is free (reaped): the parent "died"
    assert proc.returncode == 1 and "alive" not in proc.stdout


def test_a_worker_with_its_parent_alive_runs_on():
    proc = _call_die_with_parent(os.getpid())  # the test process outlives the child
    assert proc.returncode == 0 and proc.stdout.strip() == "alive", proc.stderr[-2000:]


def test_loader_keeps_order_and_items_uncollated():
    items = [{"a": 1}, {"a": 2}, {"a": 3}]
    assert list(workers.loader(items, 0)) == items


@pytest.mark.skipif("forkserver" not in __import__("multiprocessing").get_all_start_methods(),
                    reason="no forkserver start method")
def test_worker_context_is_the_fork_server():
    assert workers.worker_context(["casp_hloc.utils.image"]).get_start_method() == "forkserver"
