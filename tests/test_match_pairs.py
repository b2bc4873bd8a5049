"""End-to-end tests of casp_hloc.match_pairs with random CasP weights on tiny synthetic images."""
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from casp_hloc.utils.image import network_size
from casp_hloc import match_pairs
from casp_hloc.conf import merge
from casp_hloc.utils import h5
from casp_hloc.utils.raw_matches import RawStore
from hloc_reader import get_keypoints, get_matches, inloc_style_matches, list_h5_names

REPO = Path(__file__).resolve().parents[1]
NAMES = ["a.jpg", "b.jpg", "sub/c.png"]
OVERRIDES = ["model.threshold=0.0", "model.resize_max=160", "batch_size=1"]


def small_conf(**extra):
    # num_workers=0 unless asked: spawning DataLoader workers costs seconds per run; the module
    # fixture runs with a worker so that path is covered too.
    return merge(match_pairs.confs["casp_sfm"],
                 {"model": {"threshold": 0.0, "resize_max": 160}, "batch_size": 1,
                  "num_workers": 0, **extra})


def write_images(root: Path):
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((520, 520)) * 255).astype(np.uint8), (0, 0), 2)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    (root / "sub").mkdir(parents=True, exist_ok=True)
    for name, (w, h), off in zip(NAMES, [(160, 128), (160, 128), (313, 471)], [0, 6, 11]):
        assert cv2.imwrite(str(root / name), base[off:off + h, off:off + w])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("mp")
    write_images(root / "images")
    pairs = root / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\na.jpg sub/c.png\nb.jpg sub/c.png\nb.jpg a.jpg\n")  # 1 duplicate
    # two torch threads everywhere in this module: raw matches are bit-identical at equal thread counts
    feats, matches = match_pairs.main(small_conf(num_workers=1, num_threads=2), pairs, root / "images",
                                      root / "ref", weights="random")
    return root, pairs, feats, matches


def test_outputs_are_hloc_readable(scene):
    root, pairs, feats, matches = scene
    assert feats == root / "ref" / "feats_matches-casp_sfm.h5"
    assert matches == root / "ref" / "matches-casp_sfm_pairs.h5"
    assert sorted(list_h5_names(feats)) == sorted(NAMES)
    assert not (root / "ref" / (matches.name + ".raw")).exists()  # raw results cleaned up
    with h5py.File(feats, "r") as f:
        for name in NAMES:
            g = f[name]
            assert g["keypoints"].dtype == np.float32 and g["scores"].dtype == np.float32
            w, h = g["image_size"][()]
            kp = g["keypoints"][()]
            assert len(kp) > 0
            assert np.all(kp >= -0.5) and np.all(kp[:, 0] < w - 0.5) and np.all(kp[:, 1] < h - 0.5)
        assert tuple(f["sub/c.png/image_size"][()]) == (313, 471)
    total = 0
    with h5py.File(matches, "r") as f:
        for a, b in [("a.jpg", "b.jpg"), ("a.jpg", "sub/c.png"), ("b.jpg", "sub/c.png")]:
            g = f[h5.names_to_pair(a, b)]  # pairs-file order, nested key
            m0 = g["matches0"][()]
            assert m0.dtype == np.int32 and g["matching_scores0"].dtype == np.float32
            assert len(m0) == len(get_keypoints(feats, a))  # full length
            m, s = get_matches(matches, b, a)  # hloc reader, reversed lookup
            assert m.shape[1] == 2 and len(m) == (m0 >= 0).sum() and np.all(s > 0)
            assert m[:, 0].max() < len(get_keypoints(feats, b))
            assert len(np.unique(m[:, 0])) == len(m) == len(np.unique(m[:, 1]))  # one-to-one
            kq, kd = inloc_style_matches(feats, matches, a, b)
            assert len(kq) == len(kd) == len(m)
            total += len(m)
    assert total > 0
    prov = h5.read_provenance(matches)
    prov_f = h5.read_provenance(feats)
    assert prov_f.pop("matches_files") == [matches.name]  # who indexes the features file
    assert sorted(prov.pop("keypoint_sets")) == sorted(h5.list_h5_names(feats))
    assert prov == prov_f and prov["conf"]["model"]["threshold"] == 0.0
    assert prov["weights"].startswith("random")


