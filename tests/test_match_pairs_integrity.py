"""match_pairs integrity: extending outputs, one writer per output set, pair-key collisions,
durable commits, outputs that must agree, orphaned workers, full disks, damaged inputs, CLI."""
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from casp_hloc import match_pairs, pairs_from_exhaustive
from casp_hloc import merge_keypoints as mk
from casp_hloc.conf import merge
from casp_hloc.utils import cli, h5, io
from casp_hloc.utils.parsers import parse_pairs
from hloc_reader import get_keypoints, get_matches
from test_match_pairs import OVERRIDES, REPO, _run_cli, kill_once_written, small_conf, write_images

P1 = "a.jpg b.jpg\na.jpg sub/c.png\n"
P2 = "b.jpg sub/c.png\n"  # both images already have keypoints after P1


@pytest.fixture(scope="module")
def extended(tmp_path_factory):
    """P1 then P2 (extend_keypoints) into one export dir, and P2 alone into another."""
    root = tmp_path_factory.mktemp("ext")
    write_images(root / "images")
    (root / "p1.txt").write_text(P1)
    (root / "p2.txt").write_text(P2)
    f1, m1 = match_pairs.main(small_conf(), root / "p1.txt", root / "images", root / "run",
                              weights="random")
    saved = root / "after_p1"
    saved.mkdir()
    shutil.copy(f1, saved / f1.name)
    shutil.copy(m1, saved / m1.name)
    f2, m2 = match_pairs.main(small_conf(extend_keypoints=True), root / "p2.txt", root / "images",
                              root / "run", weights="random")
    fa, ma = match_pairs.main(small_conf(), root / "p2.txt", root / "images", root / "alone",
                              weights="random")
    return root, saved / f1.name, saved / m1.name, f2, m1, m2, fa, ma


def test_extension_matches_new_pairs_and_keeps_old_ones(extended):
    root, f1_saved, m1_saved, feats, m1, m2, f_alone, m_alone = extended
    assert f1_saved.name == feats.name
    n_ext = len(get_matches(m2, "b.jpg", "sub/c.png")[0])
    n_alone = len(get_matches(m_alone, "b.jpg", "sub/c.png")[0])
    assert n_alone > 10
    assert abs(n_ext - n_alone) <= 0.1 * n_alone, (n_ext, n_alone)
    # existing keypoints never move, new ones are appended
    for name in ["a.jpg", "b.jpg", "sub/c.png"]:
        old, new = get_keypoints(f1_saved, name), get_keypoints(feats, name)
        assert len(new) >= len(old)
        assert np.array_equal(new[:len(old)].view(np.uint32), old.view(np.uint32))
    # every P1 match is unchanged and still indexes the same keypoint positions
    assert m1.read_bytes() == m1_saved.read_bytes()
    for a, b in [("a.jpg", "b.jpg"), ("a.jpg", "sub/c.png")]:
        m, _ = get_matches(m1, a, b)
        assert len(m) > 0
        np.testing.assert_array_equal(get_keypoints(feats, a)[m[:, 0]],
                                      get_keypoints(f1_saved, a)[m[:, 0]])
        np.testing.assert_array_equal(get_keypoints(feats, b)[m[:, 1]],
                                      get_keypoints(f1_saved, b)[m[:, 1]])
    # the new matches index the grown keypoint sets, full-length matches0
    with h5py.File(m2, "r") as f:
        m0 = f[h5.names_to_pair("b.jpg", "sub/c.png")]["matches0"][()]
    assert len(m0) == len(get_keypoints(feats, "b.jpg"))
    assert m0.max() < len(get_keypoints(feats, "sub/c.png"))


