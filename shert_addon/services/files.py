"""The file plumbing every command shares: scan files read through Blender's importers (in
the file's own coordinates, or in metres / Z up), result .blend files checked and opened,
outputs checked before any work and written all or none, the files an exporter writes
beside its output, and the body a command loads."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Callable

from ..core.body import BodyModel
from ..core.inputs.io_guard import FilePlan, check_destination, protect_more, protecting
from ..core.inputs.scan import ScanData
from ..core.inputs.scan_geometry import normalize_scan
from ..core.registration.subtemplate import SubTemplate
from . import bodies
from .errors import UsageError

OUTPUT_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")


def read_scan_file(path: Path | str, exclude_attribute: str | None = None) -> dict:
    """A scan file's arrays in the file's own coordinates (Blender's importers), with its
    vertex colours and image texture if any. ``exclude_attribute``: the faces whose vertices
    that attribute marks (``core.scan_mask``; > 0.5) are left out, and ``excluded_faces``
    says how many."""
    from ..blender.io import import_mesh_file
    from ..core.inputs.scan_mask import apply_exclusion

    data = import_mesh_file(Path(path), with_texture=True, values=exclude_attribute)
    return apply_exclusion(data, exclude_attribute) if exclude_attribute else {**data, "excluded_faces": 0}


def load_scan(path: Path | str, units: str = "auto", up: str = "auto", data: dict | None = None) -> ScanData:
    """Import a scan file (or take its arrays ``data``) and bring it to metres / Z up (detected unless given)."""
    data = read_scan_file(path) if data is None else data
    vertices, frame = normalize_scan(data["vertices"], data["faces"], units, up, Path(path).name)
    return ScanData.from_arrays({**data, "vertices": vertices}, frame)


BLEND_MAGIC = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")  # plain, gzip- or zstd-compressed


def check_result_blend(path, role: str = "result") -> Path:
    """``path`` if it is a .blend file (checked by its first bytes, before Blender opens it);
    UsageError naming ``role`` otherwise."""
    path = Path(path)
    if path.suffix.lower() != ".blend" or not path.is_file():
        raise UsageError(f"{path}: give a {role} .blend (as written by register --out X.blend)")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if not head.startswith(BLEND_MAGIC):
        raise UsageError(f"{path.name} is not a .blend file (it does not start with 'BLENDER'): the wrong file, or "
                         "a corrupt one")
    return path


def open_result_blend(path: Path, plan: FilePlan) -> None:
    """Open a checked result .blend; the files it links become inputs of ``plan`` (protected)."""
    from ..blender.io import open_blend, open_file_inputs

    open_blend(path)
    for role, linked in open_file_inputs():
        protect_more(plan, role, [linked])


def check_files(reads: list[tuple[str, object]], writes: list[tuple[str, object]]) -> None:
    """UsageError-like refusal (``core.io_guard``) when one of ``writes`` (role, path) is one of
    ``reads`` (files, or folders whose files are read): for the commands without a file plan
    of their own (train, learned-bench, bench)."""
    plan = FilePlan()
    for role, path in reads:
        if path and Path(path).is_dir():
            plan.read(f"file of {role}", *(p for p in Path(path).rglob("*") if p.is_file()))
        else:
            plan.read(role, path)
    for role, path in writes:
        plan.write(role, path)
    plan.check()


def check_output_file(path: Path | str, overwrite: bool, what: str = "output") -> Path:
    """``path`` if a file may be written there: not a folder, not an existing file (unless
    ``overwrite``), in an existing, writable folder. Else UsageError, before any work."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder: give a file name")
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists: pass --overwrite to replace it")
    folder = path.parent
    if not folder.is_dir():
        raise UsageError(f"output folder {folder} does not exist: create it first")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UsageError(f"cannot write into {folder}: {exc.strerror or type(exc).__name__}") from None
    return path


def check_preview_file(path: Path | str, overwrite: bool) -> Path:
    """``path`` if a preview PNG may be written there (``check_output_file``); that it is no
    input and no other output of the run is the run's ``FilePlan``'s to check."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UsageError(f"preview {path.name}: use a .png file")
    return check_output_file(path, overwrite, "preview")


def write_all(last: tuple[Path, Callable[[Path], None]] | None, others: list[tuple[Path, Callable[[Path], None]]]
              ) -> None:
    """Write several files all or nothing: ``others`` (path, write(path)) under temporary
    names beside them, then ``last`` (its writer is atomic itself, e.g. ``export_objects``)
    at its own path, then the others renamed into place. On failure no new file is left."""
    staged: list[tuple[Path, Path]] = []
    last_existed = last is not None and last[0].exists()
    try:
        for path, write in others:
            check_destination(path)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
            staged.append((tmp, path))
            write(tmp)
        if last is not None:
            last[1](last[0])
        try:
            for tmp, path in staged:
                check_destination(path)
                os.replace(tmp, path)
        except OSError:
            if last is not None and not last_existed:
                last[0].unlink(missing_ok=True)
            raise
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def guarding_open_files(role: str | None = None, output=None):
    """For the operators: the open .blend and the files it links are inputs while the block
    runs (``core.io_guard``); ``output`` (with its ``role``) is refused first if it is one."""
    from ..blender.io import open_file_inputs

    plan = FilePlan()
    for what, path in open_file_inputs():
        plan.read(what, path)
    plan.write(role or "output", output)
    plan.check()
    with protecting(plan):
        yield plan


def prepare_body(kind: str = "anny", smplx_model: str | Path | None = None, gender: str = "neutral"
                 ) -> tuple[BodyModel, SubTemplate]:
    body = bodies.get_body(kind, str(smplx_model or ""), gender)
    return body, bodies.get_subtemplate(body)



def smplx_inputs(smplx_model) -> list[Path]:
    """The SMPL-X files a body of ``smplx_model`` (file or folder) reads: the model file(s) and
    ``smplx_uv.obj`` beside them."""
    if not smplx_model:
        return []
    p = Path(smplx_model).expanduser()
    folder = p if p.is_dir() else p.parent
    return ([p] if p.is_file() else sorted(folder.glob("SMPLX_*.npz"))) + [folder / "smplx_uv.obj"]


def output_sidecars(out_path: Path, texture_name: str | None) -> list[Path]:
    """The files an exporter writes beside ``out_path``: an OBJ's .mtl and texture PNG, a
    .gltf's .bin and texture PNG (``texture_name``: the result's image name, or None)."""
    from ..blender.material import image_file_name

    ext = out_path.suffix.lower()
    png = [out_path.parent / image_file_name(texture_name)] if texture_name else []
    if ext == ".obj":
        return [out_path.with_suffix(".mtl"), *png]
    if ext == ".gltf":
        return [out_path.with_suffix(".bin"), *png]
    return []



