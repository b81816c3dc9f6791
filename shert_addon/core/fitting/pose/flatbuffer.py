"""A minimal read-only FlatBuffers decoder: tables, scalars, strings, vectors and unions,
enough to read a TFLite model (see ``tflite_model``) without the flatbuffers package.

Layout (little-endian): a table at byte ``pos`` starts with an int32 back-offset to its
vtable (uint16 vtable size, uint16 table size, one uint16 offset per field, 0 = absent);
reference fields hold a uint32 forward offset to a table, vector (uint32 length, then
the elements) or string (a byte vector).
"""
from __future__ import annotations

import struct

import numpy as np


class FlatBufferError(ValueError):
    """The bytes are not a valid flatbuffer (truncated, or an offset points outside)."""


class Table:
    """One table of the buffer ``buf`` at byte offset ``pos``; fields are read by index
    (the order of the schema's declarations, unions counting twice: type, value)."""

    __slots__ = ("buf", "pos", "_vtable", "_vsize")

    def __init__(self, buf: memoryview, pos: int):
        if not 0 <= pos <= len(buf) - 4:
            raise FlatBufferError(f"table offset {pos} outside the {len(buf)}-byte buffer")
        self.buf, self.pos = buf, pos
        self._vtable = pos - struct.unpack_from("<i", buf, pos)[0]
        if not 0 <= self._vtable <= len(buf) - 4:
            raise FlatBufferError(f"vtable offset {self._vtable} outside the buffer")
        self._vsize = struct.unpack_from("<H", buf, self._vtable)[0]

    @classmethod
    def root(cls, buf: bytes | memoryview) -> "Table":
        view = memoryview(buf)
        if len(view) < 8:
            raise FlatBufferError("buffer too short for a flatbuffer")
        return cls(view, struct.unpack_from("<I", view, 0)[0])

    def _field(self, index: int) -> int:
        """Byte position of field ``index`` in the buffer, or 0 when absent."""
        slot = 4 + 2 * index
        if slot >= self._vsize:
            return 0
        off = struct.unpack_from("<H", self.buf, self._vtable + slot)[0]
        return self.pos + off if off else 0

    def _target(self, index: int) -> int:
        """Position a reference field points at, or 0 when absent."""
        at = self._field(index)
        return at + struct.unpack_from("<I", self.buf, at)[0] if at else 0

    def has(self, index: int) -> bool:
        return self._field(index) != 0

    def scalar(self, index: int, fmt: str, default=0):
        """A scalar field (``struct`` format letter: b B h H i I q Q f d ?)."""
        at = self._field(index)
        return struct.unpack_from("<" + fmt, self.buf, at)[0] if at else default

    def table(self, index: int) -> "Table | None":
        at = self._target(index)
        return Table(self.buf, at) if at else None

    def string(self, index: int) -> str:
        at = self._target(index)
        if not at:
            return ""
        n = struct.unpack_from("<I", self.buf, at)[0]
        return bytes(self.buf[at + 4: at + 4 + n]).decode("utf-8", "replace")

    def _vector(self, index: int) -> tuple[int, int]:
        """(start of the elements, length) of a vector field; (0, 0) when absent."""
        at = self._target(index)
        if not at:
            return 0, 0
        return at + 4, struct.unpack_from("<I", self.buf, at)[0]

    def vector(self, index: int, dtype) -> np.ndarray:
        """A vector of scalars as a read-only numpy array (empty when absent)."""
        start, n = self._vector(index)
        dtype = np.dtype(dtype).newbyteorder("<")
        if start + n * dtype.itemsize > len(self.buf):
            raise FlatBufferError(f"vector field {index} runs past the buffer end")
        return np.frombuffer(self.buf, dtype, n, start) if n else np.zeros(0, dtype)

    def bytes_view(self, index: int) -> memoryview:
        """A ubyte vector field as a zero-copy memoryview (empty when absent)."""
        start, n = self._vector(index)
        return self.buf[start: start + n]

    def tables(self, index: int) -> list["Table"]:
        """A vector of tables."""
        start, n = self._vector(index)
        out = []
        for k in range(n):
            at = start + 4 * k
            out.append(Table(self.buf, at + struct.unpack_from("<I", self.buf, at)[0]))
        return out
