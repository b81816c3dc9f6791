"""Small array functions on triangle meshes.

Conventions: vertices ``V`` are float arrays (N, 3) in metres, faces ``F`` are
int arrays (M, 3) of vertex indices, counter-clockwise seen from outside.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def _face_normal_columns(vertices: np.ndarray, faces: np.ndarray) -> tuple:
    """The components (x, y, z) of the unnormalised face normals, each (M,), in the
    vertices' dtype: np.cross(v1 - v0, v2 - v0) operation for operation (the same bits),
    from coordinate columns gathered contiguously (no (M, 3) strided temporaries: ~3x
    cheaper)."""
    vt = np.ascontiguousarray(np.asarray(vertices).T)
    f = np.asarray(faces)
    p = [[vt[k][np.ascontiguousarray(f[:, i])] for k in range(3)] for i in range(3)]  # corner i, coordinate k
    a = [p[1][k] - p[0][k] for k in range(3)]
    b = [p[2][k] - p[0][k] for k in range(3)]
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(M, 3) face normals; unnormalised they are twice the face area long."""
    n = np.stack(_face_normal_columns(vertices, faces), axis=1)
    if normalize:
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) triangle areas (np.linalg.norm's operations on the normal's columns: the same bits)."""
    x, y, z = _face_normal_columns(vertices, faces)
    return 0.5 * np.sqrt(x * x + y * y + z * z)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) a third of the area of the faces around each vertex (m^2)."""
    third = np.repeat(face_areas(vertices, faces) / 3.0, 3)
    return np.bincount(np.asarray(faces).ravel(), weights=third, minlength=len(vertices))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) area-weighted unit vertex normals (zero for unreferenced vertices)."""
    fn = _face_normal_columns(vertices, faces)
    n = len(vertices)
    idx = faces.ravel()
    # by coordinate column (np.linalg.norm's operations, so the same bits; no (N, 3) strided passes)
    cols = [np.bincount(idx, weights=np.repeat(fn[c], 3), minlength=n) for c in range(3)]
    length = np.maximum(np.sqrt(cols[0] * cols[0] + cols[1] * cols[1] + cols[2] * cols[2]), 1e-20)
    out = np.empty((n, 3), dtype=vertices.dtype)
    for c in range(3):
        out[:, c] = cols[c] / length
    return out


def _edge_length_columns(vertices: np.ndarray, faces: np.ndarray) -> list:
    """[(M,) lengths of edges v1-v2, v2-v0, v0-v1]: ``np.linalg.norm``'s operations on
    contiguous coordinate columns (the same bits, ~3x cheaper than (M, 3) strided passes)."""
    vt = np.ascontiguousarray(np.asarray(vertices).T)
    f = np.asarray(faces)
    p = [[vt[k][np.ascontiguousarray(f[:, i])] for k in range(3)] for i in range(3)]  # corner i, coordinate k
    out = []
    for i, j in ((1, 2), (2, 0), (0, 1)):
        d = [p[i][k] - p[j][k] for k in range(3)]
        out.append(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
    return out


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) lengths of edges (v1-v2, v2-v0, v0-v1), i.e. opposite each corner."""
    return np.stack(_edge_length_columns(vertices, faces), axis=1)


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


def laplacian_smooth(values: np.ndarray, adjacency: sp.csr_matrix, iterations: int, step: float = 0.5
                     ) -> np.ndarray:
    """(N, ...) float64 ``values`` after ``iterations`` explicit uniform-Laplacian steps
    v <- v + step (mean of the neighbours - v); ``adjacency`` (N, N) sparse 0/1
    (``vertex_adjacency``). A vertex without neighbours keeps its value."""
    v = np.asarray(values, np.float64).copy()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    lonely = np.flatnonzero(degree == 0)
    degree = np.maximum(degree, 1.0).reshape((-1,) + (1,) * (v.ndim - 1))
    for _ in range(int(iterations)):
        change = (adjacency @ v) / degree - v
        change[lonely] = 0.0
        v += step * change
    return v


def face_components(faces: np.ndarray) -> np.ndarray:
    """(M,) label of the edge-connected component of each face, numbered in order of each
    component's first face (scipy's ``connected_components`` numbering: a label depends on
    the partition alone). Faces on one edge are chained in the order of one sort of the
    corner edges' keys: the same partition as the face-edge incidence graph, without it."""
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces)
    m = len(f)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    start, end = f.ravel().astype(np.int64), f[:, [1, 2, 0]].ravel().astype(np.int64)
    key = np.minimum(start, end)
    key *= int(f.max()) + 1
    key += np.maximum(start, end)
    del start, end
    order = np.argsort(key)
    key = key[order]
    same = np.flatnonzero(key[1:] == key[:-1])
    del key
    a, b = order[same] // 3, order[same + 1] // 3
    graph = sp.coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(m, m))
    _, labels = connected_components(graph, directed=False)
    return labels


