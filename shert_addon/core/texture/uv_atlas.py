"""UVs for a body model file without any: the official ``smplx_uv.obj`` beside it, else an
atlas made by xatlas on the base mesh (cached on disk: the sub-template cache is keyed on
the UVs, so they must not change between runs).

Pure numpy / xatlas; never imports bpy.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..cache import cache_dir, load_arrays, save_arrays

ATLAS_RESOLUTION = 1024  # texels the atlas is packed for (padding scales with larger textures)
ATLAS_PADDING = 4  # texels between charts at ATLAS_RESOLUTION: 4-16 texels for 1024-4096 textures


def read_obj_uvs(path: str | Path, faces: np.ndarray) -> np.ndarray:
    """Corner UVs (M, 3, 2) float32 for ``faces`` (M, 3) from a triangle OBJ with ``v/vt`` faces
    of the same mesh (e.g. SMPL-X's ``smplx_uv.obj``). Raises ValueError when the OBJ's faces
    are not the model's faces."""
    vt, fv, ft = [], [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("vt "):
                vt.append(line.split()[1:3])
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                if len(corners) != 3 or any(len(c) < 2 or not c[1] for c in corners):
                    raise ValueError(f"{Path(path).name}: needs triangle faces with UV indices (f v/vt ...)")
                fv.append([c[0] for c in corners])
                ft.append([c[1] for c in corners])
    if not vt or not ft:
        raise ValueError(f"{Path(path).name}: no UVs (vt lines and f v/vt faces)")
    fv = np.asarray(fv, np.int64) - 1
    ft = np.asarray(ft, np.int64) - 1
    faces = np.asarray(faces, np.int64)
    if fv.shape != faces.shape or not np.array_equal(fv, faces):
        raise ValueError(f"{Path(path).name}: its {len(fv)} faces are not the model's {len(faces)} faces "
                         "(use the UV file of the same SMPL-X release)")
    return np.asarray(vt, np.float32)[ft]


def xatlas_uvs(vertices: np.ndarray, faces: np.ndarray, resolution: int = ATLAS_RESOLUTION,
               padding: int = ATLAS_PADDING, use_cache: bool = True) -> np.ndarray:
    """Corner UVs (M, 3, 2) float32 in [0, 1] of an xatlas atlas of the mesh (V, 3) / (M, 3),
    packed into one atlas for ``resolution`` texels with ``padding`` texels between charts.
    Face order is kept; cached under ``cache_dir()`` by the mesh and the options."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32)
    h = hashlib.sha1()
    for a in (v, f, np.array([resolution, padding])):
        h.update(np.ascontiguousarray(a).tobytes())
    path = cache_dir() / f"xatlas_{h.hexdigest()[:16]}.npz"
    z = load_arrays(path) if use_cache else None
    if z is not None and z["uvs"].shape == (len(f), 3, 2):
        return z["uvs"]
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(v, f)
    chart = xatlas.ChartOptions()
    chart.max_iterations = 1  # same charts as more iterations on a body mesh, half the time
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding, pack.bilinear = int(resolution), int(padding), True
    atlas.generate(chart, pack)
    if atlas.atlas_count != 1:
        raise ValueError(f"xatlas made {atlas.atlas_count} atlases, expected one")
    vmap, index, uv = atlas[0]
    if not np.array_equal(vmap[index], f):
        raise ValueError("xatlas changed the face order")
    uvs = np.asarray(uv, np.float32)[index]
    if use_cache:
        save_arrays(path, uvs=uvs)
    return uvs
