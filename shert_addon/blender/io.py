"""Scan import and result export through Blender's own file operators.

Axis convention of ``import_mesh_file``: by default (``file_axes=True``) the arrays hold
the coordinates exactly as stored in the file, for every format: OBJ is imported with
forward Y / up Z (no conversion), PLY and STL likewise, and the glTF importer's fixed
Y-up to Z-up rotation is undone. The pipeline detects the scan's up axis itself.
``file_axes=False`` keeps each importer's default conversion (OBJ and glTF: Y up ->
Blender's Z up), i.e. what File > Import would show.

Export uses each exporter's usual conventions (OBJ, glTF and FBX: Y up in the file). A
.glb / .gltf whose content the caller passes as arrays (``content``: the skeleton and mesh
parts of ``core.outputs.gltf_writer``, e.g. ``services.result_file.result_content``) is
written by that writer instead of Blender's exporter (no per-vertex Python; 10x faster on a
result); with an export preset's options, or without ``content``, Blender's exporter.
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

import bpy
import numpy as np

from ..core.inputs.io_guard import check_destination
from ..core.inputs.scan_checks import ScanError
from ..core.inputs.scan_files import check_scan_file
from ..core.outputs.gltf_writer import write_glb, write_gltf
from .data_snapshot import data_snapshot, remove_created_since
from .material import scan_texture
from .mesh import mesh_arrays
from .ply_fast import quick_ply

SCAN_FORMATS = (".obj", ".ply", ".stl", ".glb", ".gltf")
EXPORT_FORMATS = (".blend", ".glb", ".gltf", ".obj", ".fbx")
_SINGLE_FILE = (".blend", ".glb", ".fbx")
_GLTF_TO_FILE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Blender (x, y, z) -> glTF (x, z, -y)


class ScanFileError(ValueError):
    """A scan file cannot be used; the message is one line saying what to do."""


class ExportFileError(ValueError):
    """A result could not be written; the message is one line saying what to do."""


def operator_available(module: str, name: str) -> bool:
    """Whether ``bpy.ops.<module>.<name>`` is registered (bpy.ops attributes always exist)."""
    try:
        getattr(getattr(bpy.ops, module), name).get_rna_type()
        return True
    except (AttributeError, KeyError, RuntimeError):
        return False


_EXCEPTION_LINE = re.compile(r"^\s*[A-Za-z_][\w.]*(?:Error|Exception): (.+)$")
MIN_FREE_BYTES = 1 << 16  # less than this left on the disk after a write: it was (or became) full


def _one_line(err: Exception) -> str:
    """The cause in an operator's error: its first line, or, when an add-on's Python
    traceback is inside, the exception it ended with (without "[Errno N]")."""
    lines = [s.strip() for s in str(err).splitlines() if s.strip()]
    if any("Traceback" in s for s in lines):
        causes = [m.group(1) for s in lines if (m := _EXCEPTION_LINE.match(s))]
        if causes:
            return re.sub(r"^\[Errno \d+\]\s*", "", causes[-1])
    text = lines[0] if lines else type(err).__name__
    return text[len("Error: "):] if text.startswith("Error: ") else text


def _check_written(written: Path, name: str, folder: Path) -> None:
    """ExportFileError when an exporter reported success but its file is empty, or the disk
    is full now (some of Blender's writers do not say when a write fails)."""
    try:
        st = os.statvfs(written.parent)
        full = st.f_bavail * st.f_frsize < MIN_FREE_BYTES
    except (OSError, AttributeError):  # no statvfs (Windows): the size check alone
        full = False
    if full:
        raise ExportFileError(f"could not write {name}: no space left on device in {folder} (the file would be "
                              "cut short)")
    if written.stat().st_size == 0:
        raise ExportFileError(f"could not write {name}: the exporter wrote an empty file")


def _run_importer(path: Path, file_axes: bool) -> None:
    ext = path.suffix.lower()
    fp = str(path)
    if ext == ".obj":
        axes = dict(forward_axis="Y", up_axis="Z") if file_axes else {}
        result = bpy.ops.wm.obj_import(filepath=fp, **axes)
    elif ext == ".ply":
        result = bpy.ops.wm.ply_import(filepath=fp, forward_axis="Y", up_axis="Z")
    elif ext == ".stl":
        result = bpy.ops.wm.stl_import(filepath=fp, forward_axis="Y", up_axis="Z")
    else:
        result = bpy.ops.import_scene.gltf(filepath=fp, disable_bone_shape=True)
    if "FINISHED" not in result:
        raise RuntimeError("the importer was cancelled")


def import_objects(path) -> list:
    """Import a rigged result file (.glb / .gltf / .fbx) as it is (the exporter's axes) and
    return the new objects (for checks that read an export back)."""
    path = Path(path)
    before = set(bpy.data.objects)
    if path.suffix.lower() == ".fbx":
        result = bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        result = bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    if "FINISHED" not in result:
        raise RuntimeError(f"the importer was cancelled on {path.name}")
    return [o for o in bpy.data.objects if o not in before]


def _join(parts: list[dict]) -> dict:
    """Concatenate mesh_arrays dicts into one mesh."""
    offsets = np.cumsum([0] + [len(p["vertices"]) for p in parts])
    out = dict(vertices=np.concatenate([p["vertices"] for p in parts]),
               faces=np.concatenate([p["faces"] + o for p, o in zip(parts, offsets)]).astype(np.int32))
    out["corner_uvs"] = (np.concatenate([p["corner_uvs"] for p in parts])
                         if all(p["corner_uvs"] is not None for p in parts) else None)
    if any(p["vertex_colors"] is not None for p in parts):  # parts without colours read as white
        out["vertex_colors"] = np.concatenate([p["vertex_colors"] if p["vertex_colors"] is not None
                                               else np.ones((len(p["vertices"]), 4)) for p in parts])
    else:
        out["vertex_colors"] = None
    if "values" in parts[0]:  # parts without the attribute read as 0 (not excluded)
        out["values"] = (None if all(p["values"] is None for p in parts) else
                         np.concatenate([np.zeros(len(p["vertices"])) if p["values"] is None else p["values"]
                                         for p in parts]))
        out["attribute_names"] = sorted({n for p in parts for n in p["attribute_names"]})
    return out


def _join_textures(parts: list[dict], textures: list) -> dict:
    """texture_image (H, W, 4) sRGB of the textured part with most faces (or None) and
    texture_uvs (M, 3, 2) into it for the joined mesh (NaN on faces of other parts)."""
    textured = [i for i, t in enumerate(textures) if t is not None]
    if not textured:
        return dict(texture_image=None, texture_uvs=None)
    best = max(textured, key=lambda i: len(parts[i]["faces"]))
    uvs = [textures[i]["corner_uvs"] if i == best else np.full((len(p["faces"]), 3, 2), np.nan, np.float32)
           for i, p in enumerate(parts)]
    return dict(texture_image=textures[best]["image"], texture_uvs=np.concatenate(uvs))


def import_mesh_file(path, file_axes: bool = True, with_texture: bool = False, values: str | None = None) -> dict:
    """Read a scan (OBJ, PLY, STL, GLB/GLTF) as one triangle mesh in world space:
    dict(vertices (N, 3) float64, faces (M, 3) int32, corner_uvs (M, 3, 2) or None,
    vertex_colors (N, 4) sRGB or None), all mesh objects in the file joined. The scene
    is left as it was. Raises ScanFileError with a one-line message.

    ``with_texture`` adds texture_image ((H, W, 4) sRGB, row 0 = top, or None: the image
    feeding Base Color of the largest textured part, see material.scan_texture) and
    texture_uvs ((M, 3, 2) UVs into it, NaN on faces of other parts, or None).

    ``values``: also ``values`` (N,) float64, the per-vertex values of the attribute of that name
    (``mesh.point_values``: a PLY vertex property, a glTF ``_NAME`` attribute, a colour channel
    ``Color.r`` ...; 0 on parts without it); ScanFileError when no part has it."""
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(f"scan file not found: {path}" if not path.exists() else f"not a file: {path}")
    ext = path.suffix.lower()
    if ext not in SCAN_FORMATS:
        raise ScanFileError(f"unsupported scan format {ext or '(no extension)'!r} for {path.name}: "
                            f"use OBJ, PLY, STL, GLB or GLTF")
    try:
        check_scan_file(path)  # format, header counts and coordinates, before the importer reads the file
    except ScanError as exc:
        raise ScanFileError(str(exc)) from None
    quick = quick_ply(path, with_texture) if ext == ".ply" and values is None else None
    if quick is not None:  # a plain binary triangle PLY: the importer's arrays without a Blender mesh
        return quick
    if bpy.context.object is not None and bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    selected = [o.name for o in bpy.context.selected_objects]
    active = bpy.context.view_layer.objects.active
    active_name = active.name if active is not None else None
    before = data_snapshot()  # anything new the importer made is removed afterwards
    try:
        try:
            _run_importer(path, file_axes)
        except RuntimeError as err:
            raise ScanFileError(f"Blender could not read {path.name}: {_one_line(err)}") from None
        objs = [o for o in bpy.data.objects if o not in before["objects"]]
        meshes = [o for o in objs if o.type == "MESH"]
        if not meshes:
            raise ScanFileError(f"{path.name} contains no mesh: export the scan as a triangle or polygon mesh")
        try:
            parts = [mesh_arrays(o, world=True, evaluated=True, values=values) for o in meshes]
        except ValueError as err:  # the attribute exists but is not per vertex / not numeric
            raise ScanFileError(f"{path.name}: {err}") from None
        textures = [scan_texture(o, evaluated=True) if with_texture else None for o in meshes]
        textures = [t for p, t in zip(parts, textures) if len(p["faces"])]
        parts = [p for p in parts if len(p["faces"])]
        if not parts:
            raise ScanFileError(f"{path.name} has vertices but no faces (a point cloud?): "
                                f"reconstruct a surface mesh first (e.g. Poisson reconstruction)")
        out = _join(parts)
        if values is not None and out["values"] is None:
            raise ScanFileError(f"{path.name} has no per-vertex attribute {values!r} (it has: "
                                f"{', '.join(out['attribute_names']) or 'none'}; a colour channel is NAME.r/.g/.b/.a)")
        if with_texture:
            out.update(_join_textures(parts, textures))
    finally:
        remove_created_since(before)
        _restore_selection(selected, active_name)
    if file_axes and ext in (".glb", ".gltf"):
        out["vertices"] = out["vertices"] @ _GLTF_TO_FILE.T
    return out


def _restore_selection(selected: list[str], active_name: str | None) -> None:
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o.name in selected)
    view_layer.objects.active = view_layer.objects.get(active_name) if active_name else None