def vertex_mask_from_faces(faces: np.ndarray, face_mask: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) True where a vertex belongs to at least one face with ``face_mask``."""
    used = np.zeros(n_vertices, dtype=bool)
    used[faces[face_mask].ravel()] = True
    return used


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-face quality G = 2*sqrt(3)*area / (semi-perimeter * longest edge) (1 = equilateral)
    and smallest interior angle in degrees. Both (M,). By coordinate column: the same
    operations in the same order as on (M, 3) arrays (the same bits); the smallest angle is
    the arccos of the largest cosine (arccos decreases), one arccos a face instead of three."""
    a, b, c = _edge_length_columns(vertices, faces)
    n = _face_normal_columns(vertices, faces)
    area = 0.5 * np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    semi = 0.5 * (a + b + c)
    longest = np.maximum(np.maximum(a, b), c)
    g = 2.0 * np.sqrt(3.0) * area / np.maximum(semi * longest, 1e-30)
    # angle opposite each edge via the law of cosines
    cos = np.maximum(np.maximum((b**2 + c**2 - a**2) / np.maximum(2 * b * c, 1e-30),
                                (c**2 + a**2 - b**2) / np.maximum(2 * c * a, 1e-30)),
                     (a**2 + b**2 - c**2) / np.maximum(2 * a * b, 1e-30))
    min_angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return g, min_angle


def dilate_vertex_mask(mask: np.ndarray, adjacency: sp.csr_matrix, rings: int) -> np.ndarray:
    """(N,) bool vertex mask grown by ``rings`` edge rings over the (N, N) vertex adjacency."""
    out = np.asarray(mask, bool).copy()
    for _ in range(rings):
        out = out | (adjacency @ out.astype(np.float32) > 0)
    return out


def grow_vertex_set(vertices: np.ndarray, adjacency: sp.csr_matrix, rings: int) -> np.ndarray:
    """Sorted (K,) indices of the vertex set ``vertices`` (int indices) grown by ``rings``
    edge rings over the (N, N) vertex adjacency: ``dilate_vertex_mask`` for a small set, at
    the cost of the set's rows instead of the whole mesh's."""
    adjacency = adjacency.tocsr()  # row slices below (no copy when it is CSR already)
    out = np.unique(np.asarray(vertices, np.int64))
    front = out
    for _ in range(rings):
        if not front.size:
            break
        rows = adjacency[front]
        near = np.unique(rows.indices[rows.data != 0])
        front = np.setdiff1d(near, out, assume_unique=True)
        out = np.union1d(out, front)
    return out


def face_pairs(faces: np.ndarray, face_edges: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) int32 pairs of faces sharing an edge (a non-manifold edge chains its faces).
    ``face_edges`` (M, 3) from ``unique_edges`` is reused when given."""
    if face_edges is None:
        _, face_edges = unique_edges(np.asarray(faces))
    e = np.asarray(face_edges).ravel()
    f = np.repeat(np.arange(len(face_edges), dtype=np.int32), 3)
    order = np.argsort(e, kind="stable")
    e, f = e[order], f[order]
    same = e[1:] == e[:-1]
    return np.stack([f[:-1][same], f[1:][same]], axis=1)


def face_geometry_columns(vertices: np.ndarray, faces_t: np.ndarray):
    """Per-face geometry from vertices (N, 3) and transposed faces (3, M), as coordinate
    columns (about 2x faster than (M, 3) gathers and np.cross): the unnormalised normal
    components (nx, ny, nz) (length = twice the area) and the squared edge lengths
    (|v1-v0|^2, |v2-v1|^2, |v0-v2|^2), each (M,) float32."""
    vt = np.ascontiguousarray(np.asarray(vertices, np.float32).T)
    c = [[np.take(vt[k], faces_t[i]) for k in range(3)] for i in range(3)]
    e0 = [c[1][k] - c[0][k] for k in range(3)]
    e1 = [c[2][k] - c[1][k] for k in range(3)]
    e2 = [c[2][k] - c[0][k] for k in range(3)]
    n = (e0[1] * e2[2] - e0[2] * e2[1],
         e0[2] * e2[0] - e0[0] * e2[2],
         e0[0] * e2[1] - e0[1] * e2[0])
    sq = tuple(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] for e in (e0, e1, e2))
    return n, sq


def unit_columns(n) -> tuple:
    """Unit vectors of (x, y, z) column arrays (zero-length stays NaN-free: 0)."""
    length = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    inv = 1.0 / np.maximum(length, np.float32(1e-30))
    return tuple(c * inv for c in n)


def pair_cosines(unit, pairs: np.ndarray) -> np.ndarray:
    """(P,) cosine between the unit normals (column arrays) of each face pair (P, 2)."""
    a, b = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])  # gathers by contiguous indices
    return unit[0][a] * unit[0][b] + unit[1][a] * unit[1][b] + unit[2][a] * unit[2][b]


def stretched_faces(template_longest_sq: np.ndarray, edges_sq, max_stretch: float = 3.0) -> np.ndarray:
    """(M,) bool: the face's longest edge (``edges_sq``: 3 squared-length columns) above
    ``max_stretch`` x the template face's longest (``template_longest_sq`` (M,))."""
    longest = np.maximum(np.maximum(edges_sq[0], edges_sq[1]), edges_sq[2])
    return longest > np.float32(max_stretch) ** 2 * template_longest_sq


