"""The shared helpers of the package root: atomic writes (vfmpc.files) and the dict-schema
field check (vfmpc.fields)."""
from __future__ import annotations

import json

import pytest

from vfmpc.fields import check_fields
from vfmpc.files import (TEMP_MARK, atomic_write, list_finished, remove_stale_temporaries, temporary_name,
                         write_json_atomic)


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


def dead_pid() -> int:
    """A process id no process has (above the kernel's pid_max)."""
    return 2**22 + 12345


def test_a_write_removes_what_killed_writes_of_the_same_file_left(tmp_path):
    import os

    target = tmp_path / "out.json"
    dead = tmp_path / f"out.json{TEMP_MARK}{dead_pid()}.json"
    alive = tmp_path / f"out.json{TEMP_MARK}{os.getppid()}.json"  # a live writer's: kept
    other = tmp_path / f"other.json{TEMP_MARK}{dead_pid()}.json"  # another target's: kept
    for p in (dead, alive, other):
        p.write_text("half")
    write_json_atomic(target, {"a": 1})
    assert not dead.exists() and alive.exists() and other.exists()
    assert list_finished(tmp_path, "*.json") == [target]


def test_remove_stale_temporaries_clears_a_folder_a_command_owns(tmp_path):
    import os

    (tmp_path / "keep.csv").write_text("x")
    stale = [tmp_path / f"log.csv{TEMP_MARK}1.csv", tmp_path / f"latest{TEMP_MARK}7"]
    stale[0].write_text("half")
    os.symlink("missing-target", stale[1])  # a link that was never renamed into place
    assert remove_stale_temporaries(tmp_path) == sorted(stale)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.csv"]


def test_check_fields_names_the_first_unknown_then_the_first_missing_field():
    check_fields({"a": 1}, ("a", "b"), ("a",), where="x")
    with pytest.raises(ValueError, match=r"^x\.c: unknown field \(allowed: a, b\)$"):
        check_fields({"a": 1, "d": 2, "c": 3}, ("a", "b"), ("b",), where="x")
    with pytest.raises(ValueError, match=r"^x\.b: missing required field$"):
        check_fields({"a": 1}, ("a", "b"), ("b",), where="x")
    with pytest.raises(ValueError, match=r"^z: unknown scene field"):
        check_fields({"z": 0}, ("a",), what="scene field")