def test_rerun_skips_and_conf_change_refuses(scene, caplog):
    root, pairs, feats, matches = scene
    before = feats.read_bytes(), matches.read_bytes()
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        match_pairs.main(small_conf(), pairs, root / "images", root / "ref", weights="random")
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)
    assert "Nothing to match" in caplog.text
    assert (feats.read_bytes(), matches.read_bytes()) == before
    other = merge(small_conf(), {"merge": {"cell_size": 2}})
    with pytest.raises(ValueError, match="--overwrite"):
        match_pairs.main(other, pairs, root / "images", root / "ref", weights="random")
    assert (feats.read_bytes(), matches.read_bytes()) == before


def _run_cli(args, **kwargs):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "casp_hloc.match_pairs", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)


def kill_once_written(proc, part: Path, timeout: float = 300.0) -> None:
    """SIGKILL ``proc`` as soon as its first raw record is on disk in ``part``; the run must not
    have ended by itself before that."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if part.exists() and part.stat().st_size > 0:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"


def test_kill9_then_resume_is_identical(scene, tmp_path, caplog):
    root, pairs, feats, matches = scene
    out = tmp_path / "out"
    args = ["--image_dir", str(root / "images"), "--pairs", str(pairs), "--export_dir", str(out),
            "--weights", "random", *OVERRIDES, "num_workers=0",
            "num_threads=2"]  # as the reference run (see the scene fixture)
    proc = _run_cli(args)
    part = out / (matches.name + ".raw") / "part-00000.bin"
    kill_once_written(proc, part)
    assert not (out / feats.name).exists() and not (out / matches.name).exists()
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        f2, m2 = match_pairs.main(small_conf(num_workers=0, num_threads=2), pairs, root / "images", out,
                                  weights="random")
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)
    assert "pairs done before" in caplog.text and "(0 pairs done before)" not in caplog.text
    assert "images encoded" in caplog.text  # resumed with the encoder cache (the default)
    assert f2.read_bytes() == feats.read_bytes()
    assert m2.read_bytes() == matches.read_bytes()


def test_raw_store_cuts_partial_record(tmp_path):
    store = RawStore(tmp_path / "raw", "fp")
    store.open_writer(0)
    kp = np.arange(6, dtype=np.float32).reshape(3, 2)
    store.append("a", "b", kp, kp + 1, np.ones(3), (1, 1), (2, 2))
    store.append("a", "c", kp, kp + 2, np.ones(3), (1, 1), (2, 2))
    store.commit()
    store.close()
    part = tmp_path / "raw" / "part-00000.bin"
    full = part.read_bytes()
    part.write_bytes(full[:-7])  # a kill in the middle of the second record
    assert list(RawStore(tmp_path / "raw", "fp").index()) == [("a", "b")]
    store = RawStore(tmp_path / "raw", "fp").open_writer(0)
    store.append("a", "c", kp, kp + 2, np.ones(3), (1, 1), (2, 2))
    store.close()
    assert part.read_bytes() == full
    with pytest.raises(ValueError, match="another conf"):
        RawStore(tmp_path / "raw", "other")


def test_raw_store_short_writes_and_a_full_disk(tmp_path, monkeypatch):
    """A nearly full disk takes part of a write (the rest must follow, not be lost) or refuses
    it: the error names the raw file (#24 item 14: was a bare "[Errno 28]")."""
    import errno
    import os

    kp = np.arange(6, dtype=np.float32).reshape(3, 2)
    store = RawStore(tmp_path / "a", "fp").open_writer(0)
    store.append("a", "b", kp, kp + 1, np.ones(3), (1, 1), (2, 2))
    store.close()
    real = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: real(fd, bytes(data[:5])))  # 5 at a time
    store = RawStore(tmp_path / "b", "fp").open_writer(0)
    store.append("a", "b", kp, kp + 1, np.ones(3), (1, 1), (2, 2))
    store.close()
    part = "part-00000.bin"
    assert (tmp_path / "b" / part).read_bytes() == (tmp_path / "a" / part).read_bytes()

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", full)
    store = RawStore(tmp_path / "c", "fp").open_writer(0)
    with pytest.raises(OSError, match=r"Writing the raw matches .*part-00000.bin failed: No space"):
        store.append("a", "b", kp, kp + 1, np.ones(3), (1, 1), (2, 2))
    store.close()


