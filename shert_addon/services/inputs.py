"""Inputs other than a plain scan mesh: SDF grids and meshes registered as SDFs (the target
SNS casts onto). The scan arrays still drive fitting, the scale check, texture and the
report; only the target changes."""
from __future__ import annotations

from pathlib import Path

from ..core import sdf
from ..core.targets import ImplicitTarget, SDFGrid, Target
from .errors import UsageError

DEFAULT_SDF_VOXEL = 0.005  # metres: the mesh-to-SDF grid spacing


def read_sdf_grid(path: str | Path) -> SDFGrid:
    """An SDF grid file (``core.sdf``: values + bounds, or origin + voxel_size; metres, Z up)."""
    if not Path(path).is_file():
        raise UsageError(f"SDF grid {path} does not exist")
    return sdf.load_sdf_npz(path)


def sdf_scan_arrays(grid: SDFGrid) -> dict:
    """The grid's zero level set as scan arrays (marching cubes; no colours): what fitting, the
    scale check and the report use when the target is a grid."""
    v, f = sdf.sdf_to_mesh(grid)
    return {"vertices": v, "faces": f, "vertex_colors": None, "texture_image": None, "texture_uvs": None}


def implicit_target(grid: SDFGrid | None = None, vertices=None, faces=None,
                    voxel_size: float = DEFAULT_SDF_VOXEL) -> Target:
    """SNS target of a grid, or of a mesh (V, 3) metres / (F, 3) turned into a grid of
    ``voxel_size`` metres (``core.sdf.mesh_to_sdf``)."""
    if grid is None:
        if not 0.0005 <= voxel_size <= 0.05:
            raise UsageError(f"--sdf-voxel {voxel_size}: use 0.0005-0.05 m (default {DEFAULT_SDF_VOXEL})")
        grid = sdf.mesh_to_sdf(vertices, faces, voxel_size)
    return ImplicitTarget(grid)
