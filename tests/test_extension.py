"""The packaged extension: build the zip, install it with Blender's own extension installer
into a throw-away user config, and drive the operators as an artist would."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

import build

ROOT = Path(__file__).resolve().parents[1]
PKG = "bl_ext.user_default.shert"

# Runs in a fresh Python with the isolated user config; prints one "RESULT {json}" line.
DRIVER = r'''
import json, os, sys, time
from pathlib import Path
import numpy as np
import bpy, addon_utils

zip_path, tmp = sys.argv[1], Path(sys.argv[2]).resolve()
out = {}

def under_tmp(p):
    return Path(p).resolve().is_relative_to(tmp)

# 1. the user config really is the temporary one
ext_dir = bpy.utils.user_resource("EXTENSIONS")
repo = next(r for r in bpy.context.preferences.extensions.repos if r.module == "user_default")
assert under_tmp(ext_dir) and under_tmp(repo.directory), (ext_dir, repo.directory)
assert under_tmp(bpy.utils.user_resource("CONFIG")) and under_tmp(bpy.utils.user_resource("SCRIPTS"))
assert "shert_addon" not in sys.modules
out["online_access"] = bpy.app.online_access

# 2. install from disk with Blender's installer, enabled on install
t = time.perf_counter()
res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
out["install_s"] = time.perf_counter() - t
assert res == {"FINISHED"}, res
assert "PKG" in bpy.context.preferences.addons, [a.module for a in bpy.context.preferences.addons]
assert addon_utils.check("PKG") == (True, True), addon_utils.check("PKG")
mod = sys.modules["PKG"]
assert under_tmp(mod.__file__), mod.__file__
site = Path(ext_dir) / ".local" / "lib" / "python{}.{}".format(*sys.version_info[:2]) / "site-packages"
for name in ("scipy", "embreex", "xatlas"):  # unpacked by Blender from the zip's wheels
    assert (site / name).is_dir() or any(site.glob(name + ".cpython-*.so")), sorted(p.name for p in site.glob("*"))
assert not (site / "numpy").exists()
print(f"STEP installed and enabled in {out['install_s']:.1f} s", flush=True)

# 3. settings and Add Body
scene = bpy.context.scene
assert {"ANNY", "SMPLX"} <= set(scene.shert.bl_rna.properties["body_model"].enum_items.keys())
scene.shert.body_model = "ANNY"
assert bpy.ops.shert.add_body() == {"FINISHED"}
rig = bpy.context.view_layer.objects.active
assert rig is not None and rig.type == "ARMATURE" and rig.select_get()
skins = [c for c in rig.children if c.type == "MESH"
         and any(m.type == "ARMATURE" and m.object == rig for m in c.modifiers)]
assert skins, [c.name for c in rig.children]
body = skins[0]
print("STEP body added", flush=True)

def world_mesh(obj):
    """Evaluated vertices (world), vertex normals (world) and triangles of ``obj``."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    me.calc_loop_triangles()
    n = len(me.vertices)
    co, nor = np.empty(n * 3, np.float32), np.empty(n * 3, np.float32)
    me.vertices.foreach_get("co", co)
    me.vertices.foreach_get("normal", nor)
    tris = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    ev.to_mesh_clear()
    m = np.array(ev.matrix_world, dtype=np.float64)
    co = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    nor = nor.reshape(-1, 3) @ np.linalg.inv(m[:3, :3])
    nor /= np.linalg.norm(nor, axis=1, keepdims=True)
    return co, nor, tris.reshape(-1, 3)

# 4. a synthetic scan: the body inflated 5 mm along its normals, cut by a plane at the feet
co, nor, tris = world_mesh(body)
co = co + 0.005 * nor
keep = co[:, 2] > co[:, 2].min() + 0.01
tris = tris[keep[tris].all(axis=1)]
used = np.unique(tris)
remap = np.full(len(co), -1, np.int64)
remap[used] = np.arange(len(used))
scan_me = bpy.data.meshes.new("scan")
scan_me.from_pydata(co[used].tolist(), [], remap[tris].tolist())
scan_me.validate()
scan = bpy.data.objects.new("scan", scan_me)
scene.collection.objects.link(scan)
scan_pts, _, scan_tris = world_mesh(scan)
out["scan_vertices"] = len(scan_pts)