def _select_only(objects) -> list:
    """Select ``objects`` and their descendants only; returns that list."""
    chosen = {o for obj in objects for o in (obj, *obj.children_recursive)}
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o in chosen)
    view_layer.objects.active = next(iter(objects), None)
    return list(chosen)


def _pack_unsaved_images() -> None:
    """Pack generated or modified images so a saved .blend carries its textures."""
    for img in bpy.data.images:
        if img.packed_file is None and img.source in {"GENERATED", "FILE"} and img.has_data and (
                img.is_dirty or img.source == "GENERATED" or not os.path.exists(bpy.path.abspath(img.filepath))):
            img.pack()


def _write_arrays(ext: str, target: Path, content) -> None:
    """Our own glTF writer on ``content`` (skeleton, parts); an OSError reads as the exporter's
    failures do (a RuntimeError with the cause's line)."""
    skeleton, parts = content
    try:
        (write_glb if ext == ".glb" else write_gltf)(target, skeleton, parts)
    except OSError as err:
        raise RuntimeError(re.sub(r"^\[Errno \d+\]\s*", "", str(err))) from None


def _write(ext: str, target: Path, options: dict | None = None, content=None) -> None:
    """Run the exporter for ``ext``; ``options`` override its keyword arguments (presets);
    ``content``: a .glb / .gltf written from these arrays by ``core.outputs.gltf_writer``
    (only without ``options``: a preset's settings are Blender's exporter's)."""
    fp = str(target)
    options = options or {}
    if ext in (".glb", ".gltf") and content is not None and not options:
        _write_arrays(ext, target, content)  # register's result: our writer, ~10x quicker
    elif ext == ".blend":
        _pack_unsaved_images()
        bpy.ops.wm.save_as_mainfile(filepath=fp, copy=True, check_existing=False)
    elif ext in (".glb", ".gltf"):
        # Blender's exporter: a preset's options, or objects given without their arrays (the
        # N-panel's Export Result, the demo, animations, swapped parts: whatever the scene holds)
        kwargs = dict(export_format="GLB" if ext == ".glb" else "GLTF_SEPARATE",
                      use_selection=True, export_skins=True, export_materials="EXPORT",
                      export_image_format="AUTO", export_yup=True, export_apply=False,
                      # all 9 influences, and the current pose as the joints' node transforms
                      export_all_influences=True, export_rest_position_armature=False,
                      export_reset_pose_bones=False,
                      # shape keys as morph targets, positions only (normals would double their size)
                      export_morph=True, export_morph_normal=False)
        bpy.ops.export_scene.gltf(filepath=fp, **{**kwargs, **options})
    elif ext == ".obj":
        bpy.ops.wm.obj_export(filepath=fp, export_selected_objects=True, export_uv=True, export_normals=True,
                              export_materials=True, path_mode="COPY", apply_modifiers=True, check_existing=False)
    else:
        kwargs = dict(use_selection=True, add_leaf_bones=False, path_mode="COPY", embed_textures=True,
                      object_types={"MESH", "ARMATURE"}, check_existing=False)
        bpy.ops.export_scene.fbx(filepath=fp, **{**kwargs, **options})


