"""The files a scan file brings with it, read by the importer too: an OBJ's material
libraries (``mtllib``) and their texture maps, a .gltf's buffers and images. They are
inputs like the scan itself (``io_guard``): an exporter writing ``OUT.mtl`` or a texture
beside the result must not replace them. Pure Python."""
from __future__ import annotations

from pathlib import Path

from .gltf_file import external_files
from .io_guard import FilePlan
from .scan_checks import ScanError

_MAP_KEYWORDS = (b"map_", b"bump", b"disp", b"decal", b"refl", b"norm")
_MAP_OPTIONS = {"-bm": 1, "-blendu": 1, "-blendv": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1, "-mm": 2,
                "-texres": 1, "-type": 1}  # a texture map's options before its file, with their argument counts
_VECTOR_OPTIONS = ("-o", "-s", "-t")  # these take one to three numbers


def _names(rest: bytes) -> set[str]:
    """The file name at the end of an OBJ / MTL line, read three ways: after its options
    (``-bm 1``, ``-o 0 0``), the whole rest, and the last word."""
    words = rest.decode("utf-8", "replace").split()
    k = 0
    while k < len(words) - 1 and (words[k] in _MAP_OPTIONS or words[k] in _VECTOR_OPTIONS):
        if words[k] in _MAP_OPTIONS:
            k += 1 + _MAP_OPTIONS[words[k]]
            continue
        k += 1
        for _ in range(3):
            if k < len(words) - 1 and _is_number(words[k]):
                k += 1
    return {" ".join(words[k:]), " ".join(words), words[-1] if words else ""} - {""}


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _obj_libraries(path: Path) -> set[str]:
    """The names on an OBJ's ``mtllib`` lines (read in chunks: the rest of the file is skipped fast)."""
    names: set[str] = set()
    rest, done = b"\n", False
    with open(path, "rb") as fh:
        while not done:
            block = fh.read(1 << 24)
            done = not block
            data = rest + (block or b"\n")
            at = data.find(b"\nmtllib")
            while at >= 0:
                end = data.find(b"\n", at + 1)
                if end < 0:
                    break
                line = data[at + 7:end]
                names |= _names(line) | set(line.decode("utf-8", "replace").split())
                at = data.find(b"\nmtllib", end)
            rest = data[data.rfind(b"\n"):]
    return names


def _mtl_maps(mtl: Path) -> set[str]:
    names: set[str] = set()
    with open(mtl, "rb") as fh:
        for line in fh:
            words = line.strip().split(maxsplit=1)
            if len(words) == 2 and words[0].lower().startswith(_MAP_KEYWORDS):
                names |= _names(words[1])
    return names


def read_scan_inputs(plan: FilePlan, scan_path, role: str = "scan") -> FilePlan:
    """``plan`` reading the scan and the files it brings (:func:`scan_inputs`)."""
    found = scan_inputs(scan_path) if Path(scan_path).is_file() else []
    return plan.read(role, scan_path).read(f"{role}'s material / texture file", *found[1:])


def scan_inputs(path: Path | str) -> list[Path]:
    """``path`` and the existing files it names (OBJ: material libraries and their maps;
    .gltf: buffers and images beside it)."""
    path = Path(path)
    found = [path]
    ext = path.suffix.lower()
    try:
        if ext == ".obj":
            for lib in sorted(_obj_libraries(path)):
                mtl = path.parent / lib
                if mtl.is_file():
                    found.append(mtl)
                    found += [mtl.parent / m for m in sorted(_mtl_maps(mtl))]
        elif ext in (".gltf", ".glb"):
            found += external_files(path)
    except (OSError, ScanError, ValueError):
        pass  # an unreadable or malformed file is refused by the checks that read it
    return [p for p in dict.fromkeys(found) if p.is_file()]
