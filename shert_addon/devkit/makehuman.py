"""MakeHuman's CC0 garments, shoes, hats and hair on the anny body (development data, read
from ``../shared/data/makehuman_assets_cc0`` at run time; never copied into the repository).

anny's 12,164 vertices are hm08 ``body`` vertices, at ``(x, -z, y) * 0.1`` of the hm08 base
mesh (decimetres, Y up). The other hm08 vertices (the helper shells garments bind to: tights,
skirt, hair; body vertices anny dropped) are carried along with the anny surface: each is
bound at rest to its closest anny triangle (barycentric coordinates of its projection, plus
a height along the triangle's normal), which reproduces the base mesh exactly on anny's
template and follows any other shape or pose.

A ``.mhclo`` line ``i j k wi wj wk dx dy dz`` puts a garment vertex at
``wi*B[i] + wj*B[j] + wk*B[k] + (dx*sx, dy*sy, dz*sz)`` on the hm08 vertices B, with
``sx = |B[a].x - B[b].x| / s`` from the header's ``x_scale a b s`` (same for y, z).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..core import mesh_ops
from ..core.body.base import BodyModel

ASSETS_ENV = "SHERT_MAKEHUMAN_ASSETS"
ASSETS_SUBDIR = Path("shared") / "data" / "makehuman_assets_cc0"
HM08_BODY_VERTICES = 13_380  # hm08 vertices 0..13379 are the body; helpers follow


def find_assets() -> Path | None:
    """The assets folder: ``$SHERT_MAKEHUMAN_ASSETS``, else ``shared/data/makehuman_assets_cc0``
    in a folder above the repository (or the working directory); None when there is none."""
    given = os.environ.get(ASSETS_ENV)
    if given:
        return Path(given) if (Path(given) / "base" / "base.obj").is_file() else None
    for base in (Path(__file__).resolve().parents[2], Path.cwd()):
        for up in (base, *base.parents):
            if (up / ASSETS_SUBDIR / "base" / "base.obj").is_file():
                return up / ASSETS_SUBDIR
    return None


def require_assets() -> Path:
    path = find_assets()
    if path is None:
        raise FileNotFoundError(f"MakeHuman CC0 assets not found: set ${ASSETS_ENV} or place {ASSETS_SUBDIR} "
                                "in a folder above the repository")
    return path


def hm08_to_anny(points: np.ndarray) -> np.ndarray:
    """(N, 3) hm08 coordinates (decimetres, Y up, facing +Z) -> anny's (metres, Z up, facing -Y)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1) * 0.1


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) as stored and faces (M, 3) (polygons fanned into triangles) of an OBJ."""
    verts, polys = [], []
    for line in Path(path).read_text().splitlines():
        if line.startswith("v "):
            verts.append(line.split()[1:4])
        elif line.startswith("f "):
            polys.append([int(c.split("/")[0]) - 1 for c in line.split()[1:]])
    tris = [(p[0], p[k], p[k + 1]) for p in polys for k in range(1, len(p) - 1)]
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _numbers(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


def _index_ranges(tokens: list[str]) -> list[int]:
    """``1355 - 1388 1393`` -> [1355, ..., 1388, 1393]."""
    out, k = [], 0
    while k < len(tokens):
        if k + 2 < len(tokens) and tokens[k + 1] == "-":
            out.extend(range(int(tokens[k]), int(tokens[k + 2]) + 1))
            k += 3
        else:
            out.append(int(tokens[k]))
            k += 1
    return out


@dataclass
class Binding:
    """A parsed ``.mhclo``: refs (G, 3) hm08 vertex indices, weights (G, 3), offsets (G, 3)
    (hm08 axes, before scaling), scales {axis 0..2: (a, b, s)}, deleted hm08 vertices,
    the OBJ's faces (M, 3) and tags."""

    name: str
    refs: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    scales: dict
    faces: np.ndarray
    delete: np.ndarray
    tags: list[str] = field(default_factory=list)


