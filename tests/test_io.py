"""casp_hloc.utils.io: the journaled commit of several files (durable writes and the output lock
are exercised end to end in test_match_pairs_integrity.py)."""
import logging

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
