"""A detected skirt or dress kept as a garment mesh on the body's rig.

The scan's faces inside a ``garments.SkirtBand`` (the hands beside it left out) are cut out,
cleaned to their largest edge-connected piece, skinned with the registered body's weights
(each garment vertex blends the weights of its nearest body vertices, smoothed over the
garment's own edges so the two legs' influences meet without a tear) and unposed by inverse
LBS like the result, so the armature that poses the result poses the garment with it. Pure
numpy / scipy; metres, Z up (the registration's frame)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .. import mesh_ops
from ..body import lbs
from ..body.limbs import limb_mask, vertex_limbs

K_NEAREST = 8  # body vertices blended per garment vertex
POOL_MAX = 50_000  # body vertices the blend draws from at most (evenly thinned)
MAX_INFLUENCES = 4  # bones kept per garment vertex (the heaviest, renormalised)
SMOOTH_STEPS = 8  # explicit smoothing steps of the weights over the garment's edges
MIN_FACES = 50  # a smaller cut-out is not a garment (nothing is kept)
TOP_M = 0.12  # the garment may reach this far above the band's top (the hips) ...
UNEXPLAINED_M = 0.01  # ... where the scan is farther than this from the registered body
HAND_M = 0.04  # scan faces this close to the body's arms and hands are theirs, not the garment's


@dataclass
class GarmentMesh:
    """vertices (G, 3) posed on the scan and rest_vertices (G, 3) unposed (what an object
    bound to the armature stores); faces (F, 3); skin_indices / skin_weights (G, K) int32 /
    float32 (rows sum to 1); colors (G, 4) sRGB 0..1 or None; scan_faces (F,) the scan
    faces it was cut from."""

    vertices: np.ndarray
    rest_vertices: np.ndarray
    faces: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    colors: np.ndarray | None
    scan_faces: np.ndarray

    def posed(self, transforms: np.ndarray) -> np.ndarray:
        """(G, 3) the garment posed by skinning ``transforms`` (J, 4, 4) (core LBS)."""
        return lbs.skin_vertices(self.rest_vertices, self.skin_indices, self.skin_weights, transforms)

    def record(self) -> dict:
        """What report.json says of it."""
        return {"vertices": int(len(self.vertices)), "faces": int(len(self.faces)),
                "colors": self.colors is not None}


def garment_faces(scan_vertices: np.ndarray, scan_faces: np.ndarray, band, body_vertices: np.ndarray,
                  arms: np.ndarray, body_faces: np.ndarray | None = None, margin_cells: int = 2,
                  sampled: np.ndarray | None = None) -> np.ndarray:
    """(T,) bool: scan faces on the garment: centroid inside ``band`` (``SkirtBand.contains``),
    or up to ``TOP_M`` above its top, inside its top outline and more than ``UNEXPLAINED_M``
    from the body (``body_faces`` given: the skirt's part above the hips that the body does not
    sample, e.g. a panel in front of the crotch; with ``sampled`` (N,) bool, also where the
    nearest body vertex is not sampled from the scan: the completed crotch that would show
    above the garment's top edge); and nearest a body vertex
    (``body_vertices`` (N, 3), posed on the scan) that is not on an arm or hand (``arms`` (N,)
    bool) within ``HAND_M``: a hand on the hip stays the body's, a wide skirt beside it does not."""
    centroids = np.asarray(scan_vertices, np.float64)[scan_faces].mean(axis=1)
    on = band.contains(centroids, margin_cells)
    tree = cKDTree(body_vertices)
    if body_faces is not None:  # distances to the body's vertices (a sub-template's: ~5 mm apart)
        z = centroids[:, 2]
        above = np.flatnonzero((z > band.z_top) & (z <= band.z_top + TOP_M))
        under = np.c_[centroids[above, :2], np.full(len(above), band.z_top - 1e-3)]
        above = above[band.contains(under, margin_cells + 2)]
        if len(above):
            dist, nearest = tree.query(centroids[above])
            unexplained = dist > UNEXPLAINED_M
            if sampled is not None:
                unexplained |= ~np.asarray(sampled, bool)[nearest]
            on[above[unexplained]] = True
    if on.any():
        dist, nearest = tree.query(centroids[on], distance_upper_bound=HAND_M)  # farther: inf, index N
        near = np.isfinite(dist)
        on[np.flatnonzero(on)[near][arms[nearest[near]]]] = False
    return on


def largest_piece(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(T,) bool: the largest edge-connected piece of the faces ``mask`` selects."""
    idx = np.flatnonzero(mask)
    out = np.zeros(len(faces), bool)
    if len(idx) == 0:
        return out
    labels = mesh_ops.face_components(faces[idx])
    out[idx[labels == np.argmax(np.bincount(labels))]] = True
    return out


def blended_skin(points: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray, skin_indices: np.ndarray,
                 skin_weights: np.ndarray, n_bones: int, usable: np.ndarray | None = None,
                 k: int = K_NEAREST, steps: int = SMOOTH_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights of ``points`` (G, 3) (a mesh with ``faces`` (F, 3)) from a body's
    (``body_vertices`` (N, 3) in the same pose, weights (N, K) over ``n_bones``): the
    inverse-distance blend of the ``k`` nearest ``usable`` (N,) bool body vertices, smoothed
    ``steps`` times over the mesh's edges, the ``MAX_INFLUENCES`` heaviest bones kept.
    Returns (G, MAX_INFLUENCES) int32 indices and float32 weights summing to 1."""
    pool = np.flatnonzero(np.ones(len(body_vertices), bool) if usable is None else usable)
    pool = pool[::max(1, len(pool) // POOL_MAX)]  # a sub-template's vertices are ~5 mm apart: a share is plenty
    k = min(k, len(pool))
    d, nn = cKDTree(body_vertices[pool]).query(points, k)
    d, nn = d.reshape(len(points), k), nn.reshape(len(points), k)
    a = 1.0 / (d + 0.005)  # 5 mm: no single vertex dominates where the garment touches the body
    a /= a.sum(axis=1, keepdims=True)
    g = len(points)
    pick = sp.csr_matrix((a.ravel(), pool[nn].ravel(), np.arange(0, g * k + 1, k)), shape=(g, len(body_vertices)))
    w = (pick @ lbs.skin_matrix(skin_indices, skin_weights, n_bones)).tocsr()
    if steps and len(faces):
        adj = mesh_ops.vertex_adjacency(faces, g)
        degree = np.asarray(adj.sum(axis=1)).ravel()
        step = sp.diags(np.where(degree > 0, 0.5 / np.maximum(degree, 1), 0.0)) @ adj \
            + sp.diags(np.where(degree > 0, 0.5, 1.0))  # v <- (v + mean of the neighbours) / 2
        for _ in range(int(steps)):
            w = (step @ w).tocsr()
    return top_influences(w, MAX_INFLUENCES)


def top_influences(weights: sp.csr_matrix, keep: int, chunk: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """(G, keep) int32 bone indices and float32 weights (rows renormalised) of the ``keep``
    heaviest entries of each row of ``weights`` (G, J) sparse."""
    g, j = weights.shape
    keep = min(keep, j)
    idx = np.zeros((g, keep), np.int32)
    val = np.zeros((g, keep), np.float32)
    for s in range(0, g, chunk):
        dense = weights[s:s + chunk].toarray()
        top = np.argpartition(-dense, keep - 1, axis=1)[:, :keep]
        w = np.take_along_axis(dense, top, axis=1)
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        idx[s:s + chunk], val[s:s + chunk] = top, w
    return idx, val


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the used vertices (G, 3), faces renumbered (F, 3), the used vertices' old indices (G,))."""
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    return np.asarray(vertices, np.float64)[used], inverse.reshape(-1, 3).astype(np.int64), used


def vertex_colors(scan, used: np.ndarray, faces_kept: np.ndarray, new_faces: np.ndarray) -> np.ndarray | None:
    """(G, 4) sRGB colours of the garment's vertices (old scan indices ``used``) from the
    scan's vertex colours, or its texture image read at the kept faces' (``faces_kept``
    (F,) scan face indices, renumbered ``new_faces``) corner UVs and averaged per vertex; None
    when the scan has no colours."""
    source = scan.colour_source()
    if source == "vertex_colors":
        c = np.asarray(scan.colors, np.float32)[used]
    elif source == "image":
        img = np.asarray(scan.texture_image, np.float32)
        img = img / 255.0 if img.max() > 1.0 else img
        uv = np.asarray(scan.texture_uvs, np.float64)[faces_kept].reshape(-1, 2) % 1.0
        h, w = img.shape[:2]
        px = img[np.rint((1.0 - uv[:, 1]) * (h - 1)).astype(int), np.rint(uv[:, 0] * (w - 1)).astype(int)]
        corners = new_faces.ravel()
        n = np.maximum(np.bincount(corners, minlength=len(used)), 1)[:, None]
        c = np.stack([np.bincount(corners, px[:, i], len(used)) for i in range(px.shape[1])], 1) / n
    else:
        return None
    c = np.asarray(c, np.float32)
    return np.concatenate([c[:, :3], np.ones((len(c), 1), np.float32)], 1) if c.shape[1] == 3 else c[:, :4]


def extract_garment(scan, band, result) -> GarmentMesh | None:
    """The garment of a registration (``result``: a ``RegistrationResult`` on ``scan``, a
    ``ScanData`` in its frame) under a detected ``band``, or None (no band, or too small a
    cut-out)."""
    if band is None:
        return None
    st = result.subtemplate
    limbs, names = vertex_limbs(st.body.bone_names, st.skin_indices, st.skin_weights)
    arms = limb_mask(limbs, names, ("arm", "hand"))
    faces = np.asarray(scan.faces)
    sampled = ~np.asarray(result.completed_mask, bool)
    keep = largest_piece(faces, garment_faces(scan.vertices, faces, band, result.posed_vertices, arms, st.faces,
                                              sampled=sampled))
    if keep.sum() < MIN_FACES:
        return None
    kept = np.flatnonzero(keep)
    vertices, new_faces, used = _compact(scan.vertices, faces[kept])
    idx, w = blended_skin(vertices, new_faces, result.posed_vertices, st.skin_indices, st.skin_weights,
                          st.body.n_bones, ~arms)
    skinning = st.skinning(result.params.shape, result.params.pose)[2]
    rest = lbs.unskin_vertices(vertices, idx, w, skinning)
    return GarmentMesh(vertices, rest, new_faces, idx, w, vertex_colors(scan, used, kept, new_faces), kept)


INSIDE_M = 0.004  # the legs under a kept garment stay at least this far inside it
REACH_M = 0.06  # ... where the garment is within this of them (farther: the garment does not cover there)
ASIDE_M = 0.015  # ... and they lie under it (their offset from its nearest vertex across its normal below this)
MAX_PULL_M = 0.03  # ... pulled in by at most this


def settle_under(result, garment: GarmentMesh | None, inside: float = INSIDE_M, smooth_steps: int = 10) -> int:
    """Keep the legs a garment hides (``result.excluded``) on the body, inside the garment:
    their offset from the posed body (along its normals) is never outward (the completion
    carries the clothes' offsets from the waist and the knees into them: a bulge under the
    skirt), is smoothed over the hidden region, and it and the completed vertices of the
    torso and legs are pulled in wherever they would come within ``inside`` metres of the
    garment (``garment``: the kept mesh, or None: no pulling). Updates the posed and rest vertices and the displacement
    in place; returns how many vertices were pulled in."""
    hidden = getattr(result, "excluded", None)
    if hidden is None or not np.any(hidden):
        return 0
    st = result.subtemplate
    hidden = np.asarray(hidden, bool)
    limbs, names = vertex_limbs(st.body.bone_names, st.skin_indices, st.skin_weights)
    movable = hidden | (np.asarray(result.completed_mask, bool) & ~limb_mask(limbs, names, ("arm", "hand", "foot",
                                                                                             "head")))
    base = np.asarray(result.template_posed, np.float64)
    normals = mesh_ops.vertex_normals(base, st.faces)
    d = np.einsum("ij,ij->i", np.asarray(result.posed_vertices) - base, normals)
    new = d.copy()
    new[hidden] = np.minimum(d[hidden], 0.0)
    smoothed = mesh_ops.laplacian_smooth(new, st.adjacency, smooth_steps)
    new[hidden] = np.minimum(smoothed[hidden], 0.0)
    pulled = 0
    if garment is not None and len(garment.faces):
        h = np.flatnonzero(movable)
        p = base[h] + new[h, None] * normals[h]
        dist, nearest = cKDTree(garment.vertices).query(p)  # the garment's plane at its nearest vertex
        q = garment.vertices[nearest]
        n_g = mesh_ops.vertex_normals(garment.vertices, garment.faces)[nearest]
        n_g *= np.sign(np.einsum("ij,ij->i", n_g, normals[h]))[:, None]  # the garment's side facing out
        outward = np.einsum("ij,ij->i", p - q, n_g)  # > 0: the body pokes through the garment
        aside = np.linalg.norm(p - q - outward[:, None] * n_g, axis=1)  # not under it (e.g. below the hem)
        push = (dist < REACH_M) & (outward > -inside) & (aside < ASIDE_M)
        new[h[push]] -= np.minimum(outward[push] + inside, MAX_PULL_M)
        pulled = int(push.sum())
    change = np.where(movable, new - d, 0.0)
    result.posed_vertices = np.asarray(result.posed_vertices, np.float64) + change[:, None] * normals
    result.displacement = np.asarray(result.displacement, np.float64) + change
    result.rest_vertices = st.unpose(result.posed_vertices, result.params.shape, result.params.pose)
    return pulled
