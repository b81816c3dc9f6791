"""Mesh objects <-> numpy arrays: geometry, UVs, vertex groups, point attributes, colours.

All bulk data moves through ``foreach_set`` / ``foreach_get`` with contiguous arrays.
Colours are sRGB values in [0, 1] (what a file or a colour picker holds).
"""
from __future__ import annotations

from contextlib import contextmanager

import bpy
import numpy as np


def _link(obj, collection):
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def new_mesh_object(name: str, vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray | None = None,
                    collection=None, uv_name: str = "UVMap"):
    """A new triangle-mesh object from vertices (N, 3), faces (M, 3) and optional
    per-corner UVs (M, 3, 2), linked to ``collection`` (default: the scene's)."""
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected vertices (N, 3) and faces (M, 3), got {vertices.shape} and {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("face indices out of range")
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(vertices))
    me.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    me.loops.add(3 * len(faces))
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, dtype=np.int32).ravel())
    me.polygons.add(len(faces))
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(faces), 3, dtype=np.int32))
    me.update(calc_edges=True)
    if corner_uvs is not None:
        corner_uvs = np.asarray(corner_uvs)
        if corner_uvs.shape != (len(faces), 3, 2):
            raise ValueError(f"corner_uvs must be {(len(faces), 3, 2)}, got {corner_uvs.shape}")
        uv = me.uv_layers.new(name=uv_name)
        uv.uv.foreach_set("vector", np.ascontiguousarray(corner_uvs, dtype=np.float32).ravel())
    return _link(bpy.data.objects.new(name, me), collection)


def _grouped_adds(vg, vertex_ids: np.ndarray, weights: np.ndarray) -> int:
    """One ``vg.add`` per distinct weight value; returns the number of calls."""
    order = np.argsort(weights, kind="stable")
    w, ids = weights[order], vertex_ids[order]
    starts = np.flatnonzero(np.r_[True, w[1:] != w[:-1]])
    bounds = np.r_[starts, len(w)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        vg.add(ids[a:b].tolist(), float(w[a]), "REPLACE")
    return len(starts)


def set_vertex_groups(obj, names, skin_indices: np.ndarray, skin_weights: np.ndarray,
                      quantize: float | None = 1e-4) -> None:
    """One vertex group per bone name (J,) from sparse weights: indices (N, K) into
    ``names``, weights (N, K). Weights are rounded to multiples of ``quantize``
    (None: exact float32 values) so each group needs one add per distinct value;
    Blender's Armature modifier renormalises the weights of a vertex itself.
    Existing groups of these names are replaced."""
    skin_indices = np.asarray(skin_indices)
    skin_weights = np.asarray(skin_weights, dtype=np.float64)
    n, _ = skin_indices.shape
    rows = np.broadcast_to(np.arange(n)[:, None], skin_indices.shape).ravel()
    bones = skin_indices.ravel().astype(np.int64)
    w = skin_weights.ravel()
    # merge repeated (vertex, bone) pairs, drop empty entries
    key = bones * n + rows
    uniq, inv = np.unique(key, return_inverse=True)
    total = np.bincount(inv, weights=w)
    if quantize:
        total = np.round(total / quantize) * quantize
    total = total.astype(np.float32)
    keep = total > 0
    uniq, total = uniq[keep], total[keep]
    bones, rows = uniq // n, uniq % n
    starts = np.searchsorted(bones, np.arange(len(names) + 1))
    for j, name in enumerate(names):  # J ~ 100 groups: metadata
        old = obj.vertex_groups.get(name)
        if old is not None:
            obj.vertex_groups.remove(old)
        vg = obj.vertex_groups.new(name=name)
        a, b = starts[j], starts[j + 1]
        if b > a:
            _grouped_adds(vg, rows[a:b], total[a:b])


def set_point_attribute(obj, name: str, values: np.ndarray, vertex_group: str | None = None):
    """Store per-vertex values (N,) float or bool as a POINT attribute ``name`` (replacing
    one of that name); with ``vertex_group`` also as a vertex group of that other name
    (weight = value, zero-valued vertices left out). Blender 5 keeps vertex groups and
    attributes in one namespace, so the two names must differ. Returns the attribute."""
    me = obj.data
    values = np.asarray(values)
    if values.shape != (len(me.vertices),):
        raise ValueError(f"expected {len(me.vertices)} values, got shape {values.shape}")
    if name in obj.vertex_groups or vertex_group == name:
        raise ValueError(f"{name!r} is (or would be) a vertex group name: give the attribute another name")
    old = me.attributes.get(name)
    if old is not None:
        me.attributes.remove(old)
    is_bool = values.dtype == bool
    attr = me.attributes.new(name, "BOOLEAN" if is_bool else "FLOAT", "POINT")
    if attr is None:
        raise ValueError(f"Blender refused a point attribute named {name!r}")
    attr.data.foreach_set("value", np.ascontiguousarray(values, dtype=bool if is_bool else np.float32))
    if vertex_group:
        w = values.astype(np.float32)
        old_vg = obj.vertex_groups.get(vertex_group)
        if old_vg is not None:
            obj.vertex_groups.remove(old_vg)
        vg = obj.vertex_groups.new(name=vertex_group)
        ids = np.flatnonzero(w > 0)
        if len(ids):
            _grouped_adds(vg, ids, w[ids])
    return me.attributes[name]


def set_vertex_colors(obj, colors: np.ndarray, name: str = "Color"):
    """Per-vertex sRGB colours (N, 3) or (N, 4) in [0, 1] as the active, rendered colour
    attribute ``name`` (replacing one of the same name). Returns the attribute."""
    me = obj.data
    colors = np.asarray(colors, dtype=np.float32)
    if colors.ndim != 2 or colors.shape[0] != len(me.vertices) or colors.shape[1] not in (3, 4):
        raise ValueError(f"expected colours ({len(me.vertices)}, 3|4), got {colors.shape}")
    if colors.shape[1] == 3:
        colors = np.concatenate([colors, np.ones((len(colors), 1), np.float32)], axis=1)
    old = me.color_attributes.get(name)
    if old is not None:
        me.color_attributes.remove(old)
    attr = me.color_attributes.new(name, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color_srgb", np.ascontiguousarray(colors).ravel())
    me.color_attributes.active_color = attr
    me.color_attributes.render_color_index = me.color_attributes.active_color_index
    return attr


def _read_colors(me, tri_loops: np.ndarray) -> np.ndarray | None:
    """(N, 4) sRGB per-vertex colours of the active colour attribute (corner colours averaged)."""
    attr = me.color_attributes.active_color
    if attr is None and len(me.color_attributes):
        attr = me.color_attributes[0]
    if attr is None:
        return None
    n = len(me.vertices)
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color_srgb", buf)
    buf = buf.reshape(-1, 4)
    if attr.domain == "POINT":
        return buf.astype(np.float64)
    if attr.domain != "CORNER":
        return None
    loop_verts = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loop_verts)
    count = np.bincount(loop_verts, minlength=n).astype(np.float64)
    out = np.stack([np.bincount(loop_verts, weights=buf[:, c], minlength=n) for c in range(4)], axis=1)
    return out / np.maximum(count, 1.0)[:, None]


_CHANNELS = {"r": 0, "g": 1, "b": 2, "a": 3}
_SCALAR = {"FLOAT": "value", "INT": "value", "INT8": "value", "BOOLEAN": "value"}
_COLOR = ("FLOAT_COLOR", "BYTE_COLOR")


def _per_vertex(me, buf: np.ndarray, domain: str) -> np.ndarray:
    """(N,) per-vertex values of a POINT or CORNER attribute buffer (corners averaged)."""
    if domain == "POINT":
        return buf.astype(np.float64)
    loop_verts = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loop_verts)
    n = len(me.vertices)
    return np.bincount(loop_verts, weights=buf, minlength=n) / np.maximum(np.bincount(loop_verts, minlength=n), 1)


