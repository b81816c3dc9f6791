"""A scan file checked before Blender's importers see it (they would silently read NaN,
infinity and out-of-range values as 0, crash on huge header counts, or guess at a file of
another format): its format against its extension, its header counts against its size,
and every vertex coordinate. One ScanError line names the file, the element and where.
Pure Python / numpy; the data is read in chunks (a 2M-triangle OBJ is never held at once)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .gltf_file import check_gltf_file
from .ply_file import check_ply_file
from .scan_checks import ScanError
from .text_numbers import bad_coordinate, first_bad_line

FORMAT_NAMES = {".obj": "OBJ", ".ply": "PLY", ".stl": "STL", ".glb": "GLB", ".gltf": "glTF"}
EXPECTED = {".obj": "text", ".ply": "ply", ".stl": "stl", ".glb": "glb", ".gltf": "gltf"}
DESCRIBED = {"ply": "a PLY file (it starts with 'ply')", "glb": "a GLB file (it starts with 'glTF')",
             "gltf": "a glTF JSON file", "stl": "an STL file", "blend": "a .blend file",
             "image": "an image", "zip": "a zip archive", "text": "a text file (not {fmt})",
             "binary": "binary data, not {fmt}"}
SUFFIX_OF = {"ply": ".ply", "glb": ".glb", "gltf": ".gltf", "stl": ".stl"}
_MAGIC = ((b"ply\n", "ply"), (b"ply\r\n", "ply"), (b"glTF", "glb"), (b"BLENDER", "blend"), (b"\x1f\x8b", "blend"),
          (b"\x28\xb5\x2f\xfd", "blend"), (b"\x89PNG", "image"), (b"\xff\xd8\xff", "image"), (b"PK\x03\x04", "zip"))
_HEAD = 4096


def sniff_format(path: Path) -> str:
    """What ``path`` holds, from its first bytes: ply, glb, gltf, stl, blend (plain or
    compressed), image, zip, text (e.g. OBJ) or binary (none of these)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(_HEAD)
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    if size >= 84 and size == 84 + 50 * int(np.frombuffer(head[80:84], "<u4")[0]):
        return "stl"
    if b"\0" in head or not _mostly_text(head):
        return "binary"
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"{"):
        return "gltf"
    if text[:5].lower() == b"solid":
        return "stl"
    return "text"


def _mostly_text(head: bytes) -> bool:
    control = sum(head.count(bytes([c])) for c in range(32) if c not in (9, 10, 12, 13))
    return control <= 0.01 * max(len(head), 1)


def check_format(path: Path) -> None:
    """ScanError unless the file's contents are the format its extension names."""
    ext = path.suffix.lower()
    found = sniff_format(path)
    if found == EXPECTED[ext]:
        return
    fmt = FORMAT_NAMES[ext]
    if found == "binary" and ext == ".stl":
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(84)
        count = int(np.frombuffer(head[80:84], "<u4")[0]) if len(head) == 84 else 0
        raise ScanError(f"{path.name} is not a valid STL file: as binary STL its header says {count:,} triangles "
                        f"({84 + 50 * count:,} bytes), the file has {size:,} bytes, and it is not ASCII STL ('solid "
                        "...'): the file is truncated or corrupt")
    what = DESCRIBED[found].format(fmt=fmt)
    rename = f": rename it {path.stem}{SUFFIX_OF[found]}" if found in SUFFIX_OF else ""
    advice = rename or ": the wrong file, or a corrupt one"
    raise ScanError(f"{path.name} is named .{ext[1:]} but holds {what}{advice}")


def check_scan_file(path: Path | str) -> None:
    """ScanError (one line: file, element, where) when a scan file is not the format its
    extension says, its header's counts do not fit its size, or a vertex coordinate is NaN,
    infinite or beyond float32 (Blender's importers would read it as 0)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in EXPECTED:
        return
    if path.stat().st_size == 0:
        raise ScanError(f"{path.name} is empty (0 bytes)")
    check_format(path)
    if ext == ".ply":
        check_ply_file(path)
    elif ext in (".glb", ".gltf"):
        check_gltf_file(path)
    elif ext == ".obj":
        _check_text_vertices(path, b"v", "vertex")
    elif not _is_binary_stl(path):
        _check_text_vertices(path, b"vertex", "facet vertex")
    else:
        _check_binary_stl(path)


def _check_text_vertices(path: Path, keyword: bytes, what: str) -> None:
    def check(line: bytes, index: int):
        tokens = line.split()
        if not tokens or tokens[0] != keyword:
            return None
        return bad_coordinate(tokens[1:4], ["x", "y", "z"])

    hit = first_bad_line(path, 0, check)
    if hit is not None:
        index, value, why = hit
        raise ScanError(f"{path.name} line {index + 1}: {what} {value}: {why}, which Blender's importer would read "
                        "as 0; fix or remove that vertex")


def _is_binary_stl(path: Path) -> bool:
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
    return len(head) == 84 and size == 84 + 50 * int(np.frombuffer(head[80:84], "<u4")[0])


def _check_binary_stl(path: Path) -> None:
    count = (path.stat().st_size - 84) // 50
    record = np.dtype([("normal", "<f4", 3), ("corners", "<f4", 9), ("attr", "<u2")])
    data = np.memmap(path, dtype=record, mode="r", offset=84, shape=(count,))
    try:
        bad = ~np.isfinite(data["corners"]).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise ScanError(f"{path.name}: triangle {k}: a corner is NaN or infinite "
                            f"({np.asarray(data['corners'][k]).reshape(3, 3).tolist()}), which Blender's importer "
                            "would read as 0; fix or remove that triangle")
    finally:
        del data
