"""The field check of vfmpc's dict schemas (scenes, objects, task files): one message format
for an unknown key and for a missing one, naming where in the document it is."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

__all__ = ["check_fields"]


def check_fields(data: Mapping[str, Any], allowed: Sequence[str], required: Sequence[str] = (),
                 where: str = "", what: str = "field") -> None:
    """ValueError ``"{where}.{key}: unknown {what} (allowed: ...)"`` for the first unknown key
    (in sorted order), else ``"{where}.{key}: missing required field"`` for the first of
    ``required`` that ``data`` lacks. ``where`` empty: the key alone."""
    prefix = f"{where}." if where else ""
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ValueError(f"{prefix}{unknown[0]}: unknown {what} (allowed: {', '.join(allowed)})")
    for key in required:
        if key not in data:
            raise ValueError(f"{prefix}{key}: missing required field")