def test_kill9_during_extension_then_resume_is_identical(extended, tmp_path):
    root, f1_saved, m1_saved, feats, _, m2, _, _ = extended
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(f1_saved, out / f1_saved.name)
    shutil.copy(m1_saved, out / m1_saved.name)
    (tmp_path / "p2.txt").write_text("b.jpg sub/c.png\na.jpg sub/c.png\nb.jpg a.jpg\n")
    pairs = tmp_path / "p2.txt"  # one new pair, two done by P1 (other file): all matched anew
    args = ["--image_dir", str(root / "images"), "--pairs", str(pairs), "--export_dir", str(out),
            "--weights", "random", "--extend_keypoints", *OVERRIDES, "num_workers=0"]
    proc = _run_cli(args)
    part = out / "matches-casp_sfm_p2.h5.raw" / "part-00000.bin"
    kill_once_written(proc, part)
    assert (out / f1_saved.name).read_bytes() == f1_saved.read_bytes()  # untouched so far
    # resume and an uninterrupted reference run in processes like the killed one (raw matches are
    # bit-identical at equal thread counts)
    proc = _run_cli(args)
    log, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, log[-2000:]
    assert "pairs done before" in log and "(0 pairs done before)" not in log
    ref_dir = tmp_path / "ref"
    ref_dir.mkdir()
    shutil.copy(f1_saved, ref_dir / f1_saved.name)
    shutil.copy(m1_saved, ref_dir / m1_saved.name)
    ref_args = [a if a != str(out) else str(ref_dir) for a in args]
    proc = _run_cli(ref_args)
    log, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, log[-2000:]
    f2, m2k = out / f1_saved.name, out / "matches-casp_sfm_p2.h5"
    f3, m3 = ref_dir / f1_saved.name, ref_dir / "matches-casp_sfm_p2.h5"
    assert f2.read_bytes() == f3.read_bytes() and m2k.read_bytes() == m3.read_bytes()
    old = get_keypoints(f1_saved, "a.jpg")
    assert np.array_equal(get_keypoints(f2, "a.jpg")[:len(old)], old)


def test_second_run_on_the_same_outputs_is_refused(tmp_path):
    write_images(tmp_path / "images")
    (tmp_path / "p1.txt").write_text(P1)
    (tmp_path / "p2.txt").write_text(P2)
    out = tmp_path / "out"
    args = ["--image_dir", str(tmp_path / "images"), "--pairs", str(tmp_path / "p1.txt"),
            "--export_dir", str(out), "--weights", "random", *OVERRIDES, "num_workers=0"]
    proc = _run_cli(args)
    try:
        part = out / "matches-casp_sfm_p1.h5.raw" / "part-00000.bin"
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and not part.exists():
            time.sleep(0.05)
        assert proc.poll() is None, "the first run ended too early"
        # another pairs file -> another matches file, but the same features file
        with pytest.raises(io.OutputsBusyError) as err:
            match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images", out,
                             weights="random")
        msg = str(err.value)
        assert f"pid {proc.pid}" in msg and "feats_matches-casp_sfm.h5" in msg
        assert "\n" not in msg
        assert not (out / "matches-casp_sfm_p2.h5").exists()
    finally:
        proc.kill()
        proc.wait()
    # the lock dies with its holder: the next run goes ahead
    f, m = match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images", out,
                            weights="random")
    assert f.exists() and m.exists()
    # released on return; the killed run's lock file is left but not held by anyone
    assert not (out / "feats_matches-casp_sfm.h5.lock").exists()
    assert [p.name for p in out.glob("*.lock")] == ["matches-casp_sfm_p1.h5.lock"]
    with io.OutputLock([out / "matches-casp_sfm_p1.h5"]):
        pass


def test_pair_key_collisions_are_refused(tmp_path):
    images = tmp_path / "images"
    write_images(images)
    shutil.copy(images / "b.jpg", images / "sub" / "x.jpg")
    shutil.copy(images / "b.jpg", images / "sub-x.jpg")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg sub/x.jpg\na.jpg sub-x.jpg\n")
    with pytest.raises(ValueError) as err:
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    assert "a.jpg sub/x.jpg" in str(err.value) and "a.jpg sub-x.jpg" in str(err.value)
    assert not (tmp_path / "o").exists()
    # against a pair stored earlier under the same key
    path = tmp_path / "m.h5"
    h5.write_matches(path, "a.jpg", "sub/x.jpg", np.array([0, -1], np.int32), np.ones(2))
    assert h5.has_pair(path, "a.jpg", "sub/x.jpg") and h5.has_pair(path, "sub/x.jpg", "a.jpg")
    with pytest.raises(h5.PairKeyCollision, match="sub/x.jpg"):
        h5.has_pair(path, "a.jpg", "sub-x.jpg")


