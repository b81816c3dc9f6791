"""Services: scene-level and file-level orchestration, the one layer that the command
line (``cli.py``) and the Blender UI (``ui/``) call.

- ``registration``: scan arrays -> registered, textured arrays (no bpy: safe in a worker thread)
- ``scene``: body armatures, parameters, result objects, levels of detail, fitting in a scene
- ``texturing``: a scan object's colour source and a result's texture material
- ``files``: scan files in, result files out (register, fit), reports
- ``bodies``: body models and sub-templates loaded once per session

Services may import ``core`` and ``blender``; never ``ui``, ``devkit`` or ``cli``.
"""
