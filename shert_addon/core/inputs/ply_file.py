"""A PLY file checked before Blender's importer reads it: the header's element counts
against the file's size (a count of 4e9 aborts Blender, 1.5e9 makes it allocate tens of
GB), and vertex coordinates that it would silently turn into 0 (NaN, infinity, values
beyond float32). Pure Python / numpy; the data is read in chunks or memory-mapped."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .scan_checks import ScanError
from .text_numbers import FLOAT32_MAX, NOT_FINITE, OUT_OF_RANGE, bad_coordinate, first_bad_line

TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
         "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
         "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
MAX_COUNT = 2**31 - 1  # Blender's importer parses counts as a C int
MAX_HEADER_LINES = 10_000
COORDINATES = ("x", "y", "z")


@dataclass
class Element:
    """One ``element`` of the header: name, count, scalar properties [(name, numpy type)] and
    list properties [(name, count type, item type)] in file order (``order``: their names)."""

    name: str
    count: int
    scalars: list[tuple[str, str]] = field(default_factory=list)
    lists: list[tuple[str, str, str]] = field(default_factory=list)
    order: list[str] = field(default_factory=list)

    def min_bytes(self) -> int:
        """Smallest size of one binary record (a face list holds at least 3 indices)."""
        size = sum(np.dtype(t).itemsize for _, t in self.scalars)
        for name, count_type, item_type in self.lists:
            items = 3 if name in ("vertex_indices", "vertex_index") else 0
            size += np.dtype(count_type).itemsize + items * np.dtype(item_type).itemsize
        return size


@dataclass
class Header:
    format: str
    elements: list[Element]
    size: int  # bytes
    lines: int


def read_header(path: Path) -> Header:
    """The header of PLY file ``path``; ScanError (naming the file and line) if it is malformed."""
    fmt, elements, size = None, [], 0
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise ScanError(f"{path.name}: not a PLY file (it does not start with 'ply')")
        size, lines = fh.tell(), 1
        while lines < MAX_HEADER_LINES:
            raw = fh.readline()
            if not raw:
                break
            size, lines = size + len(raw), lines + 1
            words = raw.decode("ascii", "replace").split()
            where = f"{path.name} line {lines}"
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                if fmt is None:
                    raise ScanError(f"{where}: the PLY header has no 'format' line")
                return Header(fmt, elements, size, lines)
            if words[0] == "format":
                if len(words) < 2 or words[1] not in FORMATS:
                    raise ScanError(f"{where}: unknown PLY format {' '.join(words[1:2])!r} "
                                    f"(expected one of {', '.join(FORMATS)})")
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_element(words, where))
            elif words[0] == "property":
                if not elements:
                    raise ScanError(f"{where}: a property before any element")
                _add_property(elements[-1], words, where)
            else:
                raise ScanError(f"{where}: unexpected header line {raw.decode('ascii', 'replace').strip()[:40]!r}")
    raise ScanError(f"{path.name}: the PLY header has no 'end_header' line (truncated, or not a PLY file)")


def _element(words: list[str], where: str) -> Element:
    if len(words) != 3 or not words[2].isdigit():
        raise ScanError(f"{where}: expected 'element NAME COUNT', got {' '.join(words)[:60]!r}")
    count = int(words[2])
    if count > MAX_COUNT:
        raise ScanError(f"{where}: element {words[1]} claims {count:,} entries, more than a PLY importer can "
                        f"read ({MAX_COUNT:,}): the header's count is wrong or the file is corrupt")
    return Element(words[1], count)


def _add_property(element: Element, words: list[str], where: str) -> None:
    if len(words) == 5 and words[1] == "list" and words[2] in TYPES and words[3] in TYPES:
        element.lists.append((words[4], TYPES[words[2]], TYPES[words[3]]))
    elif len(words) == 3 and words[1] in TYPES:
        element.scalars.append((words[2], TYPES[words[1]]))
    else:
        raise ScanError(f"{where}: unknown property {' '.join(words[1:])[:60]!r} in element {element.name}")
    element.order.append(words[-1])


def check_ply_file(path: Path | str) -> None:
    """ScanError naming the file, the element and where, for a PLY file whose header does
    not match its size, that has no vertex coordinates, or whose coordinates Blender would
    misread (NaN, infinity, beyond float32)."""
    path = Path(path)
    header = read_header(path)
    vertex = next((e for e in header.elements if e.name == "vertex"), None)
    if vertex is None or not set(COORDINATES) <= set(vertex.order):
        raise ScanError(f"{path.name}: the PLY header declares no vertex element with x, y, z properties")
    if header.format == "ascii":
        _check_ascii(path, header, vertex)
    else:
        _check_binary(path, header, vertex)


def _truncated(path: Path, what: str, need: str, have: str) -> ScanError:
    return ScanError(f"{path.name}: {what}, {need}, but {have}: the file is truncated or the header's count "
                     "is wrong")


def _check_ascii(path: Path, header: Header, vertex: Element) -> None:
    lines = _data_lines(path, header.size)
    need = sum(e.count for e in header.elements)
    if lines < need:
        counts = " and ".join(f"{e.count:,} {e.name}" for e in header.elements)
        raise _truncated(path, f"the header declares {counts} lines", f"{need:,} in all",
                         f"only {lines:,} follow the header")
    first = sum(e.count for e in header.elements[:header.elements.index(vertex)])
    columns = [vertex.order.index(c) for c in COORDINATES] if not vertex.lists else None

    def check(line: bytes, index: int):
        if not first <= index < first + vertex.count:
            return None
        tokens = line.split()
        picked = [tokens[k] for k in columns if k < len(tokens)] if columns else tokens
        return bad_coordinate(picked, list(COORDINATES) if columns else [f"value {k}" for k in range(len(tokens))])

    hit = first_bad_line(path, header.size, check)
    if hit is not None:
        index, what, why = hit
        raise ScanError(f"{path.name} line {header.lines + index + 1}: vertex {index - first}: {what}: {why}, which "
                        "Blender's importer would read as 0; fix or remove that vertex")


def _data_lines(path: Path, start: int) -> int:
    """Lines after byte ``start`` (a last line without a newline counts)."""
    count, last = 0, b"\n"
    with open(path, "rb") as fh:
        fh.seek(start)
        while block := fh.read(1 << 24):
            count += block.count(b"\n")
            last = block[-1:]
    return count + (last != b"\n")


def _check_binary(path: Path, header: Header, vertex: Element) -> None:
    order = FORMATS[header.format]
    size = path.stat().st_size
    offset, vertex_offset = header.size, None
    for element in header.elements:
        need = element.count * element.min_bytes()
        if offset + need > size:
            at_least = "" if not element.lists else "at least "
            raise _truncated(path, f"element {element.name}: the header declares {element.count:,} entries",
                             f"{at_least}{need:,} bytes", f"only {max(size - offset, 0):,} bytes are left for them")
        if element is vertex:
            vertex_offset = offset
        if element.lists:
            break  # variable size: what follows cannot be located without reading every record
        offset += need
    if vertex_offset is None or vertex.lists:
        return  # located only by reading the records before it: checked after import
    dtype = np.dtype([(name, order + t) for name, t in vertex.scalars])
    data = np.memmap(path, dtype=dtype, mode="r", offset=vertex_offset, shape=(vertex.count,))
    try:
        for name in COORDINATES:
            values = data[name]
            if values.dtype.kind != "f":
                continue
            bad = ~np.isfinite(values) | (np.abs(values) > FLOAT32_MAX)
            if bad.any():
                k = int(np.argmax(bad))
                why = NOT_FINITE if not np.isfinite(values[k]) else OUT_OF_RANGE
                more = f" (and {int(bad.sum()) - 1:,} more)" if bad.sum() > 1 else ""
                raise ScanError(f"{path.name}: vertex {k}: {name} = {values[k]:g}: {why}{more}, which Blender's "
                                "importer would read as 0; fix or remove that vertex")
    finally:
        del data
