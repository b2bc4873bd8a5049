"""casp_hloc.utils.h5_files: opening h5 files (errors naming the file, non-regular files refused)
and files whose writes failed (collected off the console, never closed; the full-disk sweep on
a real tmpfs is in test_match_pairs_integrity.py)."""
import sys

import h5py
import numpy as np
import pytest

from casp_hloc.utils.h5_files import _failed_writes, open_h5


def test_open_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        with open_h5(tmp_path / "missing.h5"):
            pass
    (tmp_path / "bad.h5").write_bytes(b"not an h5 file")
    with pytest.raises(OSError, match=r"Cannot open h5 file .*bad.h5"):
        with open_h5(tmp_path / "bad.h5"):
            pass
    with open_h5(tmp_path / "ok.h5", "a") as f:  # written and closed
        f.create_dataset("x", data=np.arange(3))
    with open_h5(tmp_path / "ok.h5") as f, open_h5(f) as same:  # an open file passes through
        assert same is f and same["x"][()].tolist() == [0, 1, 2]
    assert not f.id.valid


def test_a_fifo_is_not_opened_as_h5(tmp_path):
    import os

    os.mkfifo(tmp_path / "f.h5")
    with pytest.raises(ValueError, match="not a regular file.*f.h5"):
        with open_h5(tmp_path / "f.h5"):
            pass


def test_failures_h5py_can_only_print_are_collected_not_printed(monkeypatch):
    """h5py reports an object it cannot release through sys.unraisablehook (and a traceback
    through sys.excepthook); those are collected, anything else reaches the hook as before."""
    class Unraisable:
        exc_type, exc_traceback, err_msg = RuntimeError, None, "Exception ignored in"
        exc_value = RuntimeError("Can't decrement id ref count (file write failed ... errno = 28)")
        object = "h5py._objects.ObjectID.__dealloc__"

    class Other(Unraisable):
        exc_value = RuntimeError("something else")
        object = "elsewhere"

    passed = []
    monkeypatch.setattr(sys, "unraisablehook", passed.append)
    with _failed_writes() as found:
        sys.unraisablehook(Unraisable())
        sys.unraisablehook(Other())
    assert len(found) == 1 and "errno = 28" in found[0]
    assert [type(u) for u in passed] == [Other]
    assert sys.unraisablehook == passed.append  # restored


def test_a_file_written_normally_is_closed(tmp_path):
    with open_h5(tmp_path / "f.h5", "a") as f:
        f.attrs["a"] = 1
    assert not f.id.valid and h5py.File(tmp_path / "f.h5", "r").attrs["a"] == 1
