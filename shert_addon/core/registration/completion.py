"""Completion of SNS holes: fill the scalar normal displacement where sampling failed.

The classical completer solves a smooth interpolation on the mesh with the known
vertices fixed (harmonic: L d = 0; biharmonic: L^2 d = 0, L the graph Laplacian),
optionally after dilating the hole mask (the rim of a hole is unreliable), and can
replace face / hands / feet by the template (displacement 0) with a smooth
transition. A learned completer (a network in UV space, ``learned.completion_net``)
implements the same ``Completer`` protocol and plugs in unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..mesh_ops import dilate_vertex_mask, face_geometry_columns, folded_pairs, grow_vertex_set, stretched_faces, uniform_laplacian, vertex_adjacency
from .sparse_solve import solve_spd

REPLACEABLE_PARTS = {"face": ("face",), "hands": ("hand.L", "hand.R"), "feet": ("foot.L", "foot.R"),
                     **{p: (p,) for p in ("hand.L", "hand.R", "foot.L", "foot.R", "head")}}


@dataclass
class CompletionSettings:
    """method: "biharmonic" or "harmonic" (or "learned": ``services.learned.make_completer``
    builds the network completer); dilate_rings: grow the hole mask by this many vertex
    rings; replace: parts taken from the template ("face", "hands", "feet"; "auto": each of
    hands, feet, face and head decided on the SNS evidence, ``parts.decide_parts``, besides
    any listed); blend_rings:
    rings of free vertices between a replaced part and the scan data; weights: the learned
    completer's weights file (None: the shipped one)."""

    method: str = "biharmonic"
    dilate_rings: int = 2
    replace: tuple[str, ...] = ("auto",)
    blend_rings: int = 3
    weights: str | None = None


