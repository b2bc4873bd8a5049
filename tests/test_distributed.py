"""torchrun sharding of match_pairs: 2 CPU ranks (gloo) give byte-identical files to 1 process."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_match_pairs import OVERRIDES, small_conf, write_images

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    write_images(root / "images")
    pairs = root / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\na.jpg sub/c.png\nsub/c.png b.jpg\n")
    # one process, one thread like each rank below (CPU float reductions depend on the number
    # of threads, so "identical" compares runs with equal threads per process)
    proc = subprocess.run(
        [sys.executable, "-m", "casp_hloc.match_pairs", "--image_dir", str(root / "images"),
         "--pairs", str(pairs), "--export_dir", str(root / "single"), "--weights", "random",
         *OVERRIDES, "num_workers=0"], capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    conf = small_conf()
    feats = root / "single" / f"feats_{conf['output']}.h5"
    matches = root / "single" / f"{conf['output']}_{pairs.stem}.h5"
    assert feats.exists() and matches.exists()
    return root, pairs, feats, matches


def torchrun(root, pairs, out, *extra):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "casp_hloc.match_pairs", "--image_dir", str(root / "images"), "--pairs", str(pairs),
           "--export_dir", str(out), "--weights", "random", *OVERRIDES, "num_workers=0", *extra]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def descendants(pid):
    out = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        out.append(int(child))
        out += descendants(int(child))
    return out


def rank_of(pid):
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    for item in env:
        if item.startswith(b"RANK="):
            return int(item[5:])
    return None


def test_two_ranks_identical_to_one_process(single):
    root, pairs, feats, matches = single
    out = root / "two"
    proc = torchrun(root, pairs, out, "keep_raw=True")
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log[-3000:]
    assert "images encoded" in log  # the default path: the encoder cache, contiguous shards
    raw = out / (matches.name + ".raw")
    parts = sorted(p.name for p in raw.glob("part-*.bin"))
    assert parts == ["part-00000.bin", "part-00001.bin"]  # each rank wrote its own shard
    assert all((raw / p).stat().st_size > 0 for p in parts)
    assert (out / feats.name).read_bytes() == feats.read_bytes()
    assert (out / matches.name).read_bytes() == matches.read_bytes()


def test_killed_rank_resumes_identically(single, caplog):
    root, pairs, feats, matches = single
    out = root / "killed"
    proc = torchrun(root, pairs, out)
    raw = out / (matches.name + ".raw")
    victim = None
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if any(p.stat().st_size > 0 for p in raw.glob("part-*.bin")):
            victim = next((p for p in descendants(proc.pid) if rank_of(p) == 1), None)
            break
        time.sleep(0.05)
    assert victim is not None, "no rank to kill (the run ended too early?)"
    os.kill(victim, signal.SIGKILL)
    log, _ = proc.communicate(timeout=300)
    assert proc.returncode != 0, log[-2000:]
    assert not (out / feats.name).exists() and not (out / matches.name).exists()
    # rerun (here with 2 ranks again): finished batches are kept, the rest is recomputed
    proc = torchrun(root, pairs, out)
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log[-3000:]
    assert "pairs done before" in log and "(0 pairs done before)" not in log
    assert (out / feats.name).read_bytes() == feats.read_bytes()
    assert (out / matches.name).read_bytes() == matches.read_bytes()


def test_one_process_is_rank_0_of_a_world_of_one(monkeypatch):
    from casp_hloc.utils.distributed import Dist

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    dist = Dist()
    assert (dist.enabled, dist.rank, dist.world, dist.device()) == (False, 0, 1, None)
    assert dist.gather({"x": 1}) == [{"x": 1}]
    dist.barrier()
    dist.close()


def test_own_outputs_refuses_a_second_owner(tmp_path, monkeypatch):
    from casp_hloc.utils import io
    from casp_hloc.utils.distributed import Dist, own_outputs

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    outputs = [tmp_path / "o" / "f.h5", tmp_path / "o" / "m.h5"]
    with own_outputs(outputs, Dist(), "test run"):
        assert all(p.with_name(p.name + ".lock").exists() for p in outputs)
        with pytest.raises(io.OutputsBusyError, match="Another test run"):
            with own_outputs(outputs, Dist(), "test run"):
                pass
    assert not (tmp_path / "o").exists()  # lock files and the folder made for them are gone
