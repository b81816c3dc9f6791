"""A glTF / GLB file checked before Blender's importer reads it: the GLB header and chunks
against the file size, every buffer, buffer view and accessor against the bytes it points
into, and the vertex positions themselves (the importer turns NaN and infinity into 0).
Also lists the files a .gltf refers to (buffers and images beside it). Pure Python / numpy."""
from __future__ import annotations

import base64
import binascii
import json
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from .scan_checks import ScanError

GLB_MAGIC, JSON_CHUNK, BIN_CHUNK = b"glTF", 0x4E4F534A, 0x004E4942
COMPONENTS = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
MAX_JSON_BYTES = 1 << 28


def read_gltf(path: Path) -> tuple[dict, tuple[int, int] | None]:
    """(the glTF JSON, (offset, length) of the GLB's binary chunk or None) of a .glb or .gltf."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(12)
        if head[:4] != GLB_MAGIC:
            if path.suffix.lower() == ".glb":
                raise ScanError(f"{path.name}: not a GLB file (it does not start with 'glTF')")
            fh.seek(0)
            return _json(path, fh.read(MAX_JSON_BYTES + 1), "the file"), None
        if len(head) < 12:
            raise ScanError(f"{path.name}: the GLB header is cut short (12 bytes expected, {len(head)} found)")
        version, length = struct.unpack("<II", head[4:])
        if version != 2:
            raise ScanError(f"{path.name}: GLB version {version} (only glTF 2.0 is read)")
        if length > size:
            raise ScanError(f"{path.name}: the GLB header says {length:,} bytes, the file has {size:,}: it is "
                            "truncated")
        gltf, binary, offset = None, None, 12
        while offset + 8 <= length:
            fh.seek(offset)
            chunk_length, kind = struct.unpack("<II", fh.read(8))
            if offset + 8 + chunk_length > length:
                raise ScanError(f"{path.name}: GLB chunk at byte {offset:,} says {chunk_length:,} bytes, only "
                                f"{length - offset - 8:,} are left: the file is truncated or corrupt")
            if kind == JSON_CHUNK and gltf is None:
                if chunk_length > MAX_JSON_BYTES:
                    raise ScanError(f"{path.name}: the GLB's JSON chunk is {chunk_length:,} bytes (corrupt?)")
                gltf = _json(path, fh.read(chunk_length), "the JSON chunk")
            elif kind == BIN_CHUNK and binary is None:
                binary = (offset + 8, chunk_length)
            offset += 8 + chunk_length
        if gltf is None:
            raise ScanError(f"{path.name}: the GLB has no JSON chunk")
        return gltf, binary


def _json(path: Path, raw: bytes, what: str) -> dict:
    if len(raw) > MAX_JSON_BYTES:
        raise ScanError(f"{path.name}: {what} is over {MAX_JSON_BYTES >> 20} MB of JSON (not a glTF file?)")
    try:
        data = json.loads(raw.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ScanError(f"{path.name}: {what} is not valid glTF JSON ({' '.join(str(exc).split())[:80]})") from None
    if not isinstance(data, dict):
        raise ScanError(f"{path.name}: {what} is not a glTF JSON object")
    return data


def _integer(obj: dict, key: str, where: str, default: int | None = None) -> int:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ScanError(f"{where}: {key}: expected a non-negative integer, got {json.dumps(value)[:30]}")
    return value


def _entries(gltf: dict, key: str, path: Path) -> list[dict]:
    items = gltf.get(key, [])
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        raise ScanError(f"{path.name}: '{key}' must be a list of objects")
    return items


def external_files(path: Path | str) -> list[Path]:
    """The files beside a .gltf that it names (buffers, images); none for a GLB's own data."""
    path = Path(path)
    gltf, _ = read_gltf(path)
    uris = [b.get("uri") for b in _entries(gltf, "buffers", path) + _entries(gltf, "images", path)]
    return [path.parent / unquote(u) for u in uris if isinstance(u, str) and u and not u.startswith("data:")]


class _Buffers:
    """The bytes of each buffer (GLB chunk, data URI or a file beside the .gltf), loaded on use."""

    def __init__(self, path: Path, gltf: dict, binary):
        self.path, self.binary = path, binary
        self.specs = _entries(gltf, "buffers", path)
        self.cache: dict[int, np.ndarray] = {}

    def get(self, index: int) -> np.ndarray:
        if index in self.cache:
            return self.cache[index]
        where = f"{self.path.name}: buffer {index}"
        if index >= len(self.specs):
            raise ScanError(f"{where} does not exist ({len(self.specs)} buffers)")
        spec = self.specs[index]
        length = _integer(spec, "byteLength", where)
        uri = spec.get("uri")
        if uri is None:
            if self.binary is None or index != 0:
                raise ScanError(f"{where} has no uri and is not the GLB's binary chunk")
            data = np.memmap(self.path, np.uint8, "r", offset=self.binary[0], shape=(self.binary[1],))
        elif isinstance(uri, str) and uri.startswith("data:"):
            try:
                data = np.frombuffer(base64.b64decode(uri.split(",", 1)[1], validate=True), np.uint8)
            except (IndexError, binascii.Error):
                raise ScanError(f"{where}: its data URI is not base64 data") from None
        elif isinstance(uri, str):
            file = self.path.parent / unquote(uri)
            if not file.is_file():
                raise ScanError(f"{where}: {file.name} (beside the .gltf) does not exist")
            data = np.memmap(file, np.uint8, "r") if file.stat().st_size else np.zeros(0, np.uint8)
        else:
            raise ScanError(f"{where}: uri must be a string")
        if len(data) < length:
            raise ScanError(f"{where}: byteLength {length:,} but only {len(data):,} bytes are there: the file is "
                            "truncated or corrupt")
        self.cache[index] = data
        return data


