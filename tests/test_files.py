"""The shared helpers of the package root: atomic writes (vfmpc.files) and the dict-schema
field check (vfmpc.fields)."""
from __future__ import annotations

import json

import pytest

from vfmpc.fields import check_fields
from vfmpc.files import TEMP_MARK, atomic_write, temporary_name, write_json_atomic


def test_atomic_write_replaces_the_file_only_when_the_block_finishes(tmp_path):
    path = tmp_path / "sub" / "out.json"
    write_json_atomic(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1} and path.read_text().endswith("\n")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as tmp:
            tmp.write_text("half a fi")
            assert path.read_text() != "half a fi"  # not yet visible
            raise RuntimeError("killed")
    assert json.loads(path.read_text()) == {"a": 1}  # the old content stays
    assert [p.name for p in path.parent.iterdir()] == ["out.json"]  # no temporary left


def test_temporary_names_keep_the_suffix_and_carry_the_mark(tmp_path):
    tmp = temporary_name(tmp_path / "movie.gif")
    assert tmp.parent == tmp_path and tmp.suffix == ".gif" and TEMP_MARK in tmp.name
    assert tmp.name.startswith("movie.gif")  # shard scans glob "shard-*.h5.tmp-*"


def test_check_fields_names_the_first_unknown_then_the_first_missing_field():
    check_fields({"a": 1}, ("a", "b"), ("a",), where="x")
    with pytest.raises(ValueError, match=r"^x\.c: unknown field \(allowed: a, b\)$"):
        check_fields({"a": 1, "d": 2, "c": 3}, ("a", "b"), ("b",), where="x")
    with pytest.raises(ValueError, match=r"^x\.b: missing required field$"):
        check_fields({"a": 1}, ("a", "b"), ("b",), where="x")
    with pytest.raises(ValueError, match=r"^z: unknown scene field"):
        check_fields({"z": 0}, ("a",), what="scene field")