# 5. Register: scan selected, body armature active
for o in bpy.context.selected_objects:
    o.select_set(False)
scan.select_set(True)
rig.select_set(True)
bpy.context.view_layer.objects.active = rig
before = set(bpy.data.objects)
t = time.perf_counter()
res = bpy.ops.shert.register_scan()
out["register_s"] = time.perf_counter() - t
print(f"STEP registered in {out['register_s']:.1f} s", flush=True)
assert res == {"FINISHED"}, res
new = [o for o in bpy.data.objects if o not in before]
results = [o for o in new if o.type == "MESH" and o.name.endswith("_shert")]
assert len(results) == 1, [o.name for o in new]
obj = results[0]
assert obj.parent == rig
assert any(m.type == "ARMATURE" and m.object == rig for m in obj.modifiers), [m.type for m in obj.modifiers]
assert len(obj.data.uv_layers) >= 1
groups = [g.name for g in obj.vertex_groups]
bones = {b.name for b in rig.data.bones}
assert sorted(g for g in groups if g in bones) == sorted(bones), (len(groups), len(bones))
out["extra_vertex_groups"] = [g for g in groups if g not in bones]  # e.g. the hole / completed masks
assert len(out["extra_vertex_groups"]) <= 4, out["extra_vertex_groups"]

# 6. the result lies on the scan: nearest of a dense sampling of the scan triangles
#    (a barycentric grid, 4 steps per edge: spacing ~3 mm)
from scipy.spatial import cKDTree
bary = np.array([(i, j, 4 - i - j) for i in range(5) for j in range(5 - i)], np.float32) / 4
samples = np.einsum("sk,tkd->tsd", bary, scan_pts[scan_tris]).reshape(-1, 3)
res_pts = world_mesh(obj)[0]
d = cKDTree(samples).query(res_pts)[0]
out.update(result_vertices=len(res_pts), dist_median_mm=1e3 * float(np.median(d)),
           dist_p95_mm=1e3 * float(np.percentile(d, 95)), dist_max_mm=1e3 * float(d.max()),
           dist_max_at=[round(float(x), 3) for x in res_pts[d.argmax()]],
           far_fraction=float(np.mean(d > 0.01)), scan_min_z=round(float(scan_pts[:, 2].min()), 3))