def _accessor(path: Path, gltf: dict, index, where: str) -> dict:
    accessors = _entries(gltf, "accessors", path)
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(accessors):
        raise ScanError(f"{where}: accessor {json.dumps(index)[:30]} does not exist ({len(accessors)} accessors)")
    return accessors[index]


def _values(path: Path, gltf: dict, buffers: _Buffers, acc: dict, here: str, read: bool = True
            ) -> np.ndarray | None:
    """(count, width) values of accessor ``acc`` after checking that its bytes lie inside its
    buffer view and buffer (None: no buffer view, i.e. zeros, or not ``read``)."""
    kind, width = COMPONENTS.get(acc.get("componentType")), WIDTHS.get(acc.get("type"))
    if kind is None or width is None:
        raise ScanError(f"{here}: componentType {acc.get('componentType')} / type {acc.get('type')} is not glTF")
    count = _integer(acc, "count", here)
    if "bufferView" not in acc:
        return None
    views = _entries(gltf, "bufferViews", path)
    view_index = _integer(acc, "bufferView", here)
    if view_index >= len(views):
        raise ScanError(f"{here}: bufferView {view_index} does not exist ({len(views)} buffer views)")
    view, vwhere = views[view_index], f"{path.name}: bufferView {view_index}"
    start, length = _integer(view, "byteOffset", vwhere, 0), _integer(view, "byteLength", vwhere)
    data = buffers.get(_integer(view, "buffer", vwhere))
    if start + length > len(data):
        raise ScanError(f"{vwhere}: bytes {start:,}-{start + length:,} lie beyond its buffer ({len(data):,} bytes)")
    item = np.dtype(kind).itemsize * width
    stride = _integer(view, "byteStride", vwhere, 0) or item
    offset = _integer(acc, "byteOffset", here, 0)
    end = offset + stride * (count - 1) + item if count else offset
    if end > length:
        raise ScanError(f"{here}: {count:,} x {acc.get('type')} need {end:,} bytes, its bufferView has {length:,}: "
                        "the count is wrong or the file is truncated")
    if not read:
        return None
    if not count:
        return np.zeros((0, width))
    raw = np.asarray(data[start + offset:start + end])
    padded = np.concatenate([raw, np.zeros(stride * count - len(raw), np.uint8)])
    rows = padded.reshape(count, stride)[:, :item]
    return np.ascontiguousarray(rows).view(kind).reshape(count, width)


def check_gltf_file(path: Path | str) -> None:
    """ScanError naming the file, the accessor and the vertex, for a glTF / GLB whose header,
    chunks or accessors do not fit its bytes, or whose POSITION data is not finite."""
    path = Path(path)
    gltf, binary = read_gltf(path)
    buffers = _Buffers(path, gltf, binary)
    for index, acc in enumerate(_entries(gltf, "accessors", path)):
        _values(path, gltf, buffers, acc, f"{path.name}: accessor {index}", read=False)
    for m, mesh in enumerate(_entries(gltf, "meshes", path)):
        prims = mesh.get("primitives", [])
        for p, prim in enumerate(prims if isinstance(prims, list) else []):
            targets = prim.get("targets", []) if isinstance(prim, dict) else []
            for attrs in [prim.get("attributes", {}) if isinstance(prim, dict) else {}] + list(targets or []):
                if isinstance(attrs, dict) and "POSITION" in attrs:
                    where = f"{path.name}: mesh {mesh.get('name', m)!r} primitive {p} POSITION"
                    _check_positions(path, gltf, buffers, attrs["POSITION"], where)


def _check_positions(path: Path, gltf: dict, buffers: _Buffers, index, where: str) -> None:
    acc = _accessor(path, gltf, index, where)
    parts = [("", _values(path, gltf, buffers, acc, f"{where} (accessor {index})"))]
    sparse = acc.get("sparse")
    if isinstance(sparse, dict) and isinstance(sparse.get("values"), dict):
        values = {**sparse["values"], "count": sparse.get("count"), "componentType": acc.get("componentType"),
                  "type": acc.get("type")}
        parts.append((" sparse values", _values(path, gltf, buffers, values, f"{where} (accessor {index} sparse)")))
    for label, values in parts:
        if values is None or values.dtype.kind != "f":
            continue
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            more = f" (and {int(bad.sum()) - 1:,} more)" if bad.sum() > 1 else ""
            raise ScanError(f"{where} (accessor {index}{label}): vertex {k} = {values[k].tolist()}: NaN or infinite"
                            f"{more}, which Blender's importer would read as 0; fix or remove that vertex")