def point_values(me, spec: str) -> np.ndarray | None:
    """(N,) float64 per-vertex values of the attribute ``spec`` of mesh ``me`` (POINT or
    CORNER domain; corners averaged): a float / int / bool attribute, or a colour attribute
    (sRGB; ``NAME.r`` / ``.g`` / ``.b`` / ``.a`` one channel, a bare NAME the largest of R, G, B).
    None when ``me`` has no such attribute; ValueError (one line) for a face / edge attribute
    or another type."""
    attr, channel = me.attributes.get(spec), None
    if attr is None and len(spec) > 2 and spec[-2] == "." and spec[-1].lower() in _CHANNELS:
        attr, channel = me.attributes.get(spec[:-2]), _CHANNELS[spec[-1].lower()]
        if attr is not None and attr.data_type not in _COLOR:
            raise ValueError(f"attribute {spec[:-2]!r} is not a colour attribute: drop the channel suffix")
    if attr is None:
        return None
    if attr.domain not in ("POINT", "CORNER"):
        raise ValueError(f"attribute {attr.name!r} is stored per {attr.domain.lower()}: use a per-vertex (point) "
                         "or face-corner attribute")
    count = len(attr.data)
    if attr.data_type in _SCALAR:
        buf = np.empty(count, dtype=bool if attr.data_type == "BOOLEAN" else np.float32 if
                       attr.data_type == "FLOAT" else np.int32)
        attr.data.foreach_get("value", buf)
        return _per_vertex(me, buf.astype(np.float64), attr.domain)
    if attr.data_type in _COLOR:
        buf = np.empty(count * 4, dtype=np.float32)
        attr.data.foreach_get("color_srgb", buf)
        buf = buf.reshape(-1, 4)
        value = buf[:, :3].max(axis=1) if channel is None else buf[:, channel]
        return _per_vertex(me, value.astype(np.float64), attr.domain)
    raise ValueError(f"attribute {attr.name!r} holds {attr.data_type.lower()} values: use a float, integer, "
                     "boolean or colour attribute")


