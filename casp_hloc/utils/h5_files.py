"""Opening and closing h5 files: a path or an already open file, a clear error naming the
file, and files whose writes failed (e.g. a full disk) never closed: libhdf5 crashes closing
them (h5py issue 914), and h5py can only print, not raise, the failures it meets meanwhile.
The h5 layout itself is :mod:`casp_hloc.utils.h5`'s."""
from __future__ import annotations

import contextlib
import errno
import sys
import traceback
from pathlib import Path
from typing import Iterator

import h5py

from . import io


@contextlib.contextmanager
def open_h5(path_or_file, mode: str = "r") -> Iterator[h5py.File]:
    """Open ``path_or_file`` (``libver="latest"``) or pass an already open file through."""
    if isinstance(path_or_file, (h5py.File, h5py.Group)):
        yield path_or_file
        return
    path = Path(path_or_file)
    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"h5 file does not exist: {path}")
    io.check_regular(path, "h5 file")
    try:
        handle = h5py.File(str(path), mode, libver="latest")
    except OSError as err:
        raise OSError(f"Cannot open h5 file {path} (mode {mode!r}): {err}") from err
    if mode == "r":
        try:
            yield handle
        finally:
            handle.close()
        return
    with _failed_writes() as failures:
        try:
            yield handle
        except BaseException as err:
            if not (failures or io.is_disk_full(err)):
                handle.close()
                raise
            # a file HDF5 failed to write is never closed (closing it, also by garbage
            # collection, can crash libhdf5): the error keeps it until the process ends
            err.abandoned_h5 = handle
            raise
        if failures:
            full = io.is_disk_full(failures[0])
            error = OSError(errno.ENOSPC if full else errno.EIO, f"Writing {path} failed: "
                            + ("No space left on device" if full else
                               failures[0].split("(")[0].strip()))
            error.abandoned_h5 = handle
            raise error
        handle.close()


@contextlib.contextmanager
def _failed_writes() -> Iterator[list[str]]:
    """Collect (and keep off the console) the errors h5py can only report, not raise: an
    object of a file whose writes failed (e.g. a full disk) cannot be released and h5py prints
    a traceback and "Exception ignored in ObjectID.__dealloc__" for each. Once one occurred,
    HDF5's state for that file is broken (closing it can crash the process), so the caller
    raises instead of closing."""
    found: list[str] = []
    hooks = sys.excepthook, sys.unraisablehook

    def from_h5py(text: str) -> bool:
        return "h5py" in text or "id ref count" in text

    def excepthook(kind, value, tb):
        if from_h5py(f"{kind} {value} {traceback.extract_tb(tb)}"):
            found.append(str(value))
        else:
            hooks[0](kind, value, tb)

    def unraisablehook(unraisable):
        text = f"{unraisable.exc_value} {unraisable.object!r} {unraisable.err_msg}"
        if from_h5py(text):
            found.append(str(unraisable.exc_value))
        else:
            hooks[1](unraisable)

    sys.excepthook, sys.unraisablehook = excepthook, unraisablehook
    try:
        yield found
    finally:
        sys.excepthook, sys.unraisablehook = hooks


def file_name(hfile) -> str:
    """The path of an open h5 file (or the object's text) for messages."""
    return getattr(hfile, "filename", str(hfile))
