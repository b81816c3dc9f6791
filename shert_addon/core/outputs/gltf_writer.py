"""A rigged, skinned result as glTF 2.0 from arrays, without Blender's exporter: a .glb
(JSON and binary chunks, the texture embedded as PNG) or a .gltf with its .bin and PNG
beside it. What it holds is what ``blender.io`` asks Blender's exporter for
(``export_all_influences``, ``export_rest_position_armature=False``, morph targets with
positions only): the armature as a node hierarchy whose node transforms are the current
pose, inverse bind matrices from the rest frames, and per mesh positions, normals, UVs
(vertices split where a vertex has several), every influence as JOINTS_n / WEIGHTS_n sets
of 4 (normalised, a bone once per vertex, largest first), COLOR_0, morph targets.

Coordinates: arrays in Blender's armature space (metres, Z up); the file is Y up (x, z, -y),
as every glTF. The layout constants are those of ``core.inputs.gltf_file`` (the checker).
Pure numpy."""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..body import lbs
from ..inputs.gltf_file import BIN_CHUNK, GLB_MAGIC, JSON_CHUNK
from ..mesh_ops import vertex_normals
from ..metrics.picture import png_bytes

Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Blender (x, y, z) -> glTF (x, z, -y)
FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125  # glTF componentType (gltf_file.COMPONENTS)
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
LINEAR, LINEAR_MIPMAP_LINEAR = 9729, 9987
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_KINDS = {np.dtype(np.float32): FLOAT, np.dtype(np.uint8): UBYTE, np.dtype(np.uint16): USHORT,
          np.dtype(np.uint32): UINT}
GENERATOR = "SHERT for Blender glTF writer"


@dataclass
class Skeleton:
    """The armature: ``name``, bone_names (J), parents (J,) (-1: root, parents first),
    rest_frames (J, 4, 4) (the bind pose, ``Bone.matrix_local``) and world (J, 4, 4) (the
    current pose), both rigid, armature space."""

    name: str
    bone_names: list
    parents: np.ndarray
    rest_frames: np.ndarray
    world: np.ndarray


@dataclass
class MeshPart:
    """One skinned mesh: rest_vertices (N, 3) armature space, faces (F, 3), skin_indices /
    skin_weights (N, K) into the skeleton's bones; corner_uvs (F, 3, 2) (Blender's, V up) or
    None; colors (N, 3|4) sRGB 0..1 or None; morphs [(name, offsets (N, 3), default weight)];
    the material: ``texture`` (H, W, 3|4) sRGB 0..1 (row 0 = top, shown through the UVs)
    or None, named ``material``."""

    name: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    corner_uvs: np.ndarray | None = None
    colors: np.ndarray | None = None
    morphs: list = field(default_factory=list)
    material: str | None = None
    texture: np.ndarray | None = None
    image_file: str | None = None  # the PNG's name beside a .gltf