def test_damaged_journal_is_treated_as_absent(tmp_path, caplog):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    out = tmp_path / "o"
    raw = out / "matches-casp_sfm_pairs.h5.raw"
    raw.mkdir(parents=True)
    (raw / "commit.json").write_bytes(b"")  # killed while it was written
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        f, m = match_pairs.main(small_conf(), pairs, images, out, weights="random")
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)
    assert f.exists() and m.exists() and "damaged commit journal" in caplog.text
    journal = tmp_path / "j.json"
    journal.write_text('[["/x/a.tmp", "/x/')  # torn
    io.finish_commit(journal)
    assert not journal.exists()


def test_every_published_file_is_fsynced_first(tmp_path, monkeypatch):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.path.realpath(os.readlink(f"/proc/self/fd/{fd}"))))
        return real_fsync(fd)

    def replace(src, dst, **kw):
        events.append(("replace", os.path.realpath(src), os.path.realpath(dst)))
        return real_replace(src, dst, **kw)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    f, m = match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    renames = [(i, e) for i, e in enumerate(events) if e[0] == "replace"]
    published = {e[2] for _, e in renames}
    assert {str(f.resolve()), str(m.resolve())} <= published
    assert any(e[2].endswith("commit.json") for _, e in renames)  # the journal too
    for i, (_, src, dst) in renames:
        assert ("fsync", src) in events[:i], f"{src} renamed onto {dst} before an fsync"
        assert ("fsync", os.path.dirname(dst)) in events[i + 1:], f"{dst}: directory not synced"


def test_outputs_that_do_not_agree_are_refused(tmp_path):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    f, m = match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    # a complete matches file but no features file
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(m, lone / m.name)
    with pytest.raises(ValueError, match="does not exist") as err:
        match_pairs.main(small_conf(), pairs, images, lone, weights="random")
    assert str(lone / f.name) in str(err.value)
    assert not (lone / f.name).exists()
    # --features new.h5 --matches existing.h5
    with pytest.raises(ValueError, match="new.h5"):
        match_pairs.main(small_conf(), pairs, images, features=tmp_path / "new.h5", matches=m,
                         weights="random")
    assert not (tmp_path / "new.h5").exists()
    # a features file of another run (other pairs) with the matches of this one
    other = tmp_path / "other"
    (tmp_path / "p_other.txt").write_text("a.jpg sub/c.png\nb.jpg a.jpg\n")
    f_other, _ = match_pairs.main(small_conf(), tmp_path / "p_other.txt", images, other,
                                  weights="random")
    with pytest.raises(ValueError, match="another features file"):
        match_pairs.main(small_conf(), pairs, images, features=f_other, matches=m,
                         weights="random")


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_the_main_process(tmp_path, sig):
    write_images(tmp_path / "images")
    (tmp_path / "pairs.txt").write_text(P1 + P2)
    out = tmp_path / "out"
    args = ["--image_dir", str(tmp_path / "images"), "--pairs", str(tmp_path / "pairs.txt"),
            "--export_dir", str(out), "--weights", "random", *OVERRIDES, "num_workers=2"]
    proc = _run_cli(args)
    part = out / "matches-casp_sfm_pairs.h5.raw" / "part-00000.bin"
    deadline = time.time() + 300
    kids: set[int] = set()
    while time.time() < deadline and proc.poll() is None:
        kids = _descendants(proc.pid)
        if part.exists() and len(kids) >= 2:  # matching, with its loader's workers
            break
        time.sleep(0.1)
    assert proc.poll() is None and len(kids) >= 2, "the run ended before it could be killed"
    proc.send_signal(sig)
    proc.wait(timeout=60)
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.2)
    survivors = [k for k in kids if _alive(k)]
    for k in survivors:
        os.kill(k, signal.SIGKILL)
    assert not survivors, f"child processes outlived the main process: {survivors}"