def folded_pairs(template_pair_cos: np.ndarray, normals, pairs: np.ndarray, fold_cos: float = -0.2,
                 fold_margin: float = 0.8) -> np.ndarray:
    """(P,) bool: face pairs (P, 2) whose unit normals' cosine (``normals``: unnormalised
    normal columns) is below ``fold_cos`` and below the template's (``template_pair_cos``
    (P,)) by more than ``fold_margin``."""
    cv = pair_cosines(unit_columns(normals), pairs)
    return (cv < fold_cos) & (cv < template_pair_cos - fold_margin)


def shard_mask(template_longest_sq: np.ndarray, template_pair_cos: np.ndarray, normals, edges_sq,
               pairs: np.ndarray, max_stretch: float = 3.0, fold_cos: float = -0.2,
               fold_margin: float = 0.8) -> np.ndarray:
    """(M,) bool shards from precomputed geometry (see ``distorted_face_mask``): a stretched
    face (``stretched_faces``) or either face of a folded pair (``folded_pairs``)."""
    out = stretched_faces(template_longest_sq, edges_sq, max_stretch)
    fold = folded_pairs(template_pair_cos, normals, pairs, fold_cos, fold_margin)
    out[pairs[fold, 0]] = True
    out[pairs[fold, 1]] = True
    return out


def distorted_face_mask(template_vertices: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                        pairs: np.ndarray, max_stretch: float = 3.0, fold_cos: float = -0.2,
                        fold_margin: float = 0.8) -> np.ndarray:
    """(M,) bool: faces of ``vertices`` (N, 3) that are shards against the same faces of
    ``template_vertices`` (N, 3): the longest edge more than ``max_stretch`` times the
    template face's longest (so template slivers do not count), or a fold against an
    edge neighbour (``pairs`` (P, 2) from ``face_pairs``): the two unit normals' cosine
    below ``fold_cos`` and below the template's by more than ``fold_margin`` (creases the
    template has, between fingers, are not folds). Faces with a NaN vertex are not
    flagged (they are holes already)."""
    ft = np.ascontiguousarray(np.asarray(faces, np.int32).T)
    tn, tsq = face_geometry_columns(template_vertices, ft)
    n, sq = face_geometry_columns(vertices, ft)
    t_longest = np.maximum(np.maximum(tsq[0], tsq[1]), tsq[2])
    with np.errstate(invalid="ignore"):
        return shard_mask(t_longest, pair_cosines(unit_columns(tn), pairs), n, sq, pairs, max_stretch, fold_cos,
                          fold_margin)


_BARY_CHUNK = 1 << 15  # points per chunk: a chunk's ~40 float64 temporaries stay in reused memory


def triangle_barycentrics(points: np.ndarray, tri: np.ndarray, clip: bool = True) -> np.ndarray:
    """(K, 3) float64 barycentric coordinates of points (K, 3) projected into the planes
    of triangles (K, 3, 3) (corner-major). ``clip``: clipped to the triangle (>= 0, sum 1);
    else exact in the plane (may leave [0, 1]). Degenerate triangles give (1/3, 1/3, 1/3)."""
    p, t = np.asarray(points, np.float64), np.asarray(tri, np.float64)
    out = np.empty((len(p), 3))
    for a in range(0, len(p), _BARY_CHUNK):
        b = min(a + _BARY_CHUNK, len(p))
        out[a:b] = barycentrics_of_columns([p[a:b, c] for c in range(3)],
                                           [[t[a:b, i, c] for c in range(3)] for i in range(3)], clip)
    return out


def barycentrics_of_columns(p: list, t: list, clip: bool = True) -> np.ndarray:
    """:func:`triangle_barycentrics` from coordinate columns: p[c] (K,) float64 and
    t[i][c] (K,) float64, corner i, coordinate c (no (K, 3, 3) gather, no strided reads)."""
    t0 = t[0]
    # per coordinate column (no (K, 3) temporaries)
    e1 = [t[1][c] - t0[c] for c in range(3)]
    e2 = [t[2][c] - t0[c] for c in range(3)]
    q = [p[c] - t0[c] for c in range(3)]

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    d11, d12, d22 = dot(e1, e1), dot(e1, e2), dot(e2, e2)
    q1, q2 = dot(q, e1), dot(q, e2)
    det = d11 * d22 - d12 * d12
    ok = det > 1e-30 * np.maximum(d11 * d22, 1e-300)
    det = np.where(ok, det, 1.0)
    b1, b2 = (d22 * q1 - d12 * q2) / det, (d11 * q2 - d12 * q1) / det
    bary = np.empty((len(p[0]), 3))
    bary[:, 0], bary[:, 1], bary[:, 2] = 1.0 - b1 - b2, b1, b2
    if clip:
        np.maximum(bary, 0.0, out=bary)
        bary /= np.maximum(bary[:, 0] + bary[:, 1] + bary[:, 2], 1e-300)[:, None]
    bary[~ok] = 1.0 / 3.0
    return bary
