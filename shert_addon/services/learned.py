"""The learned stages as the front ends see them: which completer a setting means, whether
the learned one can run (its weights present; torch is not needed: without it the network
runs in numpy) and why not, and the user's registered results as extra training samples."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.registration.completion import ClassicalCompleter, CompletionSettings

COMPLETION_METHODS = ("biharmonic", "harmonic", "learned")
WEIGHTS_NAME = "completion_unet.pt"
# <package>/assets (an installed extension) first, then the repository's top-level assets/
_LOADED: dict = {}
_ROOTS = [r / "assets" for r in Path(__file__).resolve().parents[1:3]]


def default_weights(name: str = WEIGHTS_NAME) -> Path:
    """The shipped weights file (may not exist)."""
    return next((p / name for p in _ROOTS if (p / name).exists()), _ROOTS[-1] / name)


REFINE_WEIGHTS_NAME = "refinement_unet.pt"
REFINE_RESIDUAL_NAME = "refinement_residual.npz"  # the learned correction on top of smoothing (issue 24)
_REFINERS: dict = {}
WEIGHTS_NAMES = {"completion": WEIGHTS_NAME, "refinement": REFINE_WEIGHTS_NAME}


def learned_unavailable(weights: str | Path | None = None, network: str = "completion") -> str | None:
    """Why the learned ``network`` ("completion" or "refinement") cannot run here (one line),
    or None when it can; ``weights``: its weights file (default: the shipped one)."""
    path = Path(weights) if weights else default_weights(WEIGHTS_NAMES[network])
    if not path.is_file():
        return f"needs the trained weights ({path.name} not found)"
    return None


def make_refiner(weights: str | Path | None = None):
    """The ``LearnedRefiner`` of ``weights`` (default: the shipped refinement_unet.pt), cached
    while the file is unchanged (torch runs it where importable, else numpy); ``WeightsError``
    (ValueError, one line) when the file is missing, corrupt or of another network."""
    from ..core.learned.refinement_net import LearnedRefiner
    from ..core.learned.residual_refine import ResidualRefiner

    path = Path(weights) if weights else default_weights(REFINE_WEIGHTS_NAME)
    key = (str(path.resolve()), path.stat().st_mtime_ns if path.is_file() else None)
    refiner = _REFINERS.get(key)
    if refiner is None:
        refiner = ResidualRefiner(path) if path.suffix == ".npz" else LearnedRefiner(path)
        _REFINERS.clear()
        _REFINERS[key] = refiner
    return refiner


def make_completer(settings: CompletionSettings, weights: str | Path | None = None):
    """The completer for ``settings.method``: ClassicalCompleter for biharmonic / harmonic,
    ``LearnedCompleter`` (rim residual filled harmonically; torch runs its network where
    importable, else numpy) for "learned"; raises ``WeightsError`` (ValueError, one line) when
    it cannot."""
    if settings.method not in COMPLETION_METHODS:
        raise ValueError(f"unknown completion {settings.method!r}: choose from {', '.join(COMPLETION_METHODS)}")
    if settings.method != "learned":
        return ClassicalCompleter(settings)
    from ..core.learned.completion_net import LearnedCompleter

    path = Path(weights) if weights else default_weights()
    own = CompletionSettings("harmonic", settings.dilate_rings, tuple(settings.replace), settings.blend_rings)
    key = (str(path.resolve()), path.stat().st_mtime_ns if path.is_file() else None)
    completer = _LOADED.get(key)
    if completer is None:
        completer = LearnedCompleter(path, own)
        _LOADED.clear()
        _LOADED[key] = completer  # the network and its UV rasters are reused by the next run
    completer.settings = own
    return completer


def completer_name(completer) -> str:
    """What report.json says ran: "learned" or the classical method."""
    if getattr(completer, "name", None) == "learned":
        return "learned"
    settings = getattr(completer, "settings", None)
    return getattr(settings, "method", type(completer).__name__)


def result_samples(folder: str | Path, subtemplate, resolution: int) -> list[dict]:
    """Training samples from the user's registered results in ``folder`` (``*.blend``, ``*.glb``):
    each result of this body's sub-template (custom property ``shert_shape``, attribute or
    vertex group ``SHERT holes``) becomes ``uvmaps.completion_channels`` maps: its rest-pose
    offset from the template along the template normal, in the star pose; its SNS holes stay
    holes. Raises ValueError when the folder holds none."""
    from ..blender import io, mesh
    from ..blender.result import hole_mask
    from ..blender.scene_query import meshes_with, open_result_file
    from ..core.learned.uvmaps import UVSampler, completion_channels
    from ..core.mesh_ops import vertex_normals

    folder = Path(folder)
    files = sorted([*folder.glob("*.blend"), *folder.glob("*.glb")]) if folder.is_dir() else []
    if not files:
        raise ValueError(f"{folder}: no .blend or .glb results to train on")
    st = subtemplate
    sampler = UVSampler(st.faces, st.corner_uvs, st.n_vertices, resolution)
    samples = []
    for path in files:
        io.reset_scene()
        open_result_file(path)
        for obj in meshes_with(st.n_vertices):
            shape = obj.get("shert_shape")
            if shape is None and obj.parent is not None:
                shape = obj.parent.get("shert_shape")
            if shape is None:
                continue
            shape = np.asarray(shape, np.float64)
            if shape.shape != (len(st.body.shape_names),):
                continue
            holes = hole_mask(obj, st.n_vertices)
            rest = mesh.mesh_arrays(obj, world=False)["vertices"].astype(np.float64)
            template = st.rest_vertices(shape)
            normals = vertex_normals(template, st.faces)
            d = np.einsum("ij,ij->i", rest - template, normals)
            star = st.pose(shape, st.body.star_pose(shape)).vertices
            samples.append(completion_channels(sampler, star, vertex_normals(star, st.faces), d, ~holes))
    io.reset_scene()
    if not samples:
        raise ValueError(f"{folder}: no SHERT results of the {st.body.name} body (with shert_shape) in "
                         f"{len(files)} file(s)")
    return samples
