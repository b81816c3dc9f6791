"""Blender's own Shrinkwrap (project along vertex normals) on the same template/scan
pair as SNS: the baseline the benchmark compares against."""
from __future__ import annotations

import time

import bpy
import numpy as np

from .mesh import new_mesh_object
from .result import remove_objects


def time_shrinkwrap(template_vertices: np.ndarray, template_faces: np.ndarray, scan_vertices: np.ndarray,
                    scan_faces: np.ndarray, query_range: float = 0.1) -> float:
    """Seconds for one evaluation of a Shrinkwrap modifier (PROJECT along normals, both
    directions, limited to ``query_range`` m, no culling) of the template onto the scan."""
    template = new_mesh_object("shert_bench_template", template_vertices, template_faces)
    target = new_mesh_object("shert_bench_scan", scan_vertices, scan_faces)
    try:
        mod = template.modifiers.new("Shrinkwrap", "SHRINKWRAP")
        mod.target = target
        mod.wrap_method = "PROJECT"
        mod.use_negative_direction = True
        mod.use_positive_direction = True
        mod.project_limit = query_range
        t = time.perf_counter()
        depsgraph = bpy.context.evaluated_depsgraph_get()
        evaluated = template.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        elapsed = time.perf_counter() - t
        evaluated.to_mesh_clear()
        del mesh
        return elapsed
    finally:
        remove_objects([template, target])
