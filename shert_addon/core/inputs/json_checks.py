"""Strict reading of the JSON files users give (body parameters, landmarks, cameras): an
unknown key is refused by name (a typo such as ``translaton`` would otherwise be ignored),
a ``version`` newer than this code reads is refused, and JSON's ``true`` / ``false`` are not
numbers. The version check is ``formats``'."""
from __future__ import annotations

import difflib

from .formats import check_version_number


class JSONFormatError(ValueError):
    """A JSON file has a key, a version or a value this code does not read (one line)."""


def check_keys(data: dict, allowed, where: str) -> None:
    """JSONFormatError naming the first key of ``data`` that is not in ``allowed``."""
    allowed = list(allowed)
    for key in data:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            names = ", ".join(allowed) if len(allowed) <= 12 else f"{', '.join(allowed[:8])}, ... ({len(allowed)} in all)"
            raise JSONFormatError(f"{where}: unknown key {key!r}{hint}; the keys are {names}")


def check_version(data: dict, current: int, where: str) -> None:
    """JSONFormatError when ``data["version"]`` is not an integer >= 1, or newer than ``current``
    (the version alone; ``formats.FileFormat.check_json`` checks the format's name too)."""
    if "version" in data:
        check_version_number(data["version"], current, where, JSONFormatError)


def has_bool(value) -> bool:
    """Whether ``value`` is, or (nested in lists) holds, a JSON true / false."""
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and any(has_bool(v) for v in value)
