"""Thread policy of match_pairs: the matching process uses the configured torch threads, the
DataLoader workers (decoding / resizing) one thread each, so they do not oversubscribe."""
from __future__ import annotations

from pathlib import Path

import cv2
import pytest
import torch

from casp_hloc import match_pairs, match_raw
from casp_hloc.utils import cpu, workers
from test_match_pairs import small_conf, write_images


class _ThreadCounts(torch.utils.data.Dataset):
    def __len__(self):
        return 2

    def __getitem__(self, i):
        return torch.get_num_threads(), cv2.getNumThreads()


def test_workers_use_one_thread_each():
    torch.set_num_threads(2)
    got = list(workers.loader(_ThreadCounts(), 1))
    assert got == [(1, 1), (1, 1)]
    assert torch.get_num_threads() == 2  # the main process is untouched by the workers


def test_worker_init_sets_one_thread():
    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        torch.set_num_threads(2)
        cpu.worker_init(0)
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


@pytest.mark.parametrize("threads", [1, 2])
def test_matching_runs_with_the_configured_threads(tmp_path, monkeypatch, threads):
    write_images(tmp_path / "images")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    seen = []

    def spy_on(original):
        def spy(*args, **kwargs):
            seen.append(torch.get_num_threads())
            return original(*args, **kwargs)
        return spy

    # the matching loop with and without the encoder cache
    for name in ("match_batches", "match_batches_cached"):
        monkeypatch.setattr(match_raw, name, spy_on(getattr(match_raw, name)))
    torch.set_num_threads(3 - threads)  # the other count: the run must change it
    match_pairs.main(small_conf(num_threads=threads), pairs, tmp_path / "images",
                     tmp_path / "out", weights="random")
    assert seen == [threads]
    with pytest.raises(ValueError, match="num_threads must be >= 1"):
        cpu.configure_main_threads(0)


def test_has_fast_bf16_reads_the_cpu_flags():
    info = Path("/proc/cpuinfo")
    value = cpu.has_fast_bf16()
    assert isinstance(value, bool)
    if info.is_file():
        flags = next(l for l in info.read_text().splitlines() if l.startswith("flags")).split()
        assert value == ("amx_bf16" in flags or "avx512_bf16" in flags)


class _ParentPid(torch.utils.data.Dataset):
    def __len__(self):
        return 1

    def __getitem__(self, i):
        import os

        return os.getppid()


@pytest.mark.skipif("forkserver" not in __import__("multiprocessing").get_all_start_methods(),
                    reason="no forkserver start method")
def test_loaders_fork_their_workers_from_one_server():
    """Every loader's workers come from the same fork server (started once, preloaded), not from
    a fresh interpreter per loader and never forked from the matching process itself."""
    import os

    assert match_pairs.worker_context().get_start_method() == "forkserver"
    first = list(workers.loader(_ParentPid(), 1))
    second = list(workers.loader(_ParentPid(), 1))
    assert first == second and first[0] != os.getpid()