def read_mhclo(path: Path) -> Binding:
    """Parse a ``.mhclo`` and the OBJ it names (faces only: positions come from the binding)."""
    path = Path(path)
    refs, weights, offsets, scales, delete, tags = [], [], [], {}, [], []
    name, obj_file, section = path.stem.lower(), path.with_suffix(".obj").name, "header"  # named by file
    for line in path.read_text().splitlines():
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if section == "verts" and _numbers(tok):
            if len(tok) == 1:  # pinned to one base vertex
                refs.append([int(tok[0])] * 3), weights.append([1.0, 0.0, 0.0]), offsets.append([0.0] * 3)
            else:
                refs.append([int(t) for t in tok[:3]])
                weights.append([float(t) for t in tok[3:6]])
                offsets.append([float(t) for t in tok[6:9]])
            continue
        if section == "delete" and _numbers([t for t in tok if t != "-"]):
            delete.extend(_index_ranges(tok))
            continue
        key = tok[0]  # a keyword line: header keys may come after "verts 0" too (material, ...)
        section = {"verts": "verts", "delete_verts": "delete"}.get(key, section if section == "verts" else "header")
        if key == "verts" and int(tok[1]) != 0:
            raise ValueError(f"{path.name}: 'verts {tok[1]}' (an offset base index) is not supported")
        if key in ("x_scale", "y_scale", "z_scale"):
            scales["xyz".index(key[0])] = (int(tok[1]), int(tok[2]), float(tok[3]))
        elif key == "obj_file":
            obj_file = tok[1]
        elif key == "tag":
            tags.append(" ".join(tok[1:]).lower())
    _, faces = read_obj(path.parent / obj_file)
    if faces.size and faces.max() >= len(refs):
        raise ValueError(f"{path.name}: its OBJ has faces on {faces.max() + 1} vertices, the binding {len(refs)}")
    return Binding(name, np.asarray(refs, np.int64), np.asarray(weights), np.asarray(offsets), scales, faces,
                   np.asarray(sorted(set(delete)), np.int64), tags)


@dataclass
class Carrier:
    """All hm08 vertices as functions of anny's vertices: ``matrix`` (H, N) sparse
    (identity rows for anny's own vertices, barycentric rows for the others), ``heights``
    (H,) metres along the normal of anny triangle ``triangles`` (H,) (-1: none), and
    ``anny_to_hm08`` (N,) the hm08 index of each anny vertex."""

    matrix: sp.csr_matrix
    heights: np.ndarray
    triangles: np.ndarray
    anny_to_hm08: np.ndarray
    faces: np.ndarray

    def evaluate(self, anny_vertices: np.ndarray) -> np.ndarray:
        """(H, 3) hm08 vertices (anny frame, metres) for anny vertices (N, 3) of any shape."""
        out = np.asarray(self.matrix @ anny_vertices)
        carried = self.triangles >= 0
        normals = mesh_ops.face_normals(anny_vertices, self.faces)[self.triangles[carried]]
        out[carried] += self.heights[carried, None] * normals
        return out


def build_carrier(template: np.ndarray, faces: np.ndarray, hm08_vertices: np.ndarray) -> Carrier:
    """Bind every hm08 vertex (H, 3; anny frame) to the anny template (N, 3) with ``faces``."""
    from scipy.spatial import cKDTree

    from ..core.metrics.measures import closest_points

    n, h = len(template), len(hm08_vertices)
    dist, own = cKDTree(hm08_vertices[:HM08_BODY_VERTICES]).query(template)
    if dist.max() > 1e-5 or len(np.unique(own)) != n:
        raise ValueError(f"the anny template is not a subset of the hm08 body (max {dist.max():.2g} m)")
    is_own = np.zeros(h, bool)
    is_own[own] = True
    rest = np.flatnonzero(~is_own)
    _, foot, tri = closest_points(hm08_vertices[rest], template, faces)
    normal = mesh_ops.face_normals(template, faces)[tri]
    p = hm08_vertices[rest]
    height = np.einsum("ij,ij->i", p - foot, normal)
    bary = mesh_ops.triangle_barycentrics(p - height[:, None] * normal, template[faces[tri]], clip=False)  # exact
    rows = np.concatenate([own, np.repeat(rest, 3)])
    cols = np.concatenate([np.arange(n), faces[tri].ravel()])
    vals = np.concatenate([np.ones(n), bary.ravel()])
    heights, triangles = np.zeros(h), np.full(h, -1, np.int64)
    heights[rest], triangles[rest] = height, tri
    return Carrier(sp.csr_matrix((vals, (rows, cols)), shape=(h, n)), heights, triangles, own, np.asarray(faces))


