"""Errors caused by what a user gave: an argument, a file or a folder they named.

The command line prints these as one line, ``vfmpc <command>: error: <message>``, and exits
with status 2; every other exception is a fault of vfmpc and keeps its traceback. The classes
still derive from the built-in exception a library caller expects (``ValueError`` for bad
values, ``FileNotFoundError`` for a missing file), so Python code catches them as before.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

__all__ = ["UserError", "InputError", "InputNotFoundError", "one_line", "user_input"]


class UserError(Exception):
    """The marker the CLI looks for; raise one of the subclasses below."""


class InputError(UserError, ValueError):
    """A value, file or folder the user gave is invalid (the message names which)."""


class InputNotFoundError(UserError, FileNotFoundError):
    """A file or folder the user named does not exist."""


@contextmanager
def user_input() -> Iterator[None]:
    """Inside this block a ``ValueError`` comes from checking the user's arguments (a command
    building its settings from them), so it is re-raised as an ``InputError`` with the same
    message. Keep the block to the checks: a ``ValueError`` from anywhere else is a bug."""
    try:
        yield
    except UserError:
        raise
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def one_line(exc: BaseException) -> str:
    """``exc``'s message as the one line the command line prints (its lines joined; the class
    name when it has no message)."""
    return " ".join(line.strip() for line in str(exc).splitlines() if line.strip()) or type(exc).__name__
