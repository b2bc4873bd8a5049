"""Crash-safe store of raw per-pair matches (the resume state of ``match_pairs``).

A store is a directory holding ``meta.json`` (the matcher fingerprint the results belong to) and
append-only ``part-*.bin`` logs, one per writing process (torchrun rank). Each record is one pair::

    b"CSPR" | u32 json length | u64 payload length | json header | payload | u32 crc32

with the header ``{"pair": [name0, name1], "m": M, "scale0": [sx, sy], "scale1": [sx, sy]}`` and
the payload ``keypoints0 (M, 2) f32 | keypoints1 (M, 2) f32 | scores (M,) f32``: original-image
pixels, pixel centres at integers, ``name0`` being CasP's first (lattice) input. A ``kill -9``
can only leave an incomplete record at the end of a log; it is detected (length / crc) and cut off
when the log is reopened, so at most the batch in flight is lost. Records are never modified.
"""
from __future__ import annotations

import fcntl
import json
import logging
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io

logger = logging.getLogger("casp_hloc")

MAGIC = b"CSPR"
_HEAD = struct.Struct("<4sIQ")
_CRC = struct.Struct("<I")
META = "meta.json"


@dataclass(frozen=True)
class RecordRef:
    """Where a pair's record lives."""
    path: Path
    offset: int       # start of the payload
    json_len: int
    num_matches: int
    scale0: tuple
    scale1: tuple


def _scan(path: Path) -> tuple[dict[tuple[str, str], RecordRef], int]:
    """Index of the complete records of one log and the byte length they span."""
    index: dict[tuple[str, str], RecordRef] = {}
    size = path.stat().st_size
    good = 0
    with open(path, "rb") as f:
        while True:
            head = f.read(_HEAD.size)
            if len(head) < _HEAD.size:
                break
            magic, json_len, payload_len = _HEAD.unpack(head)
            end = good + _HEAD.size + json_len + payload_len + _CRC.size
            if magic != MAGIC or end > size:
                break
            blob = f.read(json_len)
            try:
                header = json.loads(blob)
                num = int(header["m"])
            except (ValueError, KeyError):
                break
            if payload_len != 20 * num:
                break
            f.seek(payload_len, os.SEEK_CUR)
            crc = f.read(_CRC.size)
            if end == size:  # the last record is the only one a kill can damage: check it fully
                f.seek(good + _HEAD.size)
                if _CRC.unpack(crc)[0] != zlib.crc32(f.read(json_len + payload_len)):
                    break
                f.seek(end)
            name0, name1 = header["pair"]
            index[(name0, name1)] = RecordRef(path, good + _HEAD.size + json_len, json_len, num,
                                              tuple(header["scale0"]), tuple(header["scale1"]))
            good = end
    return index, good