def _write_single(ext: str, path: Path, options: dict | None = None, content=None) -> None:
    """Write beside the target under a temporary name (relative paths stay valid), then rename."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        try:
            _write(ext, tmp, options, content)
        except RuntimeError as err:
            raise ExportFileError(f"could not write {path.name}: {_one_line(err)}") from None
        if not tmp.is_file():
            raise ExportFileError(f"the exporter wrote no {path.name}")
        _check_written(tmp, path.name, path.parent)
        check_destination(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_staged(ext: str, path: Path, options: dict | None = None, content=None) -> None:
    """Write a multi-file format (.gltf + .bin + textures, .obj + .mtl) into a temporary
    folder beside the target, then move the files out, the main file last."""
    staging = Path(tempfile.mkdtemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent))
    try:
        try:
            _write(ext, staging / path.name, options, content)
        except RuntimeError as err:
            raise ExportFileError(f"could not write {path.name}: {_one_line(err)}") from None
        produced = sorted(staging.iterdir(), key=lambda p: p.name == path.name)
        if not any(p.name == path.name for p in produced):
            raise ExportFileError(f"the exporter wrote no {path.name}")
        for item in produced:
            if item.is_file():
                _check_written(item, item.name, path.parent)
            check_destination(path.parent / item.name, f"{path.name}'s sidecar")
        for item in produced:
            dest = path.parent / item.name
            if dest.is_dir() and item.is_dir():
                shutil.rmtree(dest)
            os.replace(item, dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def export_objects(objects, path, options: dict | None = None, content=None) -> Path:
    """Write ``objects`` (and their children) to ``path`` by extension: .glb/.gltf (with
    skins and textures), .obj (posed shape, textures copied beside it), .fbx (textures
    embedded, no leaf bones) or .blend (a copy of the whole current file, images packed;
    the open file keeps its own path). Files appear only when complete: they are written
    under temporary names in the same folder, then renamed. ``options`` override the
    exporter's keyword arguments (``export_presets``). ``content``: the same objects as
    arrays (skeleton, parts) for a .glb / .gltf written by ``core.outputs.gltf_writer``
    (see the module docstring). Returns the path."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in EXPORT_FORMATS:
        raise ExportFileError(f"cannot export to {ext or '(no extension)'!r}: use .blend, .glb, .gltf, .obj or .fbx")
    if ext == ".fbx" and not operator_available("export_scene", "fbx"):
        raise ExportFileError("the FBX exporter is not available: enable the bundled 'FBX format' add-on")
    if not path.parent.is_dir():
        raise ExportFileError(f"folder does not exist: {path.parent}")
    if bpy.context.object is not None and bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    selected = [o.name for o in bpy.context.selected_objects]
    active = bpy.context.view_layer.objects.active
    active_name = active.name if active is not None else None
    try:
        if ext != ".blend":
            _select_only(list(objects))
        if ext in _SINGLE_FILE:
            _write_single(ext, path, options, content)
        else:
            _write_staged(ext, path, options, content)
    finally:
        _restore_selection(selected, active_name)
    return path


def open_blend(path: Path) -> None:
    """Open ``path`` as the current file; ScanFileError (one line) if Blender cannot read it."""
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path))
    except RuntimeError as err:
        raise ScanFileError(f"Blender could not open {path.name}: {_one_line(err)}") from None


def open_file_inputs() -> list[tuple[str, Path]]:
    """The files the open Blender session reads: the .blend itself, the image files it links
    (not packed) and its libraries, as (role, absolute path)."""
    found = [("open .blend", Path(bpy.data.filepath))] if bpy.data.filepath else []
    for img in bpy.data.images:
        if img.packed_file is None and img.source in {"FILE", "SEQUENCE", "TILED", "MOVIE"} and img.filepath:
            found.append((f"image {img.name!r} of the .blend", Path(bpy.path.abspath(img.filepath, library=img.library))))
    for lib in bpy.data.libraries:
        found.append((f"library {lib.name!r} of the .blend", Path(bpy.path.abspath(lib.filepath))))
    return found


def reset_scene() -> None:
    """An empty scene with factory settings (for the command line and tests)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