class _Binary:
    """The binary buffer being laid out: buffer views (4-byte aligned) and accessors."""

    def __init__(self):
        self.parts, self.length, self.views, self.accessors = [], 0, [], []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = -self.length % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.length += pad
        self.views.append({"buffer": 0, "byteOffset": self.length, "byteLength": len(data),
                           **({"target": target} if target else {})})
        self.parts.append(data)
        self.length += len(data)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, target: int | None = ARRAY_BUFFER, bounds: bool = False) -> int:
        """An accessor over ``array`` (n, width) or (n,); ``bounds``: with min / max (POSITION)."""
        a = np.ascontiguousarray(array)
        width = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
        acc = {"bufferView": self.view(a.tobytes(), target), "componentType": _KINDS[a.dtype],
               "count": int(len(a)), "type": _TYPES[width]}
        if bounds and len(a):
            flat = a.reshape(len(a), width)  # a column at a time (numpy's axis-0 reduce is 10x slower)
            acc["min"] = [float(flat[:, c].min()) for c in range(width)]
            acc["max"] = [float(flat[:, c].max()) for c in range(width)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def chunks(self) -> list:
        """The buffer's bytes in pieces (padded to 4), for writing without one big copy."""
        return self.parts + [b"\0" * (-self.length % 4)]


def split_vertices(faces: np.ndarray, corner_uvs: np.ndarray | None, n_vertices: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """glTF's one UV per vertex: (source vertex (V',) of each file vertex, faces (F, 3) into
    them, UVs (V', 2) or None). The file's first ``n_vertices`` are the mesh's own, each with
    the UV of one of its corners; a corner with another UV (a seam) gets an extra vertex per
    distinct (vertex, UV), appended."""
    faces = np.asarray(faces, np.int64)
    if corner_uvs is None:
        return np.arange(n_vertices), faces, None
    corner = faces.ravel()
    uv = np.ascontiguousarray(np.asarray(corner_uvs, np.float32).reshape(-1, 2)) + np.float32(0.0)  # -0 -> 0
    bits = uv.view(np.uint32).astype(np.uint64)
    key = (bits[:, 0] << np.uint64(32)) | bits[:, 1]
    owner = np.full(n_vertices, -1, np.int64)
    owner[corner] = np.arange(len(corner))  # one corner per vertex gives it its UV
    remap = corner.copy()
    seam = np.flatnonzero(key != key[owner[corner]])
    order = seam[np.lexsort((key[seam], corner[seam]))]
    c, k = corner[order], key[order]
    first = np.ones(len(c), bool)
    first[1:] = (c[1:] != c[:-1]) | (k[1:] != k[:-1])
    remap[order] = n_vertices + np.cumsum(first) - 1
    uvs = np.zeros((n_vertices, 2), np.float32)
    used = owner >= 0
    uvs[used] = uv[owner[used]]
    return (np.concatenate([np.arange(n_vertices), c[first]]), remap.reshape(-1, 3),
            np.concatenate([uvs, uv[order[first]]]))


def influence_sets(skin_indices: np.ndarray, skin_weights: np.ndarray, n_bones: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(joints (N, 4 S), weights (N, 4 S) float32) of sparse weights (N, K): a bone once per
    vertex (repeats summed), zero weights dropped, largest first, rows summing to 1, padded
    with zeros to whole sets of 4."""
    idx, w = np.asarray(skin_indices), np.asarray(skin_weights, np.float64)
    n, k = idx.shape
    # copies: sum_duplicates sorts in place, and the arrays are the caller's (a sub-template's)
    m = sp.csr_matrix((w.ravel().copy(), idx.ravel().astype(np.int64), np.arange(0, n * k + 1, k)),
                      shape=(n, n_bones))
    m.sum_duplicates()
    m.eliminate_zeros()
    counts = np.diff(m.indptr)
    slots = max(4, -(-int(counts.max(initial=0)) // 4) * 4)
    rows = np.repeat(np.arange(n), counts)
    cols = np.arange(len(m.data)) - m.indptr[rows]
    joints, weights = np.zeros((n, slots), np.int64), np.zeros((n, slots))
    joints[rows, cols], weights[rows, cols] = m.indices, m.data
    order = (np.argsort(-weights, axis=1, kind="stable") + (slots * np.arange(n))[:, None]).ravel()
    joints, weights = joints.ravel()[order].reshape(n, slots), weights.ravel()[order].reshape(n, slots)
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
    return joints, weights.astype(np.float32)


def _to_file(points: np.ndarray) -> np.ndarray:
    return (np.asarray(points, np.float64) @ Y_UP.T).astype(np.float32)


def _frames_to_file(frames: np.ndarray) -> np.ndarray:
    """(J, 4, 4) Blender armature-space transforms as the file's (C M C^-1)."""
    c = np.eye(4)
    c[:3, :3] = Y_UP
    return c @ np.asarray(frames, np.float64) @ c.T


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _bone_nodes(sk: Skeleton) -> list[dict]:
    """One node per bone: its pose relative to its parent (translation, rotation), children."""
    world = _frames_to_file(sk.world)
    parents = np.asarray(sk.parents)
    local = world.copy()
    has = parents >= 0
    local[has] = lbs.rigid_inverse(world[parents[has]]) @ world[has]
    u, _, vt = np.linalg.svd(local[:, :3, :3])
    quat = lbs.matrix_to_quaternion(u @ vt)  # (w, x, y, z)
    nodes = [{"name": str(name), "rotation": [float(q) for q in quat[j, [1, 2, 3, 0]]],
              "translation": [float(t) for t in local[j, :3, 3]]} for j, name in enumerate(sk.bone_names)]
    for j, p in enumerate(parents):  # J ~ 100 bones: metadata, not vertex data
        if p >= 0:
            nodes[p].setdefault("children", []).append(j)
    return nodes


def _primitive(part: MeshPart, binary: _Binary, n_bones: int) -> tuple[dict, np.ndarray]:
    """The glTF primitive of ``part`` (its attributes' accessors) and its morph default weights."""
    n = len(part.rest_vertices)
    source, faces, uvs = split_vertices(part.faces, part.corner_uvs, n)
    rest = np.asarray(part.rest_vertices, np.float64)
    normals = vertex_normals(rest, np.asarray(part.faces, np.int64))
    normals[~np.isfinite(normals).all(axis=1) | (np.abs(normals).sum(axis=1) == 0)] = (0.0, 0.0, 1.0)
    attrs = {"POSITION": binary.accessor(_to_file(rest[source]), bounds=True),
             "NORMAL": binary.accessor(_to_file(normals[source]))}
    if uvs is not None:
        attrs["TEXCOORD_0"] = binary.accessor(np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=1).astype(np.float32))
    if part.colors is not None:
        colors = np.asarray(part.colors, np.float64)
        alpha = colors[:, 3:4] if colors.shape[1] == 4 else np.ones((n, 1))
        rgba = np.concatenate([_srgb_to_linear(colors[:, :3]), np.clip(alpha, 0, 1)], axis=1)
        attrs["COLOR_0"] = binary.accessor(rgba[source].astype(np.float32))
    joints, weights = influence_sets(part.skin_indices, part.skin_weights, n_bones)
    joint_type = np.uint8 if n_bones <= 256 else np.uint16
    for s in range(joints.shape[1] // 4):
        attrs[f"JOINTS_{s}"] = binary.accessor(joints[source, 4 * s:4 * s + 4].astype(joint_type))
    for s in range(joints.shape[1] // 4):
        attrs[f"WEIGHTS_{s}"] = binary.accessor(weights[source, 4 * s:4 * s + 4])
    prim = {"attributes": attrs, "indices": binary.accessor(faces.astype(np.uint32).ravel(), ELEMENT_ARRAY_BUFFER),
            "mode": 4}
    if part.morphs:
        prim["targets"] = [{"POSITION": binary.accessor(_to_file(np.asarray(off, np.float64)[source]), bounds=True)}
                           for _, off, _ in part.morphs]
    return prim, np.array([float(w) for _, _, w in part.morphs])


def _material(part: MeshPart, doc: dict, binary: _Binary | None, images: list) -> int:
    """Index of ``part``'s material in ``doc`` (a texture through TEXCOORD_0, else plain; with
    COLOR_0 a viewer multiplies the base colour by the vertex colours)."""
    pbr = {"metallicFactor": 0.0, "roughnessFactor": 0.5}
    if part.texture is not None:
        tex = np.asarray(part.texture, np.float64)
        png = png_bytes(np.clip(np.round(tex * 255.0), 0, 255).astype(np.uint8))
        name = part.material or part.name
        image = {"name": name, "mimeType": "image/png"}
        if binary is not None:
            image["bufferView"] = binary.view(png)
        else:
            file = part.image_file or f"{name}.png"
            image["uri"] = file
            images.append((file, png))
        doc.setdefault("images", []).append(image)
        doc.setdefault("samplers", [{"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR}])
        doc.setdefault("textures", []).append({"sampler": 0, "source": len(doc["images"]) - 1})
        pbr["baseColorTexture"] = {"index": len(doc["textures"]) - 1}
    doc.setdefault("materials", []).append({"name": part.material or part.name, "doubleSided": True,
                                            "pbrMetallicRoughness": pbr})
    return len(doc["materials"]) - 1


def gltf_document(skeleton: Skeleton, parts: list[MeshPart], embed: bool = True
                  ) -> tuple[dict, bytes, list[tuple[str, bytes]]]:
    """(the glTF JSON, the binary buffer, [(PNG file name, bytes)] when not ``embed``ded) of
    ``parts`` skinned on ``skeleton`` (see ``_document``)."""
    doc, chunks, images = _document(skeleton, parts, embed)
    return doc, b"".join(chunks), images


def _document(skeleton: Skeleton, parts: list[MeshPart], embed: bool = True
              ) -> tuple[dict, list, list[tuple[str, bytes]]]:
    """(the glTF JSON, the binary buffer's pieces, [(PNG file name, bytes)]): nodes are the bones (0..J-1), one per part, then the
    armature's (the scene's root, parent of the root bones and the parts)."""
    j = len(skeleton.bone_names)
    binary, images = _Binary(), []
    doc: dict = {"asset": {"version": "2.0", "generator": GENERATOR}, "scene": 0}
    nodes = _bone_nodes(skeleton)
    ibm = lbs.rigid_inverse(_frames_to_file(skeleton.rest_frames))
    skin = {"name": skeleton.name, "joints": list(range(j)),
            "inverseBindMatrices": binary.accessor(np.transpose(ibm, (0, 2, 1)).reshape(j, 16).astype(np.float32),
                                                   target=None)}
    meshes = []
    for part in parts:
        prim, weights = _primitive(part, binary, j)
        if part.material is not None or part.texture is not None or part.colors is not None:
            prim["material"] = _material(part, doc, binary if embed else None, images)
        mesh = {"name": part.name, "primitives": [prim]}
        if part.morphs:
            mesh["weights"] = weights.tolist()
            mesh["extras"] = {"targetNames": [str(name) for name, _, _ in part.morphs]}
        meshes.append(mesh)
        nodes.append({"name": part.name, "mesh": len(meshes) - 1, "skin": 0})
    roots = [int(b) for b in np.flatnonzero(np.asarray(skeleton.parents) < 0)]
    nodes.append({"name": skeleton.name, "children": list(range(j, j + len(parts))) + roots})
    chunks = binary.chunks()
    doc.update(scenes=[{"name": "Scene", "nodes": [len(nodes) - 1]}], nodes=nodes, meshes=meshes, skins=[skin],
               accessors=binary.accessors, bufferViews=binary.views,
               buffers=[{"byteLength": sum(len(c) for c in chunks)}])
    return doc, chunks, images


def write_glb(path: Path | str, skeleton: Skeleton, parts: list[MeshPart]) -> Path:
    """Write ``parts`` on ``skeleton`` as one binary glTF file at ``path``; returns it."""
    doc, chunks, _ = _document(skeleton, parts, embed=True)
    size = doc["buffers"][0]["byteLength"]
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + size
    path = Path(path)
    with open(path, "wb") as fh:
        fh.write(GLB_MAGIC + struct.pack("<II", 2, total))
        fh.write(struct.pack("<II", len(text), JSON_CHUNK) + text)
        fh.write(struct.pack("<II", size, BIN_CHUNK))
        for chunk in chunks:
            fh.write(chunk)
    return path


def write_gltf(path: Path | str, skeleton: Skeleton, parts: list[MeshPart]) -> list[Path]:
    """Write ``path`` (.gltf JSON), its buffer ``<stem>.bin`` and the textures' PNGs beside
    it; returns the files written, the .gltf last."""
    path = Path(path)
    doc, data, images = gltf_document(skeleton, parts, embed=False)
    doc["buffers"][0]["uri"] = f"{path.stem}.bin"
    written = [path.with_name(f"{path.stem}.bin")]
    written[0].write_bytes(data)
    for name, png in images:
        (path.parent / name).write_bytes(png)
        written.append(path.parent / name)
    path.write_text(json.dumps(doc, indent=1))
    return written + [path]


__all__ = ["MeshPart", "Skeleton", "gltf_document", "influence_sets", "split_vertices", "write_glb", "write_gltf"]
