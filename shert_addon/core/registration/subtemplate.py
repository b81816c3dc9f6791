"""The sub-template: a body model's mesh subdivided twice by midpoints, with
skinning weights, UVs and part labels carried over. Cached on disk."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ..body.base import BodyModel, Pose, PosedBody
from ..cache import cache_dir, load_arrays, save_arrays
from ..body import lbs
from ..mesh_ops import uniform_laplacian, unique_edges, vertex_adjacency, vertex_normals
from .subdivision import Subdivision, subdivide, subdivide_skin_weights

CACHE_VERSION = 3  # 3: face pairs cached too


@dataclass
class SubTemplate:
    """A subdivided body template.

    faces (M, 3) int32, corner_uvs (M, 3, 2) float32, interpolation (N, N0) sparse,
    skin_indices / skin_weights (N, K), vertex_part (N,) int8; edges (E, 2) and face_edges
    (M, 3) as from mesh_ops.unique_edges. The first N0 vertices are the base mesh's, in order.
    """

    body: BodyModel
    subdivision: Subdivision
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    vertex_part: np.ndarray
    edges: np.ndarray = field(repr=False)
    face_edges: np.ndarray = field(repr=False)
    face_pairs: np.ndarray | None = field(default=None, repr=False)  # (P, 2) edge-neighbour faces, if cached

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(N, N) vertex adjacency."""
        return vertex_adjacency(self.faces, self.n_vertices, self.edges)

    @cached_property
    def laplacian(self) -> sp.csr_matrix:
        """(N, N) uniform graph Laplacian."""
        return uniform_laplacian(self.faces, self.n_vertices, self.adjacency)

    @cached_property
    def face_adjacency(self):
        """``sns.FaceAdjacency`` of the faces (edge neighbours; topology only, so built once)."""
        from .sns import FaceAdjacency

        return FaceAdjacency(self.faces, self.face_edges, pairs=self.face_pairs)

    @property
    def faces(self) -> np.ndarray:
        return self.subdivision.faces

    @property
    def corner_uvs(self) -> np.ndarray:
        return self.subdivision.corner_uvs

    @property
    def n_vertices(self) -> int:
        return self.subdivision.n_vertices

    def rest_vertices(self, shape: np.ndarray) -> np.ndarray:
        """(N, 3) subdivided rest vertices for shape (S,)."""
        return self.subdivision.apply(self.body.rest_vertices(shape))

    def pose(self, shape: np.ndarray, pose: Pose, rest_vertices: np.ndarray | None = None) -> PosedBody:
        """LBS of the sub-template (or of ``rest_vertices`` (N, 3) in its topology)."""
        rest = self.rest_vertices(shape) if rest_vertices is None else rest_vertices
        frames, world, skinning = self.skinning(shape, pose)
        verts = lbs.skin_vertices(rest, self.skin_indices, self.skin_weights, skinning)
        return PosedBody(verts, world, skinning, rest, frames)

    def skinning(self, shape: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rest frames, world transforms, skinning transforms) of the joints: ``pose``'s
        without posing a vertex (what unskinning a result needs)."""
        frames = self.body.rest_frames(shape)
        world, skinning = lbs.forward_kinematics(frames, self.body.parents, pose.matrices(), pose.translation)
        return frames, world, skinning

    def unpose(self, vertices: np.ndarray, shape: np.ndarray, pose: Pose) -> np.ndarray:
        """(N, 3) rest positions of posed ``vertices`` (N, 3) in this topology: LBS inverted
        with ``pose``'s skinning transforms (no vertex of the template posed)."""
        return lbs.unskin_vertices(vertices, self.skin_indices, self.skin_weights, self.skinning(shape, pose)[2])

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        return vertex_normals(vertices, self.faces)

    def level_of_detail(self, vertices: np.ndarray, levels_down: int) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and faces of the mesh ``levels_down`` (1 or 2) subdivision levels coarser:
        because vertex order is preserved, it is a prefix of ``vertices`` (N, 3)."""
        if levels_down == self.subdivision.levels:
            return vertices[: self.body.n_vertices], self.body.faces
        sub = subdivide(self.body.faces, self.body.n_vertices, None, self.subdivision.levels - levels_down)
        return vertices[: sub.n_vertices], sub.faces


def _key(body: BodyModel, levels: int) -> str:
    h = hashlib.sha1(f"v{CACHE_VERSION}:{body.name}:{levels}".encode())
    for arr in (body.faces, body.corner_uvs, body.skin_indices, body.skin_weights, body.vertex_part):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:20]


def _subdivide_parts(sub: Subdivision, part: np.ndarray) -> np.ndarray:
    """A new vertex keeps a part label when all the base vertices it averages share it."""
    p = sub.interpolation.tocoo()
    labels = part[p.col].astype(np.int64)
    lo = np.full(sub.n_vertices, 127, dtype=np.int64)
    hi = np.full(sub.n_vertices, -1, dtype=np.int64)
    np.minimum.at(lo, p.row, labels)
    np.maximum.at(hi, p.row, labels)
    return np.where(lo == hi, lo, 0).astype(np.int8)


def build_subtemplate(body: BodyModel, levels: int = 2, use_cache: bool = True) -> SubTemplate:
    """Subdivide ``body`` ``levels`` times (cached under ``cache_dir()``)."""
    path = cache_dir() / f"subtemplate_{_key(body, levels)}.npz"
    z = load_arrays(path) if use_cache else None
    if z is not None:
        interp = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=tuple(z["shape"]))
        sub = Subdivision(z["faces"], z["uvs"], interp, levels)
        return SubTemplate(body, sub, z["skin_indices"], z["skin_weights"], z["vertex_part"], z["edges"],
                           z["face_edges"], z.get("face_pairs"))
    sub = subdivide(body.faces, body.n_vertices, body.corner_uvs, levels)
    skin_i, skin_w = subdivide_skin_weights(sub, body.skin_indices, body.skin_weights, body.n_bones)
    part = _subdivide_parts(sub, body.vertex_part)
    edges, face_edges = unique_edges(sub.faces)
    result = SubTemplate(body, sub, skin_i, skin_w, part, edges.astype(np.int32), face_edges.astype(np.int32))
    result.face_pairs = result.face_adjacency.pairs
    if use_cache:
        m = sub.interpolation
        save_arrays(path, faces=sub.faces, uvs=sub.corner_uvs, data=m.data, indices=m.indices, indptr=m.indptr,
                    shape=np.asarray(m.shape), skin_indices=skin_i, skin_weights=skin_w, vertex_part=part,
                    edges=result.edges, face_edges=result.face_edges, face_pairs=result.face_pairs)
    return result
