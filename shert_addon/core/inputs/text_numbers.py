"""Numbers that Blender's text importers (OBJ, ASCII PLY, ASCII STL) would silently change:
NaN and infinity become 0, and so does any value beyond float32's range (``1e400``,
``4e38``). Files are read in chunks that end at a newline; the few tokens that might be
such a number are found with bytes and numpy operations, then their line is read exactly.
Pure Python / numpy."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)
NOT_FINITE, OUT_OF_RANGE = "NaN or infinite", "beyond float32's range (3.4e38)"
CHUNK = 1 << 24
_DIGITS = bytes(49 if 48 <= c <= 57 else 48 for c in range(256))  # digits -> "1", the rest -> "0"
_LONG_DIGITS = b"1" * 39  # an integer part this long is >= 1e38
_MAX_CANDIDATES = 100_000  # per chunk; more than this is read line by line below


def bad_token(token: bytes) -> str | None:
    """Why Blender would misread this number as 0: "NaN or infinite", or "beyond float32's
    range (3.4e38)"; None for a good number or a token that is not a number at all."""
    try:
        value = float(token)
    except ValueError:
        return None
    low = token.lower()
    if b"nan" in low or b"inf" in low:
        return NOT_FINITE
    if not np.isfinite(value) or abs(value) > FLOAT32_MAX:
        return OUT_OF_RANGE
    return None


def _large_exponents(arr: np.ndarray) -> np.ndarray:
    """Byte offsets of 'e' characters (``arr`` lower-cased) that start an exponent >= 38."""
    e = np.flatnonzero(arr == ord("e"))
    e = e[(e > 0) & (e + 2 < len(arr))]
    if not len(e):
        return e
    before = arr[e - 1]
    e = e[((before >= 48) & (before <= 57)) | (before == ord("."))]
    window = arr[np.minimum(e[:, None] + np.arange(1, 9), len(arr) - 1)].astype(np.int64)
    negative = window[:, 0] == ord("-")
    signed = (window[:, 0] == ord("+")) | negative
    digits = np.where(signed[:, None], window[:, 1:], window[:, :-1]) - 48
    value = np.zeros(len(e), np.int64)
    running = np.ones(len(e), bool)
    for j in range(digits.shape[1]):
        running &= (digits[:, j] >= 0) & (digits[:, j] <= 9)
        value = np.where(running, np.minimum(value * 10 + digits[:, j], 10_000), value)
    return e[~negative & (value >= 38)]


def _candidates(chunk: bytes) -> list[int]:
    """Offsets in ``chunk`` near which a misread number may be (a superset of them)."""
    low = chunk.lower()
    found: list[int] = []
    for word in (b"nan", b"inf"):
        at = low.find(word)
        while at >= 0 and len(found) < _MAX_CANDIDATES:
            found.append(at)
            at = low.find(word, at + 3)
    digits = chunk.translate(_DIGITS)
    at = digits.find(_LONG_DIGITS)
    while at >= 0 and len(found) < _MAX_CANDIDATES:
        found.append(at)
        at = digits.find(_LONG_DIGITS, at + len(_LONG_DIGITS))
    found.extend(_large_exponents(np.frombuffer(low, np.uint8))[:_MAX_CANDIDATES].tolist())
    return sorted(set(found))


def first_bad_line(path: Path | str, start: int, check_line: Callable[[bytes, int], tuple[str, str] | None]
                   ) -> tuple[int, str, str] | None:
    """The first line (from byte ``start``) that ``check_line(line, index)`` finds a misread
    number on: (0-based line index from ``start``, its answer (what, why)), else None.
    ``check_line`` is only called on lines that may hold such a number."""
    lines_before = 0
    rest = b""
    with open(path, "rb") as fh:
        fh.seek(start)
        while True:
            block = fh.read(CHUNK)
            data = rest + block
            if block:
                cut = data.rfind(b"\n") + 1
                data, rest = (data[:cut], data[cut:]) if cut else (b"", data)
            last_line = -1
            for offset in _candidates(data):
                line_start = data.rfind(b"\n", 0, offset) + 1
                if line_start <= last_line:
                    continue
                last_line = line_start
                end = data.find(b"\n", offset)
                index = lines_before + data.count(b"\n", 0, line_start)
                answer = check_line(data[line_start:end if end >= 0 else len(data)], index)
                if answer is not None:
                    return index, *answer
            lines_before += data.count(b"\n")
            if not block:
                return None


def bad_coordinate(tokens: list[bytes], names: list[str]) -> tuple[str, str] | None:
    """(``names[k]`` = token text, why) of the first misread number among ``tokens``."""
    for name, token in zip(names, tokens):
        why = bad_token(token)
        if why is not None:
            return f"{name} = {token.decode('ascii', 'replace')[:40]}", why
    return None
