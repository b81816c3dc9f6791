"""Driver of scripts/check_extension_clean.sh, run by the bpy module of a venv that holds
nothing but bpy and numpy (developers only):

    python -I tools/clean_blender_driver.py EXTENSION.zip SCAN

Checks that nothing beyond bpy and numpy is importable, installs the zip with Blender's own
extension installer (the user config is the caller's throw-away BLENDER_USER_RESOURCES),
imports SCAN, runs the N-panel operators Fit Body to Scan, Register, and Register again with
the learned completion and one refinement pass, and prints one JSON line last.
"""
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import bpy

zip_path, scan_path = Path(sys.argv[1]), Path(sys.argv[2])
out = {"blender": bpy.app.version_string, "python": sys.version.split()[0],
       "zip_mb": round(zip_path.stat().st_size / 2 ** 20, 1), "scan": scan_path.name}
foreign = [m for m in ("torch", "mediapipe", "cv2", "scipy", "embreex", "matplotlib", "shert_addon")
           if importlib.util.find_spec(m) is not None]
assert not foreign, f"not a clean Blender: {foreign} importable before the extension is installed"
t0 = time.perf_counter()
res = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
assert res == {"FINISHED"}, res
out["install_s"] = round(time.perf_counter() - t0, 1)
assert importlib.util.find_spec("torch") is None and importlib.util.find_spec("mediapipe") is None

importers = {".ply": bpy.ops.wm.ply_import, ".obj": bpy.ops.wm.obj_import, ".stl": bpy.ops.wm.stl_import,
             ".glb": bpy.ops.import_scene.gltf, ".gltf": bpy.ops.import_scene.gltf}
before = set(bpy.data.objects)
assert importers[scan_path.suffix.lower()](filepath=str(scan_path)) == {"FINISHED"}
scan = next(o for o in bpy.data.objects if o not in before and o.type == "MESH")
view = bpy.context.view_layer


def select(objects, active):
    for o in bpy.context.selected_objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    view.objects.active = active


def register(label: str) -> dict:
    rig = out["_rig"]
    select([scan, rig], rig)
    existing = set(bpy.data.objects)
    t = time.perf_counter()
    assert bpy.ops.shert.register_scan() == {"FINISHED"}, label
    seconds = time.perf_counter() - t
    result = [o for o in bpy.data.objects if o not in existing and o.type == "MESH" and "_shert" in o.name]
    assert len(result) == 1, [o.name for o in bpy.data.objects if o not in existing]
    settings = result[0]["shert_settings"].to_dict() if "shert_settings" in result[0] else {}
    return {"seconds": round(seconds, 1), "vertices": len(result[0].data.vertices), "settings": settings,
            "object": result[0].name}


select([scan], scan)
t = time.perf_counter()
assert bpy.ops.shert.fit_body() == {"FINISHED"}
out["fit_s"] = round(time.perf_counter() - t, 1)
rig = view.objects.active
assert rig is not None and rig.type == "ARMATURE"
out["_rig"] = rig
landmarks = json.loads(rig["shert_landmarks"])
out["keypoints_method"] = landmarks.get("method", "geometric")
out["landmarks"] = len(landmarks.get("landmarks", {}))
out["fit_method"] = f"automatic (numpy), start {rig.get('shert_fit_start', '?')}"
out["fit_score"] = round(float(rig["shert_fit_score"]), 3)
out["fit_warnings"] = str(rig.get("shert_fit_warnings", ""))

default = register("default")
out["result_vertices"] = default["vertices"]
out["register_s"] = default["seconds"]
scene = bpy.context.scene
scene.shert.completion = "learned"
scene.shert.refine = 1
learned = register("learned")
out["learned_register_s"] = learned["seconds"]
out["learned_completion"] = learned["settings"].get("completion")
out["refine_iterations"] = learned["settings"].get("refine")
out["seconds"] = round(time.perf_counter() - t0, 1)
del out["_rig"]
out["ok"] = bool(out["keypoints_method"] != "geometric" and out["fit_score"] < 2.0 and out["result_vertices"] > 100_000
                 and out["learned_completion"] == "learned" and out["refine_iterations"] == 1)
print(json.dumps(out), flush=True)
sys.stderr.flush()
os._exit(0 if out["ok"] else 1)  # bpy 4.2's module segfaults at interpreter exit (README)