def test_disk_full_is_one_clear_error(tmp_path, monkeypatch):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    out = tmp_path / "o"
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: real(p)._replace(free=1000))
    with pytest.raises(OSError) as err:
        match_pairs.main(small_conf(), pairs, images, out, weights="random")
    msg = str(err.value)
    assert "needs about" in msg and "available" in msg and "feats_matches-casp_sfm.h5" in msg
    assert not list(out.glob("*.h5")) and not list(out.glob("*.tmp"))
    assert (out / "matches-casp_sfm_pairs.h5.raw" / "part-00000.bin").stat().st_size > 0
    monkeypatch.setattr(shutil, "disk_usage", real)
    f, m = match_pairs.main(small_conf(), pairs, images, out, weights="random")
    assert len(get_matches(m, "a.jpg", "b.jpg")[0]) > 0


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs holding finished raw matches of P1 + P2 (keep_raw) and no outputs, and
    ``merge(free_bytes)``: fill the disk to leave that much free and run the match_pairs CLI on
    it with the free-space estimate fooled, so that the writes themselves hit ENOSPC."""
    if os.geteuid() != 0 or not sys.platform.startswith("linux"):
        pytest.skip("mounts a tmpfs (root only)")
    images, pairs, disk = tmp_path / "images", tmp_path / "pairs.txt", tmp_path / "disk"
    write_images(images)
    pairs.write_text(P1 + P2)
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    out = disk / "o"
    code = ("import shutil, sys; real = shutil.disk_usage; "
            "shutil.disk_usage = lambda p: real(p)._replace(free=1 << 40); "
            "from casp_hloc.utils import cli; from casp_hloc import match_pairs; "
            "cli.run(match_pairs._cli_main, sys.argv[1:])")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}

    def merge(free: int) -> subprocess.CompletedProcess:
        for p in out.glob("*.h5"):
            p.unlink()
        (disk / "filler").unlink(missing_ok=True)
        (disk / "filler").write_bytes(bytes(max(0, shutil.disk_usage(disk).free - free)))
        return subprocess.run([sys.executable, "-c", code, "--image_dir", str(images),
                               "--pairs", str(pairs), "--export_dir", str(out), "--weights",
                               "random", *OVERRIDES, "num_workers=0", "keep_raw=True"],
                              capture_output=True, text=True, env=env, timeout=300)

    try:
        match_pairs.main(small_conf(keep_raw=True), pairs, images, out, weights="random")
        need = sum(p.stat().st_size for p in out.glob("*.h5"))
        yield out, need, merge
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_real_enospc_during_the_merge_is_one_clear_error(small_disk):
    out, need, merge = small_disk
    proc = merge(3 * 4096)  # a few KB: less than the outputs need
    assert proc.returncode == 1, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: Writing ") and "No space left" in last, last
    assert "Traceback" not in proc.stderr
    assert not list(out.glob("*.h5")) and not list(out.glob("*.tmp"))


def test_truncated_jpeg_is_refused(tmp_path):
    images = tmp_path / "images"
    write_images(images)
    data = (images / "b.jpg").read_bytes()
    (images / "cut.jpg").write_bytes(data[:len(data) * 2 // 3])
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg cut.jpg\n")
    with pytest.raises(ValueError, match=r"truncated JPEG.*cut\.jpg"):
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")


def test_exhaustive_pairs_refuse_names_with_spaces(tmp_path):
    images = tmp_path / "images"
    write_images(images)
    shutil.copy(images / "a.jpg", images / "my photo.jpg")
    with pytest.raises(ValueError, match="'my photo.jpg'"):
        pairs_from_exhaustive.main(tmp_path / "pairs.txt", image_dir=images)
    assert not (tmp_path / "pairs.txt").exists()


def test_pairs_file_with_bom(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_bytes("\ufeffa.jpg b.jpg\nb.jpg c.jpg\n".encode("utf-8"))
    assert parse_pairs(path) == [("a.jpg", "b.jpg"), ("b.jpg", "c.jpg")]


def test_no_ids_spill_file_is_left_behind(tmp_path, monkeypatch):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    out = tmp_path / "o"

    def close_like_a_kill(self):  # the fd goes, the file stays (as after kill -9)
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    monkeypatch.setattr(mk.IdsStore, "close", close_like_a_kill)
    match_pairs.main(small_conf(keep_raw=True), pairs, images, out, weights="random")
    left = list(out.rglob("casp_ids_*.bin"))
    assert left and all(p.parent.name.endswith(".raw") for p in left)  # inside the run's dir
    monkeypatch.undo()
    for p in out.glob("*.h5"):
        p.unlink()
    match_pairs.main(small_conf(), pairs, images, out, weights="random")
    assert not list(tmp_path.rglob("casp_ids_*.bin"))


def test_cli_error_is_one_line_and_verbose_shows_traceback(tmp_path):
    args = ["--image_dir", str(tmp_path / "nowhere"), "--pairs", str(tmp_path / "p.txt"),
            "--export_dir", str(tmp_path / "o")]
    proc = _run_cli(args)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert out.strip().splitlines() == [f"error: Image directory does not exist: "
                                        f"{tmp_path / 'nowhere'}"]
    proc = _run_cli(args + ["--verbose"])
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" in out and out.strip().endswith("nowhere")


def test_every_cli_uses_the_shared_error_handling():
    mains = [p for p in (REPO / "casp_hloc").rglob("*.py")
             if 'if __name__ == "__main__":' in p.read_text()]
    assert len(mains) >= 15
    for path in mains:
        tail = path.read_text().split('if __name__ == "__main__":', 1)[1]
        assert "run_cli_main(" in tail, f"{path}: __main__ does not go through utils.cli.run"
        assert ".parse_args(" not in path.read_text(), f"{path}: parses without utils.cli"


def test_overrides_anywhere_on_the_command_line(monkeypatch):
    seen = {}
    monkeypatch.setattr(match_pairs, "main", lambda conf, **kw: seen.update(conf=conf, **kw))
    match_pairs.cli(["model.threshold=0.3", "--image_dir", "im", "--features_ref", "a.h5", "b.h5",
                     "batch_size=2", "--pairs", "p.txt", "merge.cell_size=2"])
    assert seen["conf"]["model"]["threshold"] == 0.3 and seen["conf"]["batch_size"] == 2
    assert seen["conf"]["merge"]["cell_size"] == 2
    assert seen["features_ref"] == [Path("a.h5"), Path("b.h5")]
    assert seen["image_dir"] == Path("im") and seen["pairs"] == Path("p.txt")
    args = cli.parse_args(match_pairs.build_parser(), ["--image_dir", "i", "--pairs", "p",
                                                       "x=1", "--verbose"])
    assert args.overrides == ["x=1"] and not hasattr(args, "verbose")


def test_exit_status_of_a_failing_cli(capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        cli.run(pairs_from_exhaustive.cli, ["--image_dir", str(tmp_path / "none"), "--output",
                                            str(tmp_path / "p.txt")])
    assert err.value.code == 1
    assert capsys.readouterr().err.strip() == (
        f"error: Image directory does not exist: {tmp_path / 'none'}")


def test_adding_pairs_keeps_every_existing_keypoint(tmp_path):
    """hloc's meaning (the default): images already in the features file keep their keypoints
    exactly, so the matches made before (and models triangulated from them) stay valid; new
    images get keypoints of their own."""
    write_images(tmp_path / "images")
    (tmp_path / "p1.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "p2.txt").write_text("a.jpg sub/c.png\nb.jpg sub/c.png\na.jpg b.jpg\n")
    f1, m1 = match_pairs.main(small_conf(), tmp_path / "p1.txt", tmp_path / "images",
                              tmp_path / "run", weights="random")
    before = {n: get_keypoints(f1, n) for n in ["a.jpg", "b.jpg"]}
    m1_bytes = m1.read_bytes()
    f2, m2 = match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images",
                              tmp_path / "run", weights="random")
    assert f2 == f1 and m1.read_bytes() == m1_bytes
    for name, kp in before.items():
        assert np.array_equal(get_keypoints(f2, name).view(np.uint32), kp.view(np.uint32))
    assert len(get_keypoints(f2, "sub/c.png")) > 0  # the new image
    for a, b in parse_pairs(tmp_path / "p2.txt"):
        m, _ = get_matches(m2, a, b)
        assert np.all(m[:, 0] < len(get_keypoints(f2, a))) and np.all(m[:, 1] < len(get_keypoints(f2, b)))
    # (a, b) is p1's pair, matched again into this other matches file: its matches snap back
    # onto the keypoints they made (random weights match other lattice nodes in the new pairs,
    # so only some of those snap onto the fixed keypoints)
    old = {tuple(m) for m in get_matches(m1, "a.jpg", "b.jpg")[0]}
    new = {tuple(m) for m in get_matches(m2, "a.jpg", "b.jpg")[0]}
    assert len(old) > 10 and len(old & new) >= 0.8 * len(old)
    assert h5.read_provenance(f2)["matches_files"] == sorted([m1.name, m2.name])


def test_overwrite_of_the_query_step_keeps_the_mapping(tmp_path):
    """demo.ipynb's order: map, then match the queries into the same features file with
    overwrite=True (here with another conf, so that the recomputation is visible)."""
    write_images(tmp_path / "images")
    (tmp_path / "map.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "loc.txt").write_text("sub/c.png a.jpg\nsub/c.png b.jpg\n")
    out = tmp_path / "out"
    feats, m_map = match_pairs.main(small_conf(), tmp_path / "map.txt", tmp_path / "images", out,
                                    weights="random")
    db = {n: get_keypoints(feats, n) for n in ["a.jpg", "b.jpg"]}
    map_bytes = m_map.read_bytes()
    _, m_loc = match_pairs.main(small_conf(), tmp_path / "loc.txt", tmp_path / "images", out,
                                weights="random")
    q_first = get_keypoints(feats, "sub/c.png")
    assert len(q_first) > 5
    capped = merge(small_conf(), {"max_kps": 5})
    f2, m2 = match_pairs.main(capped, tmp_path / "loc.txt", tmp_path / "images", out,
                              weights="random", overwrite=True)
    assert (f2, m2) == (feats, m_loc)
    assert m_map.read_bytes() == map_bytes  # the mapping's pairs, untouched
    for name, kp in db.items():           # and its keypoints
        assert np.array_equal(get_keypoints(f2, name).view(np.uint32), kp.view(np.uint32))
    q = get_keypoints(f2, "sub/c.png")    # the query's keypoints were recomputed (capped)
    assert 0 < len(q) <= 5
    for b in ["a.jpg", "b.jpg"]:  # (random weights: few query matches snap onto the db's)
        m, _ = get_matches(m2, "sub/c.png", b)
        assert np.all(m[:, 0] < len(q)) and np.all(m[:, 1] < len(db[b]))
    # the mapping step again with overwrite: a and b are used by the query pairs, so they stay
    f3, m3 = match_pairs.main(capped, tmp_path / "map.txt", tmp_path / "images", out,
                              weights="random", overwrite=True)
    for name, kp in db.items():
        assert np.array_equal(get_keypoints(f3, name).view(np.uint32), kp.view(np.uint32))
    assert len(get_matches(m3, "a.jpg", "b.jpg")[0]) > 0


def test_the_summary_describes_the_files_as_they_now_are(tmp_path, caplog):
    write_images(tmp_path / "images")
    (tmp_path / "p1.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "p2.txt").write_text("a.jpg sub/c.png\n")
    out = {"features": tmp_path / "f.h5", "matches": tmp_path / "m.h5"}
    match_pairs.main(small_conf(), tmp_path / "p1.txt", tmp_path / "images", weights="random",
                     **out)
    with caplog.at_level(logging.INFO, logger="casp_hloc"):
        match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images",
                         weights="random", **out)
    line = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Wrote")][-1]
    assert "f.h5 (3 images; this run: 2 images" in line, line
    assert "m.h5 (2 pairs; this run: 1 pairs" in line, line


def test_an_image_replaced_by_a_resized_copy_is_refused(tmp_path):
    """#24 item 3: an image replaced under its name (here by a half-size copy) and then
    extended mixed two coordinate frames in one keypoint set and kept the old image_size."""
    import cv2

    write_images(tmp_path / "images")
    (tmp_path / "p1.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "p2.txt").write_text("a.jpg sub/c.png\n")
    f1, m1 = match_pairs.main(small_conf(), tmp_path / "p1.txt", tmp_path / "images",
                              tmp_path / "run", weights="random")
    before = f1.read_bytes(), m1.read_bytes()
    original = (tmp_path / "images" / "a.jpg").read_bytes()
    img = cv2.imread(str(tmp_path / "images" / "a.jpg"))
    cv2.imwrite(str(tmp_path / "images" / "a.jpg"), img[::2, ::2])
    for conf in (small_conf(), small_conf(extend_keypoints=True)):
        with pytest.raises(ValueError, match=r"1 image\(s\) changed since their keypoints were "
                                             r"stored in .*a.jpg: \d+x\d+ now"):
            match_pairs.main(conf, tmp_path / "p2.txt", tmp_path / "images", tmp_path / "run",
                             weights="random")
    assert (f1.read_bytes(), m1.read_bytes()) == before  # nothing written
    with pytest.raises(ValueError, match="recompute the reference features"):  # as a reference
        match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images",
                         tmp_path / "loc", features_ref=f1, weights="random")
    # a replacement of the same size: the image file's SHA-1 recorded with its keypoints
    cv2.imwrite(str(tmp_path / "images" / "a.jpg"), cv2.flip(img, 1))
    assert h5.read_image_digest(f1, "a.jpg") is not None
    with pytest.raises(ValueError, match=r"a.jpg: another file of the same size \(SHA-1"):
        match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images", tmp_path / "run",
                         weights="random")
    (tmp_path / "images" / "a.jpg").write_bytes(original)  # restored: the extension runs
    match_pairs.main(small_conf(), tmp_path / "p2.txt", tmp_path / "images", tmp_path / "run",
                     weights="random")
    assert h5.read_image_digest(f1, "sub/c.png") is not None


@pytest.mark.slow
def test_a_full_disk_at_every_point_of_the_merge_is_one_clear_error(small_disk):
    """#24 item 8: with a few KB free, the merge ended in a segfault (rc 139, libhdf5 crashing
    at shutdown on a file whose write failed), a bare "[Errno 28]", or .tmp / .lock files left.
    Every amount of free space from none to more than the outputs need: exit 1 with one
    ``error:`` line naming a file, or success; nothing of ours left behind."""
    out, need, merge = small_disk
    before = {p.name for p in out.iterdir()} - {p.name for p in out.glob("*.h5")}
    outcomes = set()
    for keep in range(0, need + 48 * 1024, 3 * 1024):
        proc = merge(keep)
        left = {p.name for p in out.iterdir()} - before - {p.name for p in out.glob("*.h5")}
        assert proc.returncode in (0, 1), (keep, proc.returncode, proc.stderr[-1500:])
        assert not left, (keep, left)
        if proc.returncode == 1:
            last = proc.stderr.strip().splitlines()[-1]
            assert last.startswith("error: ") and str(out) in last, (keep, last)
            # no traceback of ours (h5py itself may report objects it cannot release)
            assert "casp_hloc/" not in proc.stderr and "Traceback" not in last, keep
            assert not list(out.glob("*.h5")), keep  # outputs unchanged (none before)
        outcomes.add(proc.returncode)
    assert outcomes == {0, 1}  # the sweep reached both ends