@dataclass
class CompletionInput:
    """What a completer sees (all in the sub-template's topology, N vertices, M faces).

    faces (M, 3); corner_uvs (M, 3, 2); star_vertices / star_normals (N, 3): the canonical
    star-pose template; displacement (N,) metres along the normal, valid where ``known``;
    known (N,) bool; vertex_part (N,) int8 into part_labels; optional precomputed
    laplacian / adjacency (N, N) sparse; replace: the parts taken from the template in this
    call (part labels or groups), decided by the registration (None: the settings' list).
    """

    faces: np.ndarray
    corner_uvs: np.ndarray
    star_vertices: np.ndarray
    star_normals: np.ndarray
    displacement: np.ndarray
    known: np.ndarray
    vertex_part: np.ndarray
    part_labels: list[str] = field(default_factory=list)
    laplacian: sp.csr_matrix | None = None
    adjacency: sp.csr_matrix | None = None
    replace: tuple[str, ...] | None = None

    def parts_to_replace(self, settings: "CompletionSettings") -> tuple[str, ...]:
        """The parts a completer takes from the template: ``replace`` when the registration
        decided them, else the settings' list ("auto" alone: none)."""
        return tuple(self.replace if self.replace is not None else settings.replace)

    def operators(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """(Laplacian, adjacency), computed here when not given."""
        n = len(self.displacement)
        adjacency = self.adjacency if self.adjacency is not None else vertex_adjacency(self.faces, n)
        laplacian = self.laplacian if self.laplacian is not None else uniform_laplacian(self.faces, n, adjacency)
        return laplacian, adjacency


class Completer(Protocol):
    def complete(self, data: CompletionInput) -> np.ndarray:
        """(N,) completed displacement; known vertices keep theirs unless replaced."""


def part_mask(vertex_part: np.ndarray, part_labels: list[str], replace: tuple[str, ...]) -> np.ndarray:
    """(N,) True on the vertices of the parts named in ``replace`` (groups or part labels;
    "auto" names none)."""
    replace = tuple(g for g in replace if g != "auto")
    ids = [part_labels.index(p) for group in replace for p in REPLACEABLE_PARTS.get(group, (group,)) if p in part_labels]
    unknown = [g for g in replace if g not in REPLACEABLE_PARTS]
    if unknown:
        raise ValueError(f"unknown part(s) to replace: {unknown}; choose from {sorted(REPLACEABLE_PARTS)}")
    return np.isin(vertex_part, ids)


def smooth_fill(laplacian: sp.csr_matrix, values: np.ndarray, fixed: np.ndarray, order: int = 2) -> np.ndarray:
    """Solve L^order x = 0 on the free vertices with x = values on ``fixed`` (N,) bool.

    Free vertices in a connected component with no fixed vertex get 0.
    """
    free = ~fixed
    x = np.where(fixed, values, 0.0).astype(np.float64)
    if not free.any():
        return x
    # the free rows of L^order only: L[free] @ L holds the same entries as those rows of L @ L
    # (each row is summed alone) for a fraction of the product (23k of 194k rows here)
    lap_rows = laplacian[free]
    rows = lap_rows if order == 1 else (lap_rows @ laplacian).tocsr()
    a = rows[:, free].tocsc()
    rhs = -(rows @ x)  # x is 0 on the free vertices: the fixed columns only, without slicing them out
    # components of free vertices with no fixed neighbour make ``a`` singular: pin them to 0
    n_comp, labels = connected_components(lap_rows[:, free], directed=False)
    touches = np.zeros(n_comp, dtype=bool)
    boundary = (abs(lap_rows) @ fixed.astype(np.float64)) > 0
    touches[labels[boundary]] = True
    isolated = ~touches[labels]
    if isolated.any():
        a = a + sp.diags(isolated.astype(np.float64)).tocsc()
        rhs[isolated] = 0.0
    # symmetric positive definite (every component pinned): LDL^T, or SuperLU without pivoting
    x[free] = solve_spd(a, rhs, symmetric_superlu=order != 1)
    return x


def fill_constraints(data: CompletionInput, settings: CompletionSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values (N,), fixed (N,) bool, replaced parts (N,) bool) of the classical fill: the
    known vertices less ``dilate_rings`` rings at the holes' rims; a replaced part is the
    template (d = 0) and a band of ``blend_rings`` around it blends freely."""
    _, adj = data.operators()
    known = data.known & ~dilate_vertex_mask(~data.known, adj, settings.dilate_rings)
    values = np.where(known, data.displacement, 0.0)
    parts = np.zeros(len(values), bool)
    replace = data.parts_to_replace(settings)
    if replace:
        parts = part_mask(data.vertex_part, data.part_labels, replace)
        band = dilate_vertex_mask(parts, adj, settings.blend_rings) & ~parts
        known = (known & ~band) | parts
        values = np.where(parts, 0.0, values)
    return values, known, parts


class ClassicalCompleter:
    """Harmonic / biharmonic hole filling with optional template replacement of parts."""

    def __init__(self, settings: CompletionSettings | None = None):
        self.settings = settings or CompletionSettings()

    def complete(self, data: CompletionInput) -> np.ndarray:
        """(N,) completed displacement; known vertices keep theirs unless dilated away or replaced."""
        s = self.settings
        if s.method not in ("biharmonic", "harmonic"):
            raise ValueError(f"unknown completion method {s.method!r}: use 'biharmonic' or 'harmonic'")
        lap, _ = data.operators()
        values, known, _ = fill_constraints(data, s)
        return smooth_fill(lap, values, known, 2 if s.method == "biharmonic" else 1)


def repair_shards(displacement: np.ndarray, posed_vertices: np.ndarray, normals: np.ndarray,
                  faces_t: np.ndarray, pairs: np.ndarray, template_longest_sq: np.ndarray,
                  template_pair_cos: np.ndarray, laplacian: sp.csr_matrix, adjacency: sp.csr_matrix,
                  max_stretch: float = 3.0, rounds: int = 8, shrink: float = 0.5,
                  movable: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Send the shards of ``posed_vertices + d * normals`` back to completion.

    Shards are the faces ``mesh_ops.shard_mask`` flags against the posed template's geometry
    (``template_longest_sq`` (M,), ``template_pair_cos`` (P,) over ``pairs`` (P, 2); faces
    ``faces_t`` (3, M)). First the vertices of the shards and two rings around them are filled
    again, biharmonically, from the displacement around them: a step between a sampled patch
    and its neighbour becomes a slope, a crumpled patch a smooth one. A shard that a smooth
    fill cannot mend (a thin part, an ear under a hood, the inside of an elbow under a baggy
    sleeve: pushed out along diverging normals until they cross) then, each later round, has
    its displacement scaled toward the template by ``shrink`` under a smooth bump (a
    biharmonic fill from 1 on the shards to 0 three rings out: no step, so no new shard beside
    it). Each round re-tests only the faces it changed. ``movable`` (N,) bool limits which
    vertices may change (None: all). Returns the displacement (N,) and the number of shard
    faces left.
    """
    d = np.asarray(displacement, np.float64).copy()
    allowed = np.ones(len(d), bool) if movable is None else np.asarray(movable, bool)
    verts = posed_vertices + d[:, None] * normals
    with np.errstate(invalid="ignore"):
        n, sq = face_geometry_columns(verts, faces_t)
        stretch = stretched_faces(template_longest_sq, sq, max_stretch)
        fold = folded_pairs(template_pair_cos, n, pairs)
    # every later step works on index sets (the shards, their rings, the faces and pairs they
    # touch), not on whole-mesh masks: a round costs what it changes
    pair_a, pair_b = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    for round_ in range(rounds + 1):
        bad = np.union1d(np.flatnonzero(stretch), pairs[np.flatnonzero(fold)].ravel())
        if not bad.size or round_ == rounds:
            break
        on = np.unique(faces_t[:, bad])
        on = on[allowed[on]]
        if not on.size:
            break
        region = grow_vertex_set(on, adjacency, 2 if round_ == 0 else 3)
        region = region[allowed[region]]
        in_region = np.zeros(len(d), bool)
        in_region[region] = True
        if round_ == 0:
            d = smooth_fill(laplacian, d, ~in_region)
        else:
            is_on = np.zeros(len(d), bool)
            is_on[on] = True
            bump = np.clip(smooth_fill(laplacian, is_on.astype(np.float64), ~(in_region & ~is_on)), 0.0, 1.0)
            d[region] *= 1.0 - (1.0 - shrink) * bump[region]
        # only faces with a changed vertex, and the pairs they are in, can change state
        changed = in_region[faces_t[0]] | in_region[faces_t[1]] | in_region[faces_t[2]]
        near = np.flatnonzero(changed[pair_a] | changed[pair_b])
        sub = np.union1d(np.flatnonzero(changed), pairs[near].ravel())
        verts[region] = posed_vertices[region] + d[region, None] * normals[region]
        with np.errstate(invalid="ignore"):
            n, sq = face_geometry_columns(verts, np.ascontiguousarray(faces_t[:, sub]))
            stretch[sub] = stretched_faces(template_longest_sq[sub], sq, max_stretch)
            fold[near] = folded_pairs(template_pair_cos[near], n, np.searchsorted(sub, pairs[near]))
    return d, int(len(bad))