assert out["dist_p95_mm"] < 10.0, out
print("RESULT " + json.dumps(out), flush=True)
# Leave without interpreter teardown: the bpy module of Blender 4.2 segfaults at exit once any
# property has an update callback (five lines reproduce it without the add-on; 5.0 does not;
# README "Supported platforms and versions"). Everything above has run and been checked.
sys.stderr.flush()
os._exit(0)
'''.replace("PKG", PKG)


PLATFORM_TAGS = {  # Blender platform -> what its wheels' platform tags must look like
    "linux-x64": lambda t: t.startswith("manylinux") and t.endswith("_x86_64"),
    "windows-x64": lambda t: t == "win_amd64",
    "macos-arm64": lambda t: t.startswith("macosx_") and t.endswith(("_arm64", "_universal2")),
    "macos-x64": lambda t: t.startswith("macosx_") and t.endswith(("_x86_64", "_universal2")),
}


@pytest.fixture(scope="module")
def zips(tmp_path_factory) -> dict[str, Path]:
    """Every platform's zip, from one build. Offline without cached wheels for the other
    platforms, only linux-x64 is built (and the other platforms' checks skip, saying so)."""
    out = tmp_path_factory.mktemp("dist")
    try:
        paths = build.main(["--out", str(out)])
    except SystemExit as exc:
        if "wheel download failed" not in str(exc):
            raise
        paths = build.main(["--out", str(out), "--platforms", build.PLATFORM])
    return {p: out / f"shert-0.1.0-{p.replace('-', '_')}.zip" for p in build.PLATFORMS
            if (out / f"shert-0.1.0-{p.replace('-', '_')}.zip") in paths}


@pytest.fixture(scope="module")
def zip_path(zips) -> Path:
    return zips[build.PLATFORM]


def test_zip_layout(zip_path):
    assert zip_path.name == "shert-0.1.0-linux_x64.zip"
    with zipfile.ZipFile(zip_path) as z:
        names = set(z.namelist())
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert {"blender_manifest.toml", "__init__.py", "LICENSE", "assets/anny_body.npz",
            "core/body/anny.py"} <= names
    # the keypoint detector's models (MediaPipe Pose, Apache-2.0) with their notice and licence
    pose = {f"assets/mediapipe_pose/{n}" for n in ("pose_detection.tflite", "pose_landmark_full.tflite",
                                                    "NOTICE", "LICENSE")}
    assert pose <= names
    with zipfile.ZipFile(zip_path) as z:
        assert z.read("assets/mediapipe_pose/pose_detection.tflite")[4:8] == b"TFL3"
        assert b"Apache License" in z.read("assets/mediapipe_pose/NOTICE") + z.read("assets/mediapipe_pose/LICENSE")
    assert not any("__pycache__" in n or n.endswith(".pyc") or n.startswith("tests/") for n in names)
    assert "services/scene.py" in names and not any(n.startswith("devkit/") for n in names)  # tooling left out
    assert manifest["id"] == "shert" and manifest["version"] == "0.1.0" and manifest["type"] == "add-on"
    assert len(manifest["tagline"]) <= 64 and manifest["build"]["generated"]["platforms"] == ["linux-x64"]
    assert set(manifest["permissions"]) == {"files"}
    wheels = manifest["build"]["generated"]["wheels"]
    assert {Path(w).name.split("-")[0] for w in wheels} == {"embreex", "qdldl", "scipy", "xatlas"}
    assert all(w.removeprefix("./") in names for w in wheels)
    # Blender's own validator accepts the archive
    packer = build.blender_packer()
    assert packer is not None
    subprocess.run([sys.executable, str(packer), "validate", str(zip_path)], check=True)


def test_the_readme_states_the_zips_size(zip_path):
    """The README's "(about N MiB)" for ``build.py --platforms linux-x64`` is this zip's size (5 %)."""
    import re

    stated = re.search(r"--platforms linux-x64 +# only this one \(about (\d+) MiB\)", (ROOT / "README.md").read_text())
    assert stated, "the README's build line no longer states the zip's size"
    size = zip_path.stat().st_size / 2**20
    assert abs(size - int(stated.group(1))) <= 0.05 * size, f"the zip is {size:.1f} MiB"


def test_the_readme_zip_table_states_every_zips_size(zips):
    """"What each zip carries": each platform's row states its zip's size (within 2 %)."""
    import re

    text = (ROOT / "README.md").read_text()
    for platform, path in zips.items():
        row = re.search(rf"^\| {platform.replace('-', '_')} \| ([0-9.]+) MiB \|", text, re.M)
        assert row, f"no README row for the {platform} zip"
        size = path.stat().st_size / 2**20
        assert abs(size - float(row.group(1))) <= 0.02 * size, f"the {platform} zip is {size:.1f} MiB"


@pytest.mark.parametrize("platform", list(build.PLATFORMS))
def test_every_platform_zip_has_its_own_wheels(zips, platform):
    """One zip per platform (Blender's --split-platforms): its generated manifest names that
    platform and exactly the zip's wheels, one per runtime dependency, each a CPython 3.11
    wheel whose platform tag fits; Blender's validator accepts it."""
    if platform not in zips:
        pytest.skip(f"offline: no cached {platform} wheels (build/wheel-cache/{platform})")
    path = zips[platform]
    with zipfile.ZipFile(path) as z:
        names = set(z.namelist())
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    generated = manifest["build"]["generated"]
    assert generated["platforms"] == [platform]
    assert manifest["blender_version_min"] == "4.2.0"
    in_zip = sorted("./" + n for n in names if n.startswith("wheels/"))
    assert sorted(generated["wheels"]) == in_zip
    pins = {r.split("==")[0]: r.split("==")[1] for r in build.WHEELS}
    assert sorted(Path(w).name.split("-")[0] for w in in_zip) == sorted(pins)  # one of each
    for w in in_zip:
        name, version, python, abi, tags = Path(w).name[:-4].split("-")
        assert version == pins[name] and python == "cp311" and abi == "cp311", w
        assert any(PLATFORM_TAGS[platform](t) for t in tags.split(".")), w
        assert not any(PLATFORM_TAGS[other](t) for other in PLATFORM_TAGS if other != platform
                       and not (platform.startswith("macos") and other.startswith("macos")) for t in tags.split("."))
    subprocess.run([sys.executable, str(build.blender_packer()), "validate", str(path)], check=True)


def test_hand_written_zip_matches_blenders(zips, tmp_path, monkeypatch):
    """Without bpy, build.py writes the same per-platform layout itself: same files, same
    generated platform and wheels, and Blender's validator accepts it."""
    packer = build.blender_packer()
    monkeypatch.setattr(build, "blender_packer", lambda: None)
    mine = build.main(["--out", str(tmp_path), "--platforms", "linux-x64,macos-arm64"])
    for path in mine:
        platform = next(p for p in build.PLATFORMS if path.name.endswith(p.replace("-", "_") + ".zip"))
        with zipfile.ZipFile(path) as a, zipfile.ZipFile(zips.get(platform, path)) as b:
            assert sorted(a.namelist()) == sorted(b.namelist())
            ga = tomllib.loads(a.read("blender_manifest.toml").decode())["build"]["generated"]
            gb = tomllib.loads(b.read("blender_manifest.toml").decode())["build"]["generated"]
            assert ga == gb and ga["platforms"] == [platform]
        subprocess.run([sys.executable, str(packer), "validate", str(path)], check=True)


def test_rebuild_is_offline(zip_path, monkeypatch):
    real_run = subprocess.run

    def no_pip(cmd, *args, **kwargs):
        assert "pip" not in cmd, "second build must use build/wheel-cache"
        return real_run(cmd, *args, **kwargs)

    monkeypatch.setattr(build.subprocess, "run", no_pip)
    assert zip_path in build.main(["--out", str(zip_path.parent)])


def run_driver(python: str, zip_path: Path, tmp_path: Path, timeout: float = 200) -> dict:
    """Install ``zip_path`` with the Blender (bpy module) of ``python`` into a throw-away user
    config under ``tmp_path`` and run DRIVER (Add Body, Register); returns its RESULT dict.
    AssertionError with the log's tail when it fails. Also used by scripts/check_blender42.sh."""
    cfg = tmp_path / "blender"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # bpy 4.2 and 5.0 honour these; RESOURCES alone moves config/scripts/extensions/datafiles too
    for name in ("RESOURCES", "CONFIG", "SCRIPTS", "EXTENSIONS", "DATAFILES"):
        env[f"BLENDER_USER_{name}"] = str(cfg / name.lower())
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    proc = subprocess.run([python, str(driver), str(zip_path), str(cfg)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout)
    log = proc.stdout[-6000:] + proc.stderr[-6000:]
    assert proc.returncode == 0, f"exit code {proc.returncode}\n{log}"
    return json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[7:])


def test_install_and_register(zip_path, tmp_path):
    result = run_driver(sys.executable, zip_path, tmp_path)
    print(f"\ninstall {result['install_s']:.1f} s, register {result['register_s']:.1f} s, "
          f"scan {result['scan_vertices']} -> result {result['result_vertices']} vertices, "
          f"distance to scan median {result['dist_median_mm']:.2f} mm, p95 {result['dist_p95_mm']:.2f} mm, "
          f"max {result['dist_max_mm']:.2f} mm, online_access {result['online_access']}, "
          f"non-bone vertex groups {result['extra_vertex_groups']}, worst vertex at {result['dist_max_at']} "
          f"(scan lowest z {result['scan_min_z']}), {100 * result['far_fraction']:.2f}% of vertices > 1 cm")
