"""Run records: the conf and inputs a step stores beside its outputs, so that a resumed run can
tell its own finished work from work made with another conf (in the spirit of glue-factory's
``save_conf``).

One owner for the rule "refuse another conf unless overwrite" and its message:
:func:`check_record` reads a record and compares it, :func:`refuse_changed` compares a record
read elsewhere (e.g. the provenance of an h5 file), :func:`write_record` stores one atomically
and durably (:mod:`casp_hloc.utils.io`) and :func:`save_record` does both (check, then write).
Records compare as their JSON forms (:func:`jsonable`: sorted keys, ``default=str``); the
error (:class:`RecordMismatch`, a ``ValueError``) names the record file and the differing keys
(dotted, e.g. ``conf.ransac.max_error``)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..conf import to_json
from . import io


class RecordMismatch(ValueError):
    """An output was made with another conf or other inputs than the run asking for it."""


def jsonable(obj: Any) -> Any:
    """``obj`` as read back from its record (tuples -> lists, unknown types -> str)."""
    return json.loads(to_json(obj))


def differing_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted paths of the entries that differ between two JSON values (sorted)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            path = f"{prefix}.{k}" if prefix else str(k)
            if k not in old or k not in new:
                out.append(path)
            else:
                out += differing_keys(old[k], new[k], path)
        return out
    return [] if old == new else [prefix or "(record)"]


def refuse_changed(old: Mapping, new: Mapping, path: Path, subject: Any = None,
                   keys: Iterable[str] | None = None, action: str = "replace it") -> None:
    """Raise :class:`RecordMismatch` when ``old`` and ``new`` differ (on ``keys`` when given):
    "<subject> was made with another conf or inputs (differs in [...]; see <path>); pass
    overwrite=True / --overwrite to <action>"."""
    if keys is not None:
        old = {k: old.get(k) for k in keys}
        new = {k: new.get(k) for k in keys}
    diff = differing_keys(jsonable(dict(old)), jsonable(dict(new)))
    if diff:
        raise RecordMismatch(f"{subject if subject is not None else path} was made with another "
                             f"conf or inputs (differs in {diff}; see {path}); pass "
                             f"overwrite=True / --overwrite to {action}")


def read_record(path: Path) -> dict | None:
    """The record stored at ``path``, or None when there is none."""
    path = Path(path)
    return json.loads(path.read_text()) if path.exists() else None


def check_record(path: Path, new: Mapping, overwrite: bool, subject: Any = None,
                 keys: Iterable[str] | None = None, action: str = "replace it") -> dict | None:
    """The record at ``path`` when it matches ``new`` (on ``keys`` when given): the step may
    resume or skip. None when there is none or with ``overwrite`` (start afresh); raises
    :class:`RecordMismatch` (see :func:`refuse_changed`) when it differs."""
    old = None if overwrite else read_record(path)
    if old is not None:
        refuse_changed(old, new, path, subject, keys, action)
    return old


def write_record(path: Path, record: Mapping, end: str = "") -> Path:
    """Store ``record`` as indented JSON (followed by ``end``), atomically and durably."""
    return io.write_json(path, record, end=end, indent=2, default=str)


def save_record(path: Path, record: Mapping, overwrite: bool, subject: Any = None,
                action: str = "replace it", end: str = "\n") -> Path:
    """:func:`check_record` then :func:`write_record` (the record of a run that may resume)."""
    check_record(path, record, overwrite, subject, action=action)
    return write_record(path, jsonable(record), end=end)