def test_missing_unreadable_and_empty_inputs(tmp_path):
    images = tmp_path / "images"
    write_images(images)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg x1.jpg\nb.jpg sub/x2.jpg\na.jpg b.jpg\n")
    with pytest.raises(FileNotFoundError) as err:
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    assert "2 image(s)" in str(err.value) and "x1.jpg" in str(err.value) \
        and "sub/x2.jpg" in str(err.value)
    (images / "bad.jpg").write_bytes(b"not a jpeg at all")
    pairs.write_text("a.jpg bad.jpg\n")
    with pytest.raises(ValueError, match="bad.jpg"):
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    cv2.imwrite(str(images / "tiny.jpg"), np.full((40, 60), 128, np.uint8))
    pairs.write_text("a.jpg tiny.jpg\n")
    with pytest.raises(ValueError, match=r"tiny.jpg \(60x40"):
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    pairs.write_text("\n")
    with pytest.raises(ValueError, match="pairs.txt contains no pairs"):
        match_pairs.main(small_conf(), pairs, images, tmp_path / "o", weights="random")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        match_pairs.main(small_conf(), pairs, tmp_path / "nowhere", tmp_path / "o")
    with pytest.raises(ValueError, match="Unknown configuration key"):
        match_pairs.main({"merge": {"cel_size": 1}}, pairs, images, tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_cli_help():
    proc = _run_cli(["--help"])
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    for flag in ["--image_dir", "--images", "--pairs", "--export_dir", "--conf", "--weights",
                 "--features", "--matches", "--features_ref", "--max_kps", "--overwrite",
                 "--extend_keypoints", "casp_aachen"]:
        assert flag in out


def test_reference_mode_keeps_database_and_raw_queries(scene, tmp_path):
    root, _, feats, _ = scene
    rng = np.random.default_rng(5)
    base = cv2.GaussianBlur((rng.random((200, 200)) * 255).astype(np.uint8), (0, 0), 2)
    query_dir = tmp_path / "images"
    shutil.copytree(root / "images", query_dir)
    cv2.imwrite(str(query_dir / "q.jpg"), cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)[:96,
                                                                                             :160])
    loc_pairs = tmp_path / "loc.txt"
    loc_pairs.write_text("q.jpg a.jpg\nq.jpg sub/c.png\n")
    out_f, out_m = tmp_path / "feats_loc.h5", tmp_path / "loc.h5"
    f, m = match_pairs.main(small_conf(keep_raw=True), loc_pairs, query_dir, features=out_f,
                            matches=out_m, features_ref=feats, weights="random")
    assert (f, m) == (out_f, out_m)
    for db in ["a.jpg", "sub/c.png"]:
        ref = get_keypoints(feats, db)
        assert np.array_equal(get_keypoints(f, db).view(np.uint32), ref.view(np.uint32))
    index = RawStore(m.parent / (m.name + ".raw"), h5.read_provenance(m)["matcher_fingerprint"]
                     ).index()
    assert set(index) == {("a.jpg", "q.jpg"), ("sub/c.png", "q.jpg")}  # database fed first
    from casp_hloc.utils.raw_matches import RawReader
    reader = RawReader()
    raw = {k: reader.read(v) for k, v in index.items()}
    reader.close()
    kq = get_keypoints(f, "q.jpg")
    raw_q = np.concatenate([r[1] for r in raw.values()])
    assert {tuple(p) for p in kq} == {tuple(p) for p in raw_q}  # raw, unmerged
    for db in ["a.jpg", "sub/c.png"]:
        with h5py.File(m, "r") as hf:
            m0 = hf[h5.names_to_pair("q.jpg", db)]["matches0"][()]  # (query, db) order
        assert len(m0) == len(kq)
        kq_m, kd_m = inloc_style_matches(f, m, "q.jpg", db)
        db_raw, q_raw, _ = raw[(db, "q.jpg")]
        # each kept match pairs a raw query point with the fixed db keypoint its raw db point
        # snapped to (within max_error network px)
        pos = {tuple(p): i for i, p in enumerate(q_raw)}
        w, h = h5.read_image_size(feats, db)
        nw, nh = network_size(w, h, 160)
        radius = 1.0 * np.mean([w / nw, h / nh])  # max_error (network px) in original px
        for pq, pd in zip(kq_m, kd_m):
            i = pos[tuple(pq)]
            assert np.linalg.norm(db_raw[i] - pd) <= radius + 1e-4

    # hloc style: the query pairs go into the mapping's own features file; its images keep
    # their keypoints exactly (nothing appended), the query is a new image of the file
    append_f = tmp_path / "feats_append.h5"
    shutil.copyfile(feats, append_f)
    f2, m2 = match_pairs.main(small_conf(), loc_pairs, query_dir, features=append_f,
                              matches=tmp_path / "loc2.h5", weights="random")
    assert sorted(list_h5_names(f2)) == sorted(NAMES + ["q.jpg"])
    for name in NAMES:
        before = get_keypoints(feats, name)
        assert np.array_equal(get_keypoints(f2, name).view(np.uint32), before.view(np.uint32))
    for db in ["a.jpg", "sub/c.png"]:
        m, _ = get_matches(m2, "q.jpg", db)
        assert len(m) > 0 and m[:, 0].max() < len(get_keypoints(f2, "q.jpg"))
        assert m[:, 1].max() < len(get_keypoints(f2, db))


