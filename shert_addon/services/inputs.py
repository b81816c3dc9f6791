"""Inputs other than a plain scan mesh: SDF grids and meshes registered as SDFs (the target
SNS casts onto), and ECON / ICON output folders (mesh + SMPL-X parameters, no fitting). The scan arrays still drive fitting, the scale check, texture and the
report; only the target changes."""
from __future__ import annotations

from pathlib import Path

from ..core.inputs import econ, sdf
from ..core.body import BodyModel
from ..core.inputs.params import BodyParams, body_params_from_mapping
from ..core.inputs.scan import ScanData
from ..core.inputs.scan_checks import ScanFrame, check_mesh
from ..core.registration.targets import ImplicitTarget, SDFGrid, Target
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


def read_reconstruction(folder: str | Path, body: BodyModel, name: str | None = None
                        ) -> tuple[ScanData, BodyParams, econ.ReconstructionFiles]:
    """An ECON / ICON output folder (``core.econ``) as a scan in the body's frame with its given
    SMPL-X parameters. ``body`` must be the SMPL-X model they were made with."""
    from ..blender.io import import_mesh_file

    if body.name != "smplx":
        raise UsageError("ECON / ICON results are SMPL-X: pass --body smplx --smplx-model <your SMPL-X folder>")
    files = econ.find_reconstruction(folder, name)
    data = econ.read_params_file(files.params)
    params = body_params_from_mapping(econ.smplx_mapping(data, files.kind), body)
    posed = body.pose(params.shape, params.pose).vertices
    raw = import_mesh_file(files.mesh, with_texture=True)
    check_mesh(raw["vertices"], raw["faces"], files.mesh.name)
    body_mesh = econ.read_obj_vertices(files.body_mesh) if files.body_mesh is not None else None
    v, f, note = econ.to_body_frame(raw["vertices"], raw["faces"], posed, body_mesh, data, files.kind)
    return ScanData.from_arrays({**raw, "vertices": v, "faces": f}, ScanFrame(notes=[note])), params, files