class RawStore:
    """Raw results of one matcher fingerprint. ``open_writer(rank)`` locks and repairs a log."""

    def __init__(self, directory: Path, fingerprint: str, info: dict | None = None,
                 overwrite: bool = False):
        self.dir = Path(directory)
        self.fingerprint = fingerprint
        meta_path = self.dir / META
        meta = io.read_json(meta_path, "raw store meta")
        if meta is None and self.parts():
            # parts without a readable meta.json cannot be attributed to a conf: recompute them
            logger.warning("Discarding raw matches of unknown conf in %s", self.dir)
            self.clear()
        if meta is not None:
            if meta.get("fingerprint") != fingerprint:
                if not overwrite:
                    raise ValueError(
                        f"Raw matches in {self.dir} were computed with another conf/weights "
                        f"(fingerprint {meta.get('fingerprint')}, now {fingerprint}). Rerun with "
                        f"--overwrite to discard them, or use another --export_dir.")
                logger.warning("Discarding raw matches of another conf in %s", self.dir)
                self.clear()
        self.dir.mkdir(parents=True, exist_ok=True)
        if io.read_json(meta_path, "raw store meta") is None:
            io.write_json(meta_path, {"fingerprint": fingerprint, **(info or {})},
                          sort_keys=True, default=str)
        self._writer = None

    def parts(self) -> list[Path]:
        return sorted(self.dir.glob("part-*.bin"))

    def clear(self) -> None:
        for p in self.parts():
            p.unlink()
        (self.dir / META).unlink(missing_ok=True)

    def index(self) -> dict[tuple[str, str], RecordRef]:
        """pair (name0, name1) in matcher order -> record; later logs win on duplicates (identical
        content: a batch cut by a kill is recomputed whole)."""
        index: dict[tuple[str, str], RecordRef] = {}
        for part in self.parts():
            index.update(_scan(part)[0])
        return index

    # ------------------------------------------------------------------ writing
    def open_writer(self, rank: int = 0) -> "RawStore":
        path = self.dir / f"part-{rank:05d}.bin"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            os.close(fd)
            raise RuntimeError(f"Another process is writing {path}; only one run per output "
                               "at a time") from err
        _, good = _scan(path)
        if good != os.fstat(fd).st_size:
            logger.warning("Cutting an incomplete record (interrupted run) off %s", path)
            os.ftruncate(fd, good)
        os.lseek(fd, good, os.SEEK_SET)
        self._writer, self._writer_path = fd, path
        return self

    def append(self, name0: str, name1: str, keypoints0: np.ndarray, keypoints1: np.ndarray,
               scores: np.ndarray, scale0, scale1) -> None:
        """Append one pair (original pixels, pixel centres at integers; name0 = lattice input)."""
        kp0 = np.ascontiguousarray(keypoints0, np.float32).reshape(-1, 2)
        kp1 = np.ascontiguousarray(keypoints1, np.float32).reshape(-1, 2)
        sc = np.ascontiguousarray(scores, np.float32).reshape(-1)
        if not len(kp0) == len(kp1) == len(sc):
            raise ValueError(f"Inconsistent raw match arrays for pair {(name0, name1)}")
        header = json.dumps({"pair": [name0, name1], "m": len(sc),
                             "scale0": [float(v) for v in scale0],
                             "scale1": [float(v) for v in scale1]}).encode()
        payload = kp0.tobytes() + kp1.tobytes() + sc.tobytes()
        blob = (_HEAD.pack(MAGIC, len(header), len(payload)) + header + payload
                + _CRC.pack(zlib.crc32(header + payload)))
        view = memoryview(blob)
        try:
            while view:  # a nearly full disk may take part of a write
                view = view[os.write(self._writer, view):]
        except OSError as err:
            raise self._write_error(err) from None

    def commit(self) -> None:
        """Make the records appended so far durable (called once per batch)."""
        try:
            os.fsync(self._writer)
        except OSError as err:
            raise self._write_error(err) from None

    def _write_error(self, err: OSError) -> OSError:
        """The failed write named (the records committed before stay; a rerun resumes)."""
        folder = self._writer_path.parent
        return OSError(err.errno, f"Writing the raw matches {self._writer_path} failed: "
                       f"{err.strerror} ({io.human_bytes(io.free_bytes(folder))} free in {folder}); the "
                       "pairs committed before are kept, a rerun resumes")

    def close(self) -> None:
        if self._writer is not None:
            os.close(self._writer)
            self._writer = None


class RawReader:
    """Reads records by reference, keeping one file handle per log; verifies checksums."""

    def __init__(self):
        self._fds: dict[Path, int] = {}

    def read(self, ref: RecordRef):
        fd = self._fds.get(ref.path)
        if fd is None:
            fd = self._fds[ref.path] = os.open(ref.path, os.O_RDONLY)
        n = ref.num_matches
        start = ref.offset - ref.json_len
        blob = os.pread(fd, ref.json_len + 20 * n + _CRC.size, start)
        if zlib.crc32(blob[:-_CRC.size]) != _CRC.unpack(blob[-_CRC.size:])[0]:
            raise OSError(f"Corrupt raw record in {ref.path} at byte {start}: delete that file "
                          "and rerun to recompute its pairs")
        data = np.frombuffer(blob, np.float32, 5 * n, ref.json_len)
        return (data[:2 * n].reshape(n, 2), data[2 * n:4 * n].reshape(n, 2), data[4 * n:])

    def close(self):
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
