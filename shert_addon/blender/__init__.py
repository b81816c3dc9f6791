"""Blender adapter: the only package that knows Blender's data model (numpy <-> bpy).

Modules: ``mesh`` (mesh objects, UVs, vertex groups, attributes), ``armature``
(armatures, poses, binding), ``io`` (scan import, result export), ``render``
(headless preview images).
"""
