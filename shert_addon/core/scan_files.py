"""What Blender's importers would hide in a scan file: NaN / infinite coordinates (the OBJ
and PLY importers turn them into (0, 0, 0), spikes to the origin). Read from the raw file,
in chunks (a 2M-triangle OBJ is never held in memory at once). Pure Python / numpy."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .scan_checks import ScanError

_CHUNK = 1 << 24
_TOKEN = re.compile(rb"[nN][aA][nN]|[iI][nN][fF]")  # after a fast lower-case pre-check
_OBJ_VERTEX = re.compile(rb"^[ \t]*v[ \t][^\n]*?(?:[nN][aA][nN]|[iI][nN][fF])", re.M)
_STL_VERTEX = re.compile(rb"^[ \t]*vertex[ \t][^\n]*?(?:[nN][aA][nN]|[iI][nN][fF])", re.M)
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def check_file_finite(path: Path | str) -> None:
    """ScanError (one line, with the line number where known) when an OBJ, PLY or STL file
    stores NaN or infinite vertex coordinates; other formats are checked after import."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".obj":
        line = _first_text_match(path, _OBJ_VERTEX, 0)
    elif ext == ".ply":
        line = _ply_nonfinite(path)
    elif ext == ".stl":
        line = _stl_nonfinite(path)
    else:
        return
    if line is not None:
        where = f" (line {line})" if line > 0 else ""
        raise ScanError(f"{path.name} has NaN or infinite vertex coordinates{where}: Blender's importer would move "
                        "them to the origin; remove those vertices or re-export the scan")


def _first_text_match(path: Path, pattern: re.Pattern, start: int) -> int | None:
    """1-based line number of the first ``pattern`` match in the file from byte ``start``
    (line numbers counted from there), or None. Chunks end at a newline."""
    lines, rest = 0, b""
    with open(path, "rb") as fh:
        fh.seek(start)
        while True:
            block = fh.read(_CHUNK)
            data = rest + block
            if block:
                cut = data.rfind(b"\n") + 1
                data, rest = (data[:cut], data[cut:]) if cut else (b"", data)
            low = data.lower()
            if b"nan" in low or b"inf" in low:
                m = pattern.search(data)
                if m:
                    return lines + data.count(b"\n", 0, m.start()) + 1
            del low
            lines += data.count(b"\n")
            if not block:
                return None


def _ply_header(fh) -> tuple[str, list[tuple[str, int, list[tuple[str, str]] | None]], int]:
    """(format, elements [(name, count, [(property, numpy type)] or None if it has list
    properties)], header size in bytes)."""
    fmt, elements, size = "", [], 0
    for _ in range(10_000):
        raw = fh.readline()
        if not raw:
            break
        size += len(raw)
        words = raw.decode("ascii", "replace").split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) > 2:
            elements.append((words[1], int(words[2]) if words[2].isdigit() else 0, []))
        elif words[0] == "property" and elements and elements[-1][2] is not None:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                elements[-1] = (elements[-1][0], elements[-1][1], None)
            else:
                elements[-1][2].append((words[-1], _PLY_TYPES[words[1]]))
        elif words[0] == "end_header":
            return fmt, elements, size
    return fmt, [], size


def _ply_nonfinite(path: Path) -> int | None:
    with open(path, "rb") as fh:
        fmt, elements, header = _ply_header(fh)
    if fmt == "ascii":
        line = _first_text_match(path, _TOKEN, header)
        if line is None:
            return None
        with open(path, "rb") as fh:
            return line + fh.read(header).count(b"\n")
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    offset = header
    for name, count, props in elements:
        if props is None or order is None:
            return None  # a list property before the vertices: its size is unknown, checked after import
        dtype = np.dtype([(p, order + t) for p, t in props])
        if name == "vertex":
            coords = [p for p, t in props if p in ("x", "y", "z") and t[0] == "f"]
            if not coords or path.stat().st_size < offset + count * dtype.itemsize:
                return None
            data = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(count,))
            bad = any(not np.isfinite(data[c]).all() for c in coords)
            del data
            return 0 if bad else None
        offset += count * dtype.itemsize
    return None


def _stl_nonfinite(path: Path) -> int | None:
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
    if len(head) == 84:
        count = int(np.frombuffer(head[80:84], "<u4")[0])
        if size == 84 + 50 * count:  # binary STL: 50-byte records, 12 float32 (normal, 3 corners)
            rec = np.dtype([("normal", "<f4", 3), ("corners", "<f4", 9), ("attr", "<u2")])
            data = np.memmap(path, dtype=rec, mode="r", offset=84, shape=(count,))
            bad = not np.isfinite(data["corners"]).all()
            del data
            return 0 if bad else None
    return _first_text_match(path, _STL_VERTEX, 0)
