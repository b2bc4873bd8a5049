"""Run records: one check of another conf and one message naming the file and the keys."""
from __future__ import annotations

import json

import pytest

from casp_hloc.utils import records


def test_save_check_and_refuse(tmp_path):
    path = tmp_path / "run" / "record.json"
    rec = {"conf": {"ransac": {"max_error": 12.0}, "seed": 0}, "inputs": ("a", "b")}
    records.save_record(path, rec, overwrite=False)
    assert path.read_text().endswith("}\n") and json.loads(path.read_text())["inputs"] == ["a", "b"]
    assert records.check_record(path, rec, overwrite=False) == records.jsonable(rec)
    other = {"conf": {"ransac": {"max_error": 48.0}, "seed": 0, "new": 1}, "inputs": ["a", "b"]}
    with pytest.raises(records.RecordMismatch) as err:
        records.check_record(path, other, overwrite=False, subject=tmp_path / "run")
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'run'} was made with another conf")
    assert "['conf.new', 'conf.ransac.max_error']" in msg and f"see {path}" in msg
    assert "--overwrite" in msg and isinstance(err.value, ValueError)
    # only the keys asked for count; overwrite and a missing record start afresh
    assert records.check_record(path, {**rec, "stats": 1}, False, keys=("conf",)) is not None
    assert records.check_record(path, other, overwrite=True) is None
    assert records.check_record(tmp_path / "none.json", other, overwrite=False) is None
    records.save_record(path, other, overwrite=True)
    assert records.read_record(path)["conf"]["ransac"]["max_error"] == 48.0


def test_differing_keys():
    assert records.differing_keys({"a": 1, "b": {"c": 2}}, {"a": 1, "b": {"c": 3}}) == ["b.c"]
    assert records.differing_keys({"a": [1]}, {"a": [1]}) == []
    assert records.differing_keys(1, 2) == ["(record)"]
