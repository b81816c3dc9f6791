"""Small array functions on triangle meshes.

Conventions: vertices ``V`` are float arrays (N, 3) in metres, faces ``F`` are
int arrays (M, 3) of vertex indices, counter-clockwise seen from outside.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(M, 3) face normals; unnormalised they are twice the face area long."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    if normalize:
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) triangle areas."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces, normalize=False), axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) area-weighted unit vertex normals (zero for unreferenced vertices)."""
    fn = face_normals(vertices, faces, normalize=False)
    n = len(vertices)
    idx = faces.ravel()
    out = np.empty((n, 3), dtype=np.float64)
    for c in range(3):
        out[:, c] = np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=n)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.maximum(length, 1e-20)).astype(vertices.dtype, copy=False)


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) lengths of edges (v1-v2, v2-v0, v0-v1), i.e. opposite each corner."""
    v = vertices[faces]
    return np.stack(
        [np.linalg.norm(v[:, 1] - v[:, 2], axis=1),
         np.linalg.norm(v[:, 2] - v[:, 0], axis=1),
         np.linalg.norm(v[:, 0] - v[:, 1], axis=1)], axis=1)


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of a triangle mesh.

    Returns ``edges`` (E, 2) sorted pairs (lowest index first), ordered by first
    appearance in ``faces`` (face-major, then corner edges (0,1), (1,2), (2,0)),
    and ``face_edges`` (M, 3): the index of edge (c, c+1) of each face.
    """
    corners = np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=1).reshape(-1, 2)
    pairs = np.sort(corners, axis=1)
    n = int(faces.max()) + 1 if faces.size else 0
    keys = pairs[:, 0].astype(np.int64) * n + pairs[:, 1]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    # renumber edges by first appearance so the order is stable and face-major
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    edges = pairs[first[order]]
    return edges, rank[inverse].reshape(-1, 3)


def vertex_adjacency(faces: np.ndarray, n_vertices: int, edges: np.ndarray | None = None) -> sp.csr_matrix:
    """(N, N) symmetric 0/1 vertex adjacency matrix (pass ``edges`` from unique_edges to reuse them)."""
    if edges is None:
        edges, _ = unique_edges(faces)
    data = np.ones(2 * len(edges))
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((data, (rows, cols)), shape=(n_vertices, n_vertices))


def uniform_laplacian(faces: np.ndarray, n_vertices: int, adjacency: sp.csr_matrix | None = None) -> sp.csr_matrix:
    """(N, N) graph Laplacian L = D - A (positive semi-definite)."""
    if adjacency is None:
        adjacency = vertex_adjacency(faces, n_vertices)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (sp.diags(degree) - adjacency).tocsr()


def face_components(faces: np.ndarray) -> np.ndarray:
    """(M,) label of the edge-connected component of each face."""
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    _, face_edges = unique_edges(faces)
    e = face_edges.ravel()
    f = np.repeat(np.arange(m), 3)
    incidence = sp.csr_matrix((np.ones_like(e), (f, e)), shape=(m, int(e.max()) + 1))
    face_graph = incidence @ incidence.T
    _, labels = connected_components(face_graph, directed=False)
    return labels


def vertex_mask_from_faces(faces: np.ndarray, face_mask: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) True where a vertex belongs to at least one face with ``face_mask``."""
    used = np.zeros(n_vertices, dtype=bool)
    used[faces[face_mask].ravel()] = True
    return used


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-face quality G = 2*sqrt(3)*area / (semi-perimeter * longest edge) (1 = equilateral)
    and smallest interior angle in degrees. Both (M,)."""
    lengths = edge_lengths(vertices, faces)
    area = face_areas(vertices, faces)
    semi = 0.5 * lengths.sum(axis=1)
    longest = lengths.max(axis=1)
    g = 2.0 * np.sqrt(3.0) * area / np.maximum(semi * longest, 1e-30)
    a, b, c = lengths[:, 0], lengths[:, 1], lengths[:, 2]
    # angle opposite each edge via the law of cosines
    cos = np.stack([(b**2 + c**2 - a**2) / np.maximum(2 * b * c, 1e-30),
                    (c**2 + a**2 - b**2) / np.maximum(2 * c * a, 1e-30),
                    (a**2 + b**2 - c**2) / np.maximum(2 * a * b, 1e-30)], axis=1)
    min_angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min(axis=1)
    return g, min_angle


def dilate_vertex_mask(mask: np.ndarray, adjacency: sp.csr_matrix, rings: int) -> np.ndarray:
    """(N,) bool vertex mask grown by ``rings`` edge rings over the (N, N) vertex adjacency."""
    out = np.asarray(mask, bool).copy()
    for _ in range(rings):
        out = out | (adjacency @ out.astype(np.float32) > 0)
    return out
