"""Atomic file writes: every file vfmpc writes (shards, checkpoints, JSON, GIFs, PNGs) is
written under a temporary name beside its target and renamed onto it in one step
(``os.replace``), so a reader, or a run resumed after a kill, never sees half a file."""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

__all__ = ["TEMP_MARK", "temporary_name", "atomic_write", "write_text_atomic", "write_json_atomic"]

# Marks a write in progress; a folder scan skips such names and may delete stale ones.
TEMP_MARK = ".tmp-"


def temporary_name(path: str | os.PathLike[str]) -> Path:
    """Where a write of ``path`` goes first: beside it (same file system, so the rename is
    atomic), marked with ``TEMP_MARK`` and this process's id, and ending in the same suffix
    (writers such as imageio choose the format by it)."""
    path = Path(path)
    return path.with_name(f"{path.name}{TEMP_MARK}{os.getpid()}{path.suffix}")


@contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """``with atomic_write(path) as tmp:`` write the file at ``tmp``; when the block ends it is
    flushed to disk and renamed onto ``path``. If the block raises, ``tmp`` is removed and
    ``path`` keeps what it held before. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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