SACRE_COEUR = REPO.parent / "shared" / "datasets" / "sacre_coeur" / "mapping"


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.skipif(not SACRE_COEUR.is_dir(), reason="needs ../shared/datasets/sacre_coeur")
def test_sacre_coeur_exhaustive_is_hloc_readable(tmp_path):
    from casp_hloc import pairs_from_exhaustive
    from casp_hloc.utils.parsers import parse_pairs
    from hloc_reader import check_hloc_files
    from casp_hloc.weights import DEFAULT_WEIGHTS, resolve_weights
    try:
        resolve_weights(DEFAULT_WEIGHTS)
        weights, conf = None, match_pairs.confs["casp_lite640"]
    except Exception:  # shipped weights absent: random weights, keep every match
        weights = "random"
        conf = merge(match_pairs.confs["casp_lite640"], {"model": {"threshold": 0.0}})
    pairs = pairs_from_exhaustive.main(tmp_path / "pairs.txt", image_dir=SACRE_COEUR)
    feats, matches = match_pairs.main(conf, pairs, SACRE_COEUR, tmp_path, weights=weights)
    assert check_hloc_files(feats, matches, parse_pairs(pairs)) > 0


def test_overwrite_replaces_outputs_of_another_conf(scene, tmp_path):
    root = scene[0]
    pairs = tmp_path / "one.txt"
    pairs.write_text("a.jpg b.jpg\n")
    f1, m1 = match_pairs.main(small_conf(num_workers=0, keep_raw=True), pairs, root / "images",
                              tmp_path, weights="random")
    first = h5.read_provenance(m1)["fingerprint"]
    other = merge(small_conf(num_workers=0), {"merge": {"cell_size": 2}, "max_kps": 10})
    with pytest.raises(ValueError, match="--overwrite"):
        match_pairs.main(other, pairs, root / "images", tmp_path, weights="random")
    f2, m2 = match_pairs.main(other, pairs, root / "images", tmp_path, weights="random",
                              overwrite=True)
    assert (f2, m2) == (f1, m1)
    prov = h5.read_provenance(m2)
    assert prov["fingerprint"] != first and prov["max_kps"] == 10
    prov_f = h5.read_provenance(f2)
    assert prov_f.pop("matches_files") == [m2.name]  # the matches files indexing f2
    assert prov.pop("keypoint_sets")["a.jpg"][0] == len(get_keypoints(f2, "a.jpg"))
    assert prov == prov_f
    assert all(len(get_keypoints(f2, n)) <= 10 for n in ["a.jpg", "b.jpg"])
    assert 0 < len(get_matches(m2, "a.jpg", "b.jpg")[0]) <= 10