def attribute_names(me) -> list[str]:
    """The mesh's user-visible attribute names (for messages)."""
    return sorted(a.name for a in me.attributes if not a.name.startswith(".") and a.name not in
                  ("position", "sharp_face", "sharp_edge", "material_index", "custom_normal"))


def _arrays(me, matrix) -> dict:
    n = len(me.vertices)
    co = np.empty(n * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    verts = co.reshape(n, 3).astype(np.float64)
    if matrix is not None:
        m = np.array(matrix, dtype=np.float64)
        verts = verts @ m[:3, :3].T + m[:3, 3]
    tris = me.loop_triangles  # computed on demand in Blender 5 (no calc_loop_triangles)
    m_tris = len(tris)
    faces = np.empty(m_tris * 3, dtype=np.int32)
    loops = np.empty(m_tris * 3, dtype=np.int32)
    tris.foreach_get("vertices", faces)
    tris.foreach_get("loops", loops)
    uvs = None
    uv = me.uv_layers.active
    if uv is not None and len(me.loops):
        flat = np.empty(len(me.loops) * 2, dtype=np.float32)
        uv.uv.foreach_get("vector", flat)
        uvs = flat.reshape(-1, 2)[loops].reshape(m_tris, 3, 2)
    return dict(vertices=verts, faces=faces.reshape(m_tris, 3), corner_uvs=uvs, vertex_colors=_read_colors(me, loops))


def mesh_arrays(obj, world: bool = True, evaluated: bool = False, values: str | None = None) -> dict:
    """Read an object's mesh: vertices (N, 3) float64 (world space if ``world``), faces
    (M, 3) int32 (triangulated), corner_uvs (M, 3, 2) float32 of the active UV map or
    None, vertex_colors (N, 4) sRGB of the active colour attribute or None.
    ``evaluated`` reads the mesh after modifiers (e.g. an armature pose). ``values``: also
    ``values`` (N,) float64, that attribute's per-vertex values (``point_values``) or None,
    and ``attribute_names``, the names the mesh has."""
    if not evaluated:
        if obj.type != "MESH":
            raise ValueError(f"{obj.name!r} is a {obj.type.lower()}, not a mesh")
        return _with_values(obj.data, obj.matrix_world if world else None, values)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ob_eval = obj.evaluated_get(depsgraph)
    me = ob_eval.to_mesh()
    try:
        return _with_values(me, ob_eval.matrix_world if world else None, values)
    finally:
        ob_eval.to_mesh_clear()


def _with_values(me, matrix, values: str | None) -> dict:
    out = _arrays(me, matrix)
    if values is not None:
        out["values"], out["attribute_names"] = point_values(me, values), attribute_names(me)
    return out


GROUP_VALUES = "shert_tmp_group_values"


@contextmanager
def group_as_attribute(obj, group: str):
    """While open, the evaluated mesh of ``obj`` (after its modifiers) carries the weights of
    vertex group ``group`` as the point attribute ``GROUP_VALUES`` (0 outside the group), for
    ``mesh_arrays(obj, evaluated=True, values=GROUP_VALUES)``: Python sees vertex groups only
    vertex by vertex, so a temporary Geometry Nodes modifier (last in the stack) copies them in
    bulk. Yields whether the group exists; the modifier and its node group are removed after."""
    if obj.type != "MESH" or obj.vertex_groups.get(group) is None:
        yield False
        return
    ng = bpy.data.node_groups.new(GROUP_VALUES, "GeometryNodeTree")
    mod = None
    try:
        ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
        ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        gin, gout = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
        named = ng.nodes.new("GeometryNodeInputNamedAttribute")
        named.data_type = "FLOAT"
        named.inputs["Name"].default_value = group
        store = ng.nodes.new("GeometryNodeStoreNamedAttribute")
        store.data_type, store.domain = "FLOAT", "POINT"
        store.inputs["Name"].default_value = GROUP_VALUES
        ng.links.new(gin.outputs[0], store.inputs["Geometry"])
        ng.links.new(named.outputs["Attribute"], store.inputs["Value"])
        ng.links.new(store.outputs["Geometry"], gout.inputs[0])
        mod = obj.modifiers.new(GROUP_VALUES, "NODES")
        mod.node_group = ng
        mod.show_viewport = True
        yield True
    finally:
        if mod is not None:
            obj.modifiers.remove(mod)
        bpy.data.node_groups.remove(ng)
