"""Durable file publication: every file a rename makes visible is complete and on disk first.

A file is written under a temporary name in the directory of its final path, flushed and
``fsync``-ed, renamed over the final path with ``os.replace`` (atomic on POSIX), and the directory
is ``fsync``-ed so that the rename itself survives a power loss. A reader therefore sees either the
old or the new content, never a mix or an empty file; :func:`read_json` additionally treats an
empty or torn JSON file (left by a writer that did not use this module) as absent.

Several files are published together through a commit journal (:func:`commit`): the list of
(temporary, final) paths is written durably first, then the renames are done; a run killed
between them completes them with :func:`finish_commit` when it starts again.
"""
from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

logger = logging.getLogger("casp_hloc")


def fsync_file(path: str | Path) -> None:
    """Flush the content of ``path`` to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Flush the directory entries of ``path`` (renames, creations, deletions) to disk."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # platforms that cannot open directories (Windows): nothing to do
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems do not support fsync on directories
    finally:
        os.close(fd)


def replace(src: str | Path, dst: str | Path) -> None:
    """``os.replace(src, dst)`` of an already durable ``src``, then make the rename durable."""
    os.replace(src, dst)
    fsync_dir(Path(dst).parent)


def _temp_name(final: Path, tag: str = "") -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=f"{tag}.tmp", dir=final.parent)
    os.close(fd)
    return Path(name)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Atomically and durably replace ``path`` with ``data``."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"Cannot write {path}: it is a folder (give a file path)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        tmp = _temp_name(path)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        replace(tmp, path)
    except OSError as err:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        if err.errno is None or str(path) in str(err):
            raise
        raise OSError(err.errno, f"Writing {path} failed: {err.strerror} "
                      f"({human_bytes(free_bytes(path.parent))} free in {path.parent})") from err
    except BaseException:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Atomically and durably replace ``path`` with ``text`` (UTF-8)."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, end: str = "", **kwargs) -> Path:
    """Atomically and durably replace ``path`` with ``obj`` as JSON followed by ``end``
    (``kwargs`` to json.dumps)."""
    return write_text(path, json.dumps(obj, **kwargs) + end)


def read_json(path: str | Path, what: str = "file") -> Any | None:
    """JSON content of ``path``; None when it does not exist, or (with a warning) when it is empty
    or not valid JSON, e.g. cut short by a kill while it was written non-atomically."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except UnicodeDecodeError:
        text = ""
    try:
        return json.loads(text)
    except ValueError:
        logger.warning("Ignoring the empty or damaged %s %s (%d bytes); treating it as absent",
                       what, path, len(text))
        return None


@contextlib.contextmanager
def temp_path(final: str | Path, tag: str = "") -> Iterator[Path]:
    """A fresh temporary path next to ``final`` (same file system, so it can be renamed onto it);
    removed when the block raises. The caller publishes it with :func:`publish`."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(final, tag)
    tmp.unlink()  # h5py and other writers create the file themselves
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def publish(tmp: str | Path, final: str | Path) -> None:
    """Make a finished temporary file durable and rename it onto ``final``."""
    fsync_file(tmp)
    replace(tmp, final)


@contextlib.contextmanager
def atomic_path(final: str | Path, tag: str = "") -> Iterator[Path]:
    """Write to the yielded temporary path (e.g. with h5py); on success it is fsync-ed and
    replaces ``final``; on an exception it is removed and ``final`` is untouched."""
    with temp_path(final, tag) as tmp:
        yield tmp
        publish(tmp, final)


def commit(journal: str | Path, moves: Sequence[tuple[Path, Path]]) -> None:
    """Replace each final path of ``moves`` by its finished (fsync-ed) temporary file, as one
    step: the journal lists them durably first, so a kill during the renames leaves a journal
    that :func:`finish_commit` completes. The journal holds absolute paths, so that a
    completion from another working directory moves the same files."""
    write_json(journal, [[os.path.abspath(tmp), os.path.abspath(final)] for tmp, final in moves])
    finish_commit(journal)


def finish_commit(journal: str | Path) -> None:
    """Complete an interrupted :func:`commit` (outputs are only ever changed by os.replace of
    fsync-ed temporary files listed, durably, in the journal first); no journal: nothing to do."""
    journal = Path(journal)
    entries = read_json(journal, "commit journal")
    if entries is None:
        if journal.exists():  # empty / torn: the replace never started, the outputs are intact
            journal.unlink()
        return
    valid = isinstance(entries, list) and all(
        isinstance(e, list) and len(e) == 2 and all(isinstance(x, str) and os.path.isabs(x)
                                                    for x in e) for e in entries)
    if not valid:  # relative entries (older journals) could name another folder's files
        logger.warning("Ignoring the malformed commit journal %s (entries must be pairs of "
                       "absolute paths)", journal)
        journal.unlink()
        return
    for tmp, final in entries:
        if Path(tmp).exists():
            replace(tmp, final)
    journal.unlink()
    fsync_dir(journal.parent)


def require_paths(named: Iterable[tuple[str | Path, str]]) -> None:
    """Raise ``FileNotFoundError("The <what> does not exist: <path>")`` for the first missing
    ``(path, what)``, ValueError for one that is neither a folder nor a regular file."""
    for p, what in named:
        if not Path(p).exists():
            raise FileNotFoundError(f"The {what} does not exist: {p}")
        check_regular(p, what)


def is_disk_full(err: BaseException | str) -> bool:
    """Whether ``err`` (an error, any error it was raised from, or a message) is a full disk:
    ENOSPC, or HDF5's text of one ("errno = 28" inside its own message)."""
    while err is not None:
        if isinstance(err, str):
            return "errno = 28" in err or "No space left on device" in err
        if getattr(err, "errno", None) == errno.ENOSPC or is_disk_full(str(err)):
            return True
        err = err.__cause__ or err.__context__
    return False