def test_a_script_without_main_guard_runs_once_and_quietly(scene, tmp_path):
    """Workers never re-run the caller's script (hloc's notebooks as plain scripts), and the
    progress bar counts pairs."""
    root = scene[0]
    pairs = tmp_path / "three.txt"
    pairs.write_text("a.jpg b.jpg\na.jpg sub/c.png\nb.jpg sub/c.png\n")
    script = tmp_path / "plain_script.py"
    script.write_text(
        "from casp_hloc import match_pairs\n"
        "from casp_hloc.conf import merge\n"
        "print('TOP LEVEL RAN', flush=True)\n"
        "conf = merge(match_pairs.confs['casp_sfm'], {'model': {'threshold': 0.0, "
        "'resize_max': 160}, 'batch_size': 2, 'num_workers': 2})\n"
        f"match_pairs.main(conf, {str(pairs)!r}, {str(root / 'images')!r}, "
        f"{str(tmp_path / 'out')!r}, weights='random')\n"
        "print('SCRIPT DONE', flush=True)\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                          timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert out.count("TOP LEVEL RAN") == 1 and "SCRIPT DONE" in out
    assert "Error" not in out and "Warning" not in out, out[-3000:]
    assert (tmp_path / "out" / "matches-casp_sfm_three.h5").exists()
    # the CLI: no runpy warnings from the workers; the bar counts pairs (3), not batches (2)
    proc = _run_cli(["--image_dir", str(root / "images"), "--pairs", str(pairs), "--export_dir",
                     str(tmp_path / "cli"), "--weights", "random", "model.threshold=0.0",
                     "model.resize_max=160", "batch_size=2", "num_workers=2"])
    log, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, log[-3000:]
    assert "RuntimeWarning" not in log and "found in sys.modules" not in log, log[-3000:]
    bar = [line for line in log.replace("\r", "\n").splitlines() if line.startswith("match pairs")]
    assert bar and "3/3" in bar[-1] and "pair" in bar[-1], bar


@pytest.mark.parametrize("override, key", [({"batch_size": 0}, "batch_size"),
                                           ({"batch_size": -2}, "batch_size"),
                                           ({"merge": {"cell_size": 0}}, "merge.cell_size"),
                                           ({"model": {"threshold": 2.0}}, "model.threshold"),
                                           ({"model": {"threshold": "abc"}}, "model.threshold"),
                                           ({"merge": {"max_error": "abc"}}, "merge.max_error"),
                                           ({"max_kps": -5}, "max_kps"),
                                           ({"num_workers": -1}, "num_workers")])
def test_conf_values_that_mean_nothing_are_refused(scene, tmp_path, override, key):
    root = scene[0]
    with pytest.raises(ValueError, match=f"^{key}="):
        match_pairs.main(merge(small_conf(), override), root / "pairs.txt", root / "images",
                         tmp_path, weights="random")
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_outputs_where_a_file_or_folder_stands_are_refused(scene, tmp_path):
    """An export folder that is a file, or an output path that is a folder: our words, not
    "[Errno 17] File exists"."""
    root = scene[0]
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match=r"output folder .*file is a file"):
        match_pairs.main(small_conf(), root / "pairs.txt", root / "images", tmp_path / "file",
                         weights="random")
    (tmp_path / "dir.h5").mkdir()
    with pytest.raises(IsADirectoryError, match=r"output .*dir.h5 is a folder"):
        match_pairs.main(small_conf(), root / "pairs.txt", root / "images",
                         features=tmp_path / "dir.h5", matches=tmp_path / "m.h5",
                         weights="random")