@dataclass
class Garment:
    """A garment on the anny body: its binding, the sparse map of its vertices onto anny's
    (G, N) (for skinning weights) and its kind: suit, shoes, hat or hair."""

    binding: Binding
    kind: str
    anny_weights: sp.csr_matrix

    @property
    def name(self) -> str:
        return self.binding.name

    @property
    def faces(self) -> np.ndarray:
        return self.binding.faces

    def rest_vertices(self, hm08: np.ndarray) -> np.ndarray:
        """(G, 3) garment vertices (anny frame, metres) on the hm08 vertices ``hm08`` (H, 3)
        of a rest body (``Carrier.evaluate``)."""
        bnd = self.binding
        pos = np.einsum("gk,gkd->gd", bnd.weights, hm08[bnd.refs])
        # hm08 axis k is anny axis (0, 2, 1)[k] (sign aside); offsets scale by the reference extent
        axis = (0, 2, 1)
        scale = np.array([abs(hm08[a, axis[k]] - hm08[b, axis[k]]) / s for k, (a, b, s) in sorted(bnd.scales.items())])
        off = bnd.offsets * scale  # hm08 axes, in anny metres (the extents are measured in metres)
        return pos + np.stack([off[:, 0], -off[:, 2], off[:, 1]], axis=1)


def garment_kind(binding: Binding, folder: str) -> str:
    if folder == "hair":
        return "hair"
    if "shoes" in binding.tags:
        return "shoes"
    return "hat" if "hats" in binding.tags else "suit"


@dataclass
class Wardrobe:
    """The carrier and every garment found in the assets folder, by name."""

    carrier: Carrier
    garments: dict[str, Garment]
    root: Path

    def names(self, kind: str) -> list[str]:
        return sorted(n for n, g in self.garments.items() if g.kind == kind)


@lru_cache(maxsize=2)
def load_wardrobe(body: BodyModel, root: str | None = None) -> Wardrobe:
    """Read the base mesh and every ``.mhclo`` under ``clothes/`` and ``hair/`` (about 2 s)."""
    root = Path(root) if root else require_assets()
    base, _ = read_obj(root / "base" / "base.obj")
    template = getattr(body, "template", None)
    if template is None:
        raise ValueError("MakeHuman garments need the anny body (its template is hm08's body)")
    carrier = build_carrier(np.asarray(template, np.float64), np.asarray(body.faces), hm08_to_anny(base))
    garments = {}
    for folder in ("clothes", "hair"):
        for path in sorted((root / folder).glob("*/*.mhclo")):
            bnd = read_mhclo(path)
            if bnd.refs.size and bnd.refs.max() >= carrier.matrix.shape[0]:
                raise ValueError(f"{path.name}: binds vertex {bnd.refs.max()}, hm08 has {carrier.matrix.shape[0]}")
            g = len(bnd.refs)
            rows = np.repeat(np.arange(g), 3)
            onto_hm = sp.csr_matrix((bnd.weights.ravel(), (rows, bnd.refs.ravel())), shape=(g, carrier.matrix.shape[0]))
            garments[bnd.name] = Garment(bnd, garment_kind(bnd, folder), (onto_hm @ carrier.matrix).tocsr())
    return Wardrobe(carrier, garments, root)