def check_regular(path: str | Path, what: str = "input") -> None:
    """Refuse an existing ``path`` that is not a regular file (a FIFO, socket or device would
    block a reader forever or feed it endless bytes); a missing path is the caller's case."""
    if not os.path.exists(path):
        return
    mode = os.stat(path).st_mode
    if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
        raise ValueError(f"The {what} is not a regular file (a FIFO, socket or device?): {path}")


def free_bytes(directory: str | Path) -> int:
    """Bytes available to this user in the file system of ``directory`` (or its first existing
    parent)."""
    directory = Path(directory).absolute()
    while not directory.exists() and directory != directory.parent:
        directory = directory.parent
    return shutil.disk_usage(directory).free


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


class OutputsBusyError(RuntimeError):
    """Another process holds the lock of an output set."""


class OutputLock:
    """Exclusive ownership of a set of output files by one process (``fcntl.flock`` on
    ``<output>.lock`` next to each output, taken without waiting, in sorted order).

    The lock files hold the owner's pid (for the refusal message) and are removed on release;
    a process that opened a lock file just before it was removed notices that the path now names
    another file and retries, so removal is safe. Directories created for the lock files and left
    empty are removed on release too. Not inherited by child processes.
    """

    def __init__(self, outputs, what: str = "run"):
        self.outputs = [Path(p) for p in outputs]
        self.what = what
        self.paths = sorted({p.with_name(p.name + ".lock") for p in self.outputs})
        self._held: list[tuple[Path, int]] = []
        self._made_dirs: list[Path] = []

    def _make_dir(self, directory: Path) -> None:
        missing = []
        d = directory.absolute()
        while not d.exists():
            missing.append(d)
            d = d.parent
        directory.mkdir(parents=True, exist_ok=True)
        self._made_dirs += missing  # deepest first

    def acquire(self) -> "OutputLock":
        import fcntl  # POSIX only; imported here so that the module imports everywhere

        try:
            for lock in self.paths:
                self._make_dir(lock.parent)
                while True:
                    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
                    try:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        holder = os.pread(fd, 64, 0).decode(errors="replace").split()
                        os.close(fd)
                        pid = holder[0] if holder else "unknown"
                        raise OutputsBusyError(
                            f"Another {self.what} (pid {pid}) is writing "
                            f"{', '.join(str(p) for p in self.outputs)} (lock {lock}); only one "
                            "run may write an output set at a time: wait for it, or write to "
                            "another --export_dir / output") from None
                    try:
                        same = os.fstat(fd).st_ino == os.stat(lock).st_ino
                    except FileNotFoundError:
                        same = False
                    if same:
                        break
                    os.close(fd)  # removed by its previous owner meanwhile: lock the new one
                self._held.append((lock, fd))  # held from here: release() removes it
                try:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                except OSError as err:
                    raise OSError(err.errno, f"Writing the lock file {lock} failed: "
                                  f"{err.strerror} ({human_bytes(free_bytes(lock.parent))} "
                                  f"free in {lock.parent})") from None
        except BaseException:
            self.release()
            raise
        return self

    def release(self) -> None:
        for lock, fd in reversed(self._held):
            try:
                lock.unlink()
            except FileNotFoundError:
                pass
            os.close(fd)
        self._held = []
        for d in self._made_dirs:
            try:
                d.rmdir()
            except OSError:
                break  # not empty (outputs were written): keep it and its parents
        self._made_dirs = []

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
