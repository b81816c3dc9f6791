"""Time the demo's click (Register on the fitted demo scan -> rigged, textured object) in a
fresh process, by stage, in wall seconds and in CPU seconds of this process.

    python tools/click_timings.py [--fit-cache fit.pkl] [--rounds N] [--cpu] [--save tex.npz]

The first run fits the demo subject (seed 0, 200k triangles) and keeps the scan and the fitted
parameters in ``--fit-cache``; later runs only time the click, as ``demo`` does after its fit:
``scene.register_objects`` on a scan object and a posed body armature. ``--cpu`` makes the
stage timings (report.json's ``timings``) CPU seconds (``time.process_time``: threads add up)
instead of wall seconds: on a machine shared with other jobs, wall times say more about the
other jobs. Prints one JSON line: wall_s, cpu_s, timings, refit, chamfer_cm_outside_holes.
``--save`` writes the result's texture and vertices (.npz) for before/after comparisons.
``--operator`` clicks the N-panel's Register instead (``bpy.ops.shert.register_scan`` with the
add-on registered, the scan selected and the body active; the bpy module runs it synchronously,
as Blender does in background mode): prints its wall time (``operator_wall_s``) and the result's
Chamfer. ``--operator --interactive`` runs the click as it runs in a window (the bpy module
cannot run a modal operator): the same ``WorkerRun`` the modal operator feeds, ticked every
0.2 s as its timer does: the registration in the worker thread, the objects built while the
texture is made, then the texture. ``--worker-order`` makes the texture in the worker before
the objects (no overlap), as the interactive click did before the two phases.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit-cache", default="click_fit.pkl")
    ap.add_argument("--rounds", type=int, default=None, help="fit <-> SNS rounds (default: as the demo)")
    ap.add_argument("--cpu", action="store_true", help="stage timings in CPU seconds")
    ap.add_argument("--save", default=None)
    ap.add_argument("--operator", action="store_true", help="click the N-panel operator instead")
    ap.add_argument("--interactive", action="store_true",
                    help="with --operator: the phases of a click in a window, ticked every 0.2 s")
    ap.add_argument("--worker-order", action="store_true",
                    help="with --operator: the texture before the objects, as the interactive click made it")
    args = ap.parse_args(argv)
    if args.cpu:
        time.perf_counter = time.process_time  # the pipeline's stage clocks
    import numpy as np

    from shert_addon.blender.io import reset_scene
    from shert_addon.core.metrics import measures as metrics
    from shert_addon.core.registration.pipeline import RegistrationSettings
    from shert_addon.devkit.demo import register_scene
    from shert_addon.services.files import prepare_body
    from shert_addon.services.register_command import REFIT_ROUNDS

    body, st = prepare_body("anny")
    cache = Path(args.fit_cache)
    if not cache.exists():
        from shert_addon.devkit.subjects import make_subject
        from shert_addon.services.fitting import fit_scan_arrays

        s = make_subject(body, seed=0, scan_triangles=200_000)
        fit = fit_scan_arrays(s.scan.vertices, s.scan.faces, body, progress=lambda *a: None)
        cache.write_bytes(pickle.dumps(dict(v=fit.frame.apply(s.scan.vertices), f=s.scan.faces, c=s.scan.colors,
                                            params=fit.params, gt=fit.frame.apply(s.gt_vertices), gtf=s.gt_faces)))
    d = pickle.loads(cache.read_bytes())
    reset_scene()
    if args.operator:
        return click_operator(d, st, args.worker_order, args.interactive)
    settings = RegistrationSettings(refit_rounds=REFIT_ROUNDS if args.rounds is None else args.rounds)
    wall, cpu = time.perf_counter(), time.process_time()
    _, obj, _, result = register_scene(d["v"], d["f"], d["c"], "anny", None, d["params"], settings, "demo_scan",
                                       lambda *a: None)
    out = {"wall_s": round(time.perf_counter() - wall, 3) if not args.cpu else None,
           "cpu_s": round(time.process_time() - cpu, 3),
           "timings": {k: round(float(v), 3) for k, v in result.timings.items()}, "refit": result.refit}
    m = metrics.registration_metrics(result.posed_vertices, st.faces, d["gt"], d["gtf"], result.hole_mask,
                                     n_points=50_000)
    out["chamfer_cm_outside_holes"] = round(float(m["chamfer_cm_outside_holes"]), 4)
    if args.save:
        from shert_addon.blender.material import image_pixels

        images = [n.image for m_ in obj.data.materials if m_ and m_.node_tree for n in m_.node_tree.nodes
                  if n.type == "TEX_IMAGE" and n.image is not None]
        np.savez(args.save, texture=image_pixels(images[0]), posed=result.posed_vertices, holes=result.hole_mask)
    print(json.dumps(out))
    return out


def click_in_window() -> str:
    """Register as a click in a window runs it (see the module doc); returns its status."""
    import bpy

    from shert_addon.ui import op_register
    from shert_addon.ui.worker import WorkerRun

    click, job = op_register.read_click(bpy.context)
    run = WorkerRun(job, "SHERT register")
    while (outcome := run.tick(lambda registered: click.build(bpy.context, registered))) is None:
        time.sleep(0.2)  # the modal operator's timer
    return outcome.status


def click_operator(d: dict, st, worker_order: bool = False, interactive: bool = False) -> dict:
    """The N-panel's Register on the cached demo scan and its fitted body (see the module doc)."""
    import bpy

    import shert_addon
    from shert_addon.blender.mesh import mesh_arrays, new_mesh_object, set_vertex_colors
    from shert_addon.core.metrics import measures as metrics
    from shert_addon.services import registration, scene

    if worker_order:  # the texture made in the job, before the objects
        register_scan = registration.register_scan
        registration.register_scan = lambda *a, **k: register_scan(*a, **{**k, "texture_async": False})

    shert_addon.register()
    scan_obj = new_mesh_object("demo_scan", d["v"], d["f"])
    set_vertex_colors(scan_obj, d["c"])
    rig = scene.posed_body_rig("anny", "", d["params"])
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    scan_obj.select_set(True)
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig
    wall = time.perf_counter()
    status = click_in_window() if interactive else bpy.ops.shert.register_scan()
    if "FINISHED" not in status:
        raise SystemExit("Register did not finish")
    out = {"operator_wall_s": round(time.perf_counter() - wall, 3)}
    obj = bpy.context.view_layer.objects.active
    posed = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    m = metrics.registration_metrics(posed, st.faces, d["gt"], d["gtf"], None, n_points=50_000)
    out["chamfer_cm"] = round(float(m["chamfer_cm"]), 4)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
