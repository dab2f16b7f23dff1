"""Atomic file writes: every file vfmpc writes (shards, checkpoints, JSON, GIFs, PNGs) is
written under a temporary name beside its target and renamed onto it in one step
(``os.replace``), so a reader, or a run resumed after a kill, never sees half a file.

A kill (SIGKILL, power loss) leaves the temporary file behind. Each write removes the
leftovers of earlier writes of the same target whose process is gone, and commands that own
a folder (``collect``, ``train``) remove every leftover in it when they start."""
from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

__all__ = ["TEMP_MARK", "read_resume_rows", "temporary_name", "atomic_write", "write_text_atomic", "write_json_atomic",
           "list_finished", "remove_stale_temporaries"]

# Marks a write in progress; a folder scan skips such names and may delete stale ones.
TEMP_MARK = ".tmp-"


def temporary_name(path: str | os.PathLike[str]) -> Path:
    """Where a write of ``path`` goes first: beside it (same file system, so the rename is
    atomic), marked with ``TEMP_MARK`` and this process's id, and ending in the same suffix
    (writers such as imageio choose the format by it)."""
    path = Path(path)
    return path.with_name(f"{path.name}{TEMP_MARK}{os.getpid()}{path.suffix}")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _remove_orphans(path: Path) -> None:
    """Temporary files of earlier writes of ``path`` whose writer process is gone."""
    pattern = re.compile(re.escape(path.name + TEMP_MARK) + r"(\d+)" + re.escape(path.suffix) + "$")
    for candidate in path.parent.glob(f"{path.name}{TEMP_MARK}*"):
        match = pattern.match(candidate.name)
        if match and int(match.group(1)) != os.getpid() and not _process_alive(int(match.group(1))):
            candidate.unlink(missing_ok=True)


@contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """``with atomic_write(path) as tmp:`` write the file at ``tmp``; when the block ends it is
    flushed to disk and renamed onto ``path``. If the block raises, ``tmp`` is removed and
    ``path`` keeps what it held before. Creates the parent folder, and removes what killed
    earlier writes of ``path`` left behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphans(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    with atomic_write(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike[str], data: Any, indent: int = 2) -> Path:
    """``data`` as indented JSON with a final newline."""
    return write_text_atomic(path, json.dumps(data, indent=indent) + "\n")


def list_finished(folder: str | os.PathLike[str], pattern: str) -> list[Path]:
    """Files in ``folder`` matching ``pattern``, sorted, without writes in progress."""
    return sorted(p for p in Path(folder).glob(pattern) if TEMP_MARK not in p.name)


def remove_stale_temporaries(folder: str | os.PathLike[str], patterns: tuple[str, ...] = ("*",)) -> list[Path]:
    """Delete every temporary file of a write into ``folder`` (of targets matching
    ``patterns``): for a command that owns the folder, at its start, when no write of its
    own has begun; a live writer of another process would lose its file."""
    folder = Path(folder)
    stale = sorted({p for pattern in patterns for p in folder.glob(f"{pattern}{TEMP_MARK}*")
                    if p.is_file() or p.is_symlink()})
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def read_resume_rows(path: str | os.PathLike[str] | None, key: str) -> list[dict]:
    """The rows of a JSON-lines resume file (one finished job a line, appended as it ends)
    that an earlier run with the same ``key`` wrote; a line cut short by a kill is skipped.
    No file (or no ``path``): no rows."""
    if path is None or not Path(path).exists():
        return []
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by the kill
        if isinstance(row, dict) and row.get("key") == key:
            rows.append(row)
    return rows
