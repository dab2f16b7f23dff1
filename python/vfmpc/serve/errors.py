"""The server's refusals and how their messages show what the client sent.

A client speaks JSON, so a message quotes a value as the JSON the client wrote (``true``,
``null``, ``"3"``) and names its type as JSON does (``null``, ``boolean``, ``number``,
``string``, ``array``, ``object``), never as Python would (``True``, ``NoneType``, ``'3'``).
"""
from __future__ import annotations

import json
from typing import Any, Mapping

__all__ = ["BadInput", "shown", "json_type"]

_SHOWN_CHARS = 80  # a message quotes at most this much of a value (a task dict may be kB)


class BadInput(ValueError):
    """A request the server refuses (HTTP 400); the message is ``"<field>: <why>"``."""


def shown(value: Any) -> str:
    """``value`` as JSON text, cut to a readable length."""
    try:
        text = json.dumps(value, ensure_ascii=False)
    except (TypeError, ValueError):  # not from a JSON document: say what it is
        text = json_type(value)
    return text if len(text) <= _SHOWN_CHARS else text[: _SHOWN_CHARS - 1] + "…"


def json_type(value: Any) -> str:
    """The JSON type name of a decoded JSON value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, Mapping):
        return "object"
    if isinstance(value, (list, tuple)):
        return "array"
    return type(value).__name__
