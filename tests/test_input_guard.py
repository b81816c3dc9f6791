"""The pieces behind "nothing lost, every message true" (issue 25), tested directly: the
input / output guard, the number scanner of text scan files, the geometry checks on real
(synthetic) people, and writes that fail on a full disk."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.inputs.io_guard import FilePlan, InputOverwriteError, check_destination, protecting
from shert_addon.core.inputs.scan_checks import ScanError
from shert_addon.core.inputs.text_numbers import bad_token, first_bad_line

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- inputs are sacred

def test_an_output_that_is_an_input_is_refused_by_any_name(tmp_path):
    scan = tmp_path / "scan.obj"
    scan.write_text("v 0 0 0\n")
    (tmp_path / "link.obj").symlink_to(scan)
    os.link(scan, tmp_path / "hard.obj")
    (tmp_path / "sub").mkdir()
    (tmp_path / "dir_link").symlink_to(tmp_path / "sub")
    for out in (scan, tmp_path / "link.obj", tmp_path / "hard.obj", tmp_path / "dir_link" / ".." / "scan.obj"):
        with pytest.raises(InputOverwriteError, match="would replace the scan"):
            FilePlan().read("scan", scan).write("--out", out).check()
    FilePlan().read("scan", scan).write("--out", tmp_path / "result.obj").check()  # a new file is fine


def test_two_outputs_may_not_be_one_file(tmp_path):
    with pytest.raises(InputOverwriteError, match="is also the --out"):
        FilePlan().write("--out", tmp_path / "r.glb").write("--report", tmp_path / "." / "r.glb").check()


def test_every_writer_refuses_a_protected_input(tmp_path):
    """While a command runs, a file only an exporter names (a texture copied beside an OBJ) still
    cannot replace an input: the writers ask ``check_destination`` before they rename."""
    from shert_addon.services.files import write_all

    photo = tmp_path / "photo.png"
    photo.write_bytes(b"the user's photograph")
    plan = FilePlan().read("photograph", photo)
    with protecting(plan):
        with pytest.raises(InputOverwriteError, match="photograph"):
            check_destination(photo)
        with pytest.raises(InputOverwriteError, match="photograph"):
            write_all(None, [(photo, lambda p: p.write_text("report"))])
    check_destination(photo)  # protected only while the command runs
    assert photo.read_bytes() == b"the user's photograph" and sorted(os.listdir(tmp_path)) == ["photo.png"]


def test_the_scan_brings_its_material_and_textures(tmp_path):
    from shert_addon.core.inputs.scan_sidecars import scan_inputs

    (tmp_path / "s.obj").write_text("mtllib s.mtl\nv 0 0 0\n")
    (tmp_path / "s.mtl").write_text("newmtl a\nmap_Kd -bm 1 maps/skin tone.png\n")
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "skin tone.png").write_bytes(b"png")
    assert [p.name for p in scan_inputs(tmp_path / "s.obj")] == ["s.obj", "s.mtl", "skin tone.png"]


# --------------------------------------------------------------------------- numbers Blender would misread

@pytest.mark.parametrize("token,why", [("1e400", "float32"), ("4e38", "float32"), ("-3.5E+38", "float32"),
                                       ("1" * 40, "float32"), ("nan", "NaN"), ("-Infinity", "NaN"),
                                       ("3.4e38", None), ("1e-400", None), ("0." + "0" * 60 + "1", None),
                                       ("12", None), ("vertex", None)])
def test_bad_tokens(token, why):
    got = bad_token(token.encode())
    assert (got is None) if why is None else (why in got)


def test_the_scanner_finds_the_line_in_a_large_file(tmp_path):
    """Chunks end at newlines: a bad value far into a file is found on its own line, and
    exponents that fit (e+37, e-45) or words in comments are not taken for one."""
    rng = np.random.default_rng(0)
    lines = [f"v {x:.6e} {y:.6e} {z:.6e}" for x, y, z in rng.normal(size=(60_000, 3)) * 1e37]
    lines[45_123] = "v 0.5 3.5e38 0.1"
    path = tmp_path / "big.obj"
    path.write_text("# made by scanner e99 inf-mode\n" + "\n".join(lines) + "\n")

    def check(line, index):
        tokens = line.split()
        return ("x", bad_token(tokens[2])) if tokens[:1] == [b"v"] and bad_token(tokens[2]) else None

    import shert_addon.core.inputs.text_numbers as tn

    chunk, tn.CHUNK = tn.CHUNK, 1 << 16  # many chunks
    try:
        assert first_bad_line(path, 0, check)[0] == 45_124
    finally:
        tn.CHUNK = chunk


# --------------------------------------------------------------------------- geometry first

def test_people_pass_the_geometry_checks(anny_body):
    """No false alarm on people: tight and realistic synthetic scans (hair, hoods, skirts,
    holes), in metres and in millimetres."""
    from shert_addon.core.inputs.scan_geometry import check_geometry
    from shert_addon.devkit.realistic import make_realistic_subject
    from shert_addon.devkit.subjects import make_subject

    scans = [make_subject(anny_body, seed=3, scan_triangles=8_000).scan]
    scans += [make_realistic_subject(anny_body, seed, 8_000).scan for seed in (2000, 2004, 2007)]
    for scan in scans:
        check_geometry(scan.vertices, scan.faces)
        check_geometry(scan.vertices * 1000.0, scan.faces, "mm")


def test_an_upright_person_is_not_called_upside_down(anny_body):
    from shert_addon.core.inputs.scan_checks import ScanFrame
    from shert_addon.core.inputs.scan_orientation import orientation_problem
    from shert_addon.devkit.subjects import make_subject

    scan = make_subject(anny_body, seed=4, scan_triangles=8_000).scan
    assert orientation_problem(anny_body, scan.vertices, scan.faces, ScanFrame()) is None
    said = orientation_problem(anny_body, scan.vertices * [-1.0, 1.0, -1.0], scan.faces, ScanFrame())
    assert said is not None and "upside down" in said


def test_a_few_stray_vertices_but_not_a_floor_are_outliers():
    from shert_addon.core.inputs.scan_geometry import check_outliers

    rng = np.random.default_rng(1)
    person = rng.normal(size=(5000, 3)) * [0.2, 0.15, 0.5]
    floor = np.array([[-5.0, -5.0, -1.0], [5.0, -5.0, -1.0], [5.0, 5.0, -1.0], [-5.0, 5.0, -1.0]])
    check_outliers(np.vstack([person, floor]))  # a large floor is the fit's to remove, not an outlier
    with pytest.raises(ScanError, match="2 outlier vertices"):
        check_outliers(np.vstack([person, [[1e6, 0, 0], [0, 0, -4e5]]]))


# --------------------------------------------------------------------------- a full disk

def test_an_exporters_traceback_becomes_its_cause():
    from shert_addon.blender.io import _one_line

    text = ("Error: Python: Traceback (most recent call last):\n  File \"export.py\", line 117, in save\n"
            "    file.write(binary)\nOSError: [Errno 28] No space left on device\nLocation: ops.py:109")
    assert _one_line(RuntimeError(text)) == "No space left on device"
    assert _one_line(RuntimeError("Error: Cannot open file x.blend for writing")) == \
        "Cannot open file x.blend for writing"


FULL_DISK = r'''
import subprocess, sys
from pathlib import Path
import bpy
from shert_addon.blender.io import export_objects
folder = Path(sys.argv[1])
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.mesh.primitive_uv_sphere_add(segments=256, ring_count=128)
for ext in (".glb", ".blend", ".obj", ".fbx"):
    try:
        export_objects([bpy.context.active_object], folder / f"r{ext}")
        print(ext, "WROTE")
    except ValueError as e:
        print(ext, e)
'''


def test_a_full_disk_is_said_and_leaves_nothing(tmp_path):
    """On a 200 kB file system every exporter fails; each says no space is left (some of
    Blender's writers report success with a cut-short file) and leaves no file behind."""
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        proc = subprocess.run([sys.executable, "-c", FULL_DISK, str(mount)], capture_output=True, text=True,
                              timeout=120, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        import re

        for ext in (".glb", ".blend", ".obj", ".fbx"):  # (Blender's own messages may share the line)
            assert re.search(rf"\{ext} could not write [^\n]*no space left on device", proc.stdout, re.I), proc.stdout
        assert "WROTE" not in proc.stdout
        assert not list(mount.iterdir())
    finally:
        subprocess.run(["umount", str(mount)], check=False)


# --------------------------------------------------------------------------- the command line's own words

def test_dash_dash_ends_the_options_except_after_blenders_own():
    from shert_addon import cli

    user = ["register", "--out", "r.glb", "--", "-scan.ply"]
    assert cli.command_line(["python -m shert_addon", *user]) == user  # argparse reads the "--"
    assert cli.command_line(["blender", "-b", "-P", "shert_addon/cli.py", "--", *user]) == user
    assert cli.command_line(["cli.py", "--", "register", "x.obj"]) == ["register", "x.obj"]
    assert cli._dash_values(["fit", "s.obj", "--facing", "-Y", "--", "--facing", "-X"]) == \
        ["fit", "s.obj", "--facing=-Y", "--", "--facing", "-X"]


def test_files_blenders_exporters_write_pass_the_checks(tmp_path):
    """No false alarm on good files: a mesh as every exporter writes it (OBJ with its .mtl, PLY
    ASCII and binary, STL ASCII and binary, GLB, glTF with its .bin) passes, and is read back."""
    import bpy

    from shert_addon.blender.io import import_mesh_file
    from shert_addon.core.inputs.scan_files import check_scan_file

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16, radius=0.8)
    exports = {
        "s.obj": lambda p: bpy.ops.wm.obj_export(filepath=p, export_materials=True),
        "s_ascii.ply": lambda p: bpy.ops.wm.ply_export(filepath=p, ascii_format=True),
        "s_binary.ply": lambda p: bpy.ops.wm.ply_export(filepath=p, ascii_format=False),
        "s_ascii.stl": lambda p: bpy.ops.wm.stl_export(filepath=p, ascii_format=True),
        "s_binary.stl": lambda p: bpy.ops.wm.stl_export(filepath=p, ascii_format=False),
        "s.glb": lambda p: bpy.ops.export_scene.gltf(filepath=p, export_format="GLB"),
        "s.gltf": lambda p: bpy.ops.export_scene.gltf(filepath=p, export_format="GLTF_SEPARATE"),
    }
    for name, export in exports.items():
        export(str(tmp_path / name))
        check_scan_file(tmp_path / name)
        assert len(import_mesh_file(tmp_path / name)["faces"]) >= 512, name
