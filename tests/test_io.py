"""casp_hloc.utils.io: the journaled commit of several files (durable writes and the output lock
are exercised end to end in test_match_pairs_integrity.py)."""
import json
import logging
import os
from pathlib import Path

import pytest

from casp_hloc.utils import io


def test_interrupted_final_replace_is_completed(tmp_path):
    out = tmp_path / "final.h5"
    tmp = tmp_path / "final.h5.tmp"
    out.write_bytes(b"old")
    tmp.write_bytes(b"new")
    journal = tmp_path / "commit.json"
    journal.write_text(f'[["{tmp}", "{out}"], ["{tmp_path / "gone.tmp"}", "{tmp_path / "x"}"]]')
    io.finish_commit(journal)
    assert out.read_bytes() == b"new" and not tmp.exists() and not journal.exists()


def test_commit_replaces_every_file_and_leaves_no_journal(tmp_path):
    moves = []
    for name in ("a.h5", "b.h5"):
        final, tmp = tmp_path / name, tmp_path / (name + ".tmp")
        final.write_bytes(b"old")
        tmp.write_bytes(b"new " + name.encode())
        moves.append((tmp, final))
    journal = tmp_path / "raw" / "commit.json"
    journal.parent.mkdir()
    io.commit(journal, moves)
    assert [f.read_bytes() for _, f in moves] == [b"new a.h5", b"new b.h5"]
    assert not journal.exists() and not any(t.exists() for t, _ in moves)


def test_absent_and_malformed_journals(tmp_path, caplog):
    io.finish_commit(tmp_path / "none.json")  # nothing to do
    journal = tmp_path / "j.json"
    journal.write_text('{"not": "a list"}')
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        io.finish_commit(journal)
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)
    assert not journal.exists() and "malformed commit journal" in caplog.text


def test_journal_holds_absolute_paths_and_completes_from_another_cwd(tmp_path, monkeypatch):
    """#24 item 10: a journal written with cwd-relative paths, completed from elsewhere, was
    dropped or renamed another folder's same-named .tmp over its file."""
    run, other = tmp_path / "run", tmp_path / "other"
    run.mkdir(), other.mkdir()
    for folder in (run, other):
        (folder / "f.h5").write_bytes(b"old " + folder.name.encode())
        (folder / "f.h5.tmp").write_bytes(b"new " + folder.name.encode())
    monkeypatch.chdir(run)
    entries = [[str(run / "f.h5.tmp"), str(run / "f.h5")]]  # a journal written here ...
    (run / "commit.json").write_text(json.dumps(entries))
    monkeypatch.chdir(other)  # ... and completed from another folder
    io.finish_commit(run / "commit.json")
    assert (run / "f.h5").read_bytes() == b"new run"
    assert (other / "f.h5").read_bytes() == b"old other" and (other / "f.h5.tmp").exists()
    # commit itself writes absolute paths even when given relative ones
    monkeypatch.chdir(other)
    seen = []
    real = io.finish_commit
    monkeypatch.setattr(io, "finish_commit", lambda j: seen.append(json.loads(open(j).read()))
                        or real(j))
    io.commit(Path("j.json"), [(Path("f.h5.tmp"), Path("f.h5"))])
    assert seen and all(os.path.isabs(x) for e in seen[0] for x in e)
    assert (other / "f.h5").read_bytes() == b"new other"


def test_relative_journal_entries_are_ignored(tmp_path, monkeypatch, caplog):
    (tmp_path / "f.h5").write_bytes(b"old")
    (tmp_path / "f.h5.tmp").write_bytes(b"new")
    (tmp_path / "j.json").write_text('[["f.h5.tmp", "f.h5"]]')
    monkeypatch.chdir(tmp_path)
    logging.getLogger("casp_hloc").addHandler(caplog.handler)
    try:
        io.finish_commit(tmp_path / "j.json")
    finally:
        logging.getLogger("casp_hloc").removeHandler(caplog.handler)
    assert (tmp_path / "f.h5").read_bytes() == b"old" and "absolute paths" in caplog.text


def test_non_regular_inputs_are_refused(tmp_path):
    """#24 item 11: a FIFO as an input hung every reader."""
    fifo = tmp_path / "pairs.txt"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file.*pairs.txt"):
        io.require_paths([(fifo, "pairs file")])
    io.require_paths([(tmp_path, "folder")])  # folders pass
    io.check_regular(tmp_path / "missing")  # missing: the caller's case


def test_a_write_onto_a_folder_is_refused_in_our_words(tmp_path):
    with pytest.raises(IsADirectoryError, match=r"Cannot write .*: it is a folder"):
        io.write_text(tmp_path, "x")
    assert list(tmp_path.iterdir()) == []  # no temporary file left
