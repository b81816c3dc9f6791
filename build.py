"""Build the SHERT Blender extension: ``python build.py [--out dist/] [--platforms linux-x64,...]``.

Stages ``build/staging`` (the add-on package at the top level, the body asset under
``assets/``, MediaPipe Pose's two model files with their NOTICE and licence under
``assets/mediapipe_pose/`` (taken from the pinned mediapipe wheel; the add-on runs them
with its own runtime), LICENSE, every platform's downloaded runtime wheels under
``wheels/`` and a manifest listing the platforms and wheels), then packs it with Blender's own extension
builder (the ``blender_ext.py`` that ``blender --command extension build --split-platforms``
runs, shipped with the bpy module) into one zip per platform,
``<out>/shert-<version>-<platform>.zip`` (linux_x64, windows_x64, macos_arm64, macos_x64),
each with that platform's wheels only. Wheels are cached in ``build/wheel-cache/<platform>``,
so a second build is offline.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
CACHE = ROOT / "build" / "wheel-cache"
STAGING = ROOT / "build" / "staging"
# Runtime wheels for CPython 3.11 (Blender 4.2-5.x). Not numpy (Blender ships it), not torch
# (optional, installed by the user), not bpy or pytest.
WHEELS = ["embreex==4.4.0.post1", "qdldl==0.1.9.post1", "scipy==1.17.1", "xatlas==0.0.11"]  # xatlas: UVs of SMPL-X files without any
# Blender platform -> pip --platform tags. Every pin has a cp311 wheel on all four (PyPI, checked with
# pip download): linux manylinux_2_28 (embreex, scipy; xatlas 2_17; Blender 4.2+ needs glibc 2.28 too),
# windows win_amd64, macOS arm64 (embreex macosx_13_0, scipy 14_0, xatlas 11_0), macOS x64 (embreex
# macosx_13_0, scipy 14_0, xatlas 10_14; qdldl: manylinux_2_28, win_amd64, macosx_11_0 / 10_9): so the
# macOS zips need macOS 14+. pip expands a macosx_15_0
# tag to every older macOS version.
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_15_0_arm64"],
    "macos-x64": ["macosx_15_0_x86_64"],
}
PLATFORM = "linux-x64"  # the one the tests install and run here
# The keypoint detector's models: MediaPipe Pose (Google, Apache-2.0), read from the pinned wheel
# (the linux one; the files are the same in every platform's wheel) into every zip's
# assets/mediapipe_pose/. Pinned by content, so a different file stops the build.
POSE_MODEL_WHEEL = "mediapipe==0.10.14"
POSE_MODELS = {
    "mediapipe/modules/pose_detection/pose_detection.tflite":
        "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c",
    "mediapipe/modules/pose_landmark/pose_landmark_full.tflite":
        "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
}
POSE_NOTICE = """MediaPipe Pose models
=====================

pose_detection.tflite and pose_landmark_full.tflite are MediaPipe's Pose models
(BlazePose detector and full landmark model), Copyright Google LLC, licensed under the
Apache License, Version 2.0 (the LICENSE file here). They are copied unchanged from the
mediapipe {version} wheel ({wheel}). SHERT runs them with its own numpy TFLite runtime
(core/pose); no MediaPipe code is included.
"""
# devkit (virtual scanner, demo, benchmarks) is development tooling: the add-on never imports it.
EXCLUDE = shutil.ignore_patterns("__pycache__", "*.pyc", "tests", "devkit")


def cached_wheel(req: str, platform: str = PLATFORM) -> Path | None:
    name, version = req.split("==")
    hits = sorted((CACHE / platform).glob(f"{name.replace('-', '_')}-{version}-*.whl"))
    return hits[0] if hits else None


def fetch_wheels(platform: str = PLATFORM, wheels: list[str] = WHEELS) -> list[Path]:
    """Download the pinned ``wheels`` of one Blender platform into its cache folder (only
    those not there yet). SystemExit when a wheel cannot be had (offline, or none published)."""
    missing = [r for r in wheels if cached_wheel(r, platform) is None]
    if missing:
        folder = CACHE / platform
        folder.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
               "--python-version", "3.11", "--implementation", "cp", "-d", str(folder)]
        for p in PLATFORMS[platform]:
            cmd += ["--platform", p]
        if subprocess.run(cmd + missing).returncode != 0:
            raise SystemExit(f"wheel download failed for {platform}: {missing} (offline? see build/wheel-cache)")
    found = [cached_wheel(r, platform) for r in wheels]
    if None in found:
        raise SystemExit(f"wheel download failed for {platform}: {wheels}")
    return found


def pose_model_files() -> dict[str, bytes]:
    """{file name: bytes} for ``assets/mediapipe_pose/``: the two Pose models, checked
    against their pinned SHA-256, the wheel's Apache-2.0 LICENSE and a NOTICE, from the
    pinned (cached) mediapipe wheel. SystemExit when the wheel or a file does not match."""
    wheel = fetch_wheels(PLATFORM, [POSE_MODEL_WHEEL])[0]
    name, version = POSE_MODEL_WHEEL.split("==")
    with zipfile.ZipFile(wheel) as z:
        metadata = z.read(f"{name}-{version}.dist-info/METADATA").decode()
        if f"\nVersion: {version}\n" not in metadata:
            raise SystemExit(f"{wheel.name}: its METADATA is not version {version}")
        files = {}
        for member, digest in POSE_MODELS.items():
            data = z.read(member)
            if hashlib.sha256(data).hexdigest() != digest:
                raise SystemExit(f"{wheel.name}: {member} is not the pinned model (sha256 differs)")
            files[Path(member).name] = data
        files["LICENSE"] = z.read(f"{name}-{version}.dist-info/LICENSE")
    files["NOTICE"] = POSE_NOTICE.format(version=version, wheel=wheel.name).encode()
    return files


def stage(wheels: list[Path], platforms: list[str], pose_models: dict[str, bytes]) -> Path:
    """Fill the staging folder; returns its manifest path."""
    shutil.rmtree(STAGING, ignore_errors=True)
    shutil.copytree(ROOT / "shert_addon", STAGING, ignore=EXCLUDE)
    (STAGING / "assets").mkdir()
    shutil.copy2(ROOT / "assets" / "anny_body.npz", STAGING / "assets")
    (STAGING / "assets" / "mediapipe_pose").mkdir()
    for name, data in pose_models.items():
        (STAGING / "assets" / "mediapipe_pose" / name).write_bytes(data)
    if (ROOT / "assets" / "completion_unet.pt").exists():  # learned completion weights (~2 MB; torch optional)
        shutil.copy2(ROOT / "assets" / "completion_unet.pt", STAGING / "assets")
    if (ROOT / "assets" / "refinement_unet.pt").exists():  # learned refinement weights (~2 MB; torch optional)
        shutil.copy2(ROOT / "assets" / "refinement_unet.pt", STAGING / "assets")
    shutil.copy2(ROOT / "LICENSE", STAGING)
    (STAGING / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, STAGING / "wheels")
    text = (ROOT / "blender_manifest.toml").read_text()
    listing = "wheels = [\n" + "".join(f'  "./wheels/{w.name}",\n' for w in wheels) + "]"
    text, n = re.subn(r"^wheels = \[[^\]]*\]", listing, text, count=1, flags=re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml needs a top-level 'wheels = [...]' line")
    text, n = re.subn(r"^platforms = \[[^\]]*\]", "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]",
                      text, count=1, flags=re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml needs a top-level 'platforms = [...]' line")
    manifest = STAGING / "blender_manifest.toml"
    manifest.write_text(text)
    return manifest


def validate(manifest: Path, platforms: list[str] | None = None) -> dict:
    data = tomllib.loads(manifest.read_text())
    for key in ("schema_version", "id", "version", "name", "tagline", "maintainer", "type",
                "blender_version_min", "license"):
        if not data.get(key):
            raise SystemExit(f"manifest: missing {key}")
    if len(data["tagline"]) > 64:
        raise SystemExit("manifest: tagline longer than 64 characters")
    if data.get("platforms") != (platforms or list(PLATFORMS)):
        raise SystemExit(f"manifest: platforms must be {platforms or list(PLATFORMS)}")
    if set(data.get("permissions", {})) - {"files", "network", "clipboard", "camera", "microphone"}:
        raise SystemExit("manifest: unknown permission")
    for w in data.get("wheels", []):
        if not (manifest.parent / w).is_file():
            raise SystemExit(f"manifest: wheel missing: {w}")
    return data


def blender_packer() -> Path | None:
    """Blender's extension CLI as shipped inside the bpy module, if present."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        hits = sorted(Path(loc).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if hits:
            return hits[-1]
    return None


def zip_name(data: dict, platform: str) -> str:
    return f"{data['id']}-{data['version']}-{platform.replace('-', '_')}.zip"


def wheel_platform(wheel: str) -> set[str]:
    """The Blender platforms a wheel file name's platform tag serves (linux-x64, windows-x64,
    macos-arm64, macos-x64; a universal2 wheel serves both macOS ones)."""
    tags = Path(wheel).name[:-4].split("-")[-1].split(".")
    out = set()
    for tag in tags:
        if tag.startswith(("manylinux", "musllinux", "linux")) and tag.endswith("x86_64"):
            out.add("linux-x64")
        elif tag == "win_amd64":
            out.add("windows-x64")
        elif tag.startswith("macosx_"):
            if tag.endswith(("arm64", "universal2")):
                out.add("macos-arm64")
            if tag.endswith(("x86_64", "universal2")):
                out.add("macos-x64")
    return out


def pack(out: Path, data: dict) -> list[Path]:
    """One zip per platform of the staged manifest: Blender's builder with --split-platforms
    (each zip gets that platform's wheels and a generated ``[build.generated]`` section naming
    the platform and its wheels), or the same layout written by hand when bpy is absent."""
    platforms = list(data["platforms"])
    zips = [out / zip_name(data, p) for p in platforms]
    for z in zips:
        z.unlink(missing_ok=True)
    packer = blender_packer()
    if packer is not None:
        subprocess.run([sys.executable, str(packer), "build", "--source-dir", str(STAGING),
                        "--output-dir", str(out), "--split-platforms"], check=True)
    else:  # no bpy here: same layout, written by hand
        manifest = (STAGING / "blender_manifest.toml").read_text()
        for platform, zip_path in zip(platforms, zips):
            mine = [w for w in data.get("wheels", []) if platform in wheel_platform(w)]
            generated = (f'\n\n[build.generated]\nplatforms = ["{platform}"]\nwheels = ['
                         + ", ".join(f'"{w}"' for w in mine) + "]\n")
            with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_DEFLATED) as z:
                for f in sorted(STAGING.rglob("*")):
                    rel = f.relative_to(STAGING).as_posix()
                    if not f.is_file() or (rel.startswith("wheels/") and f"./{rel}" not in mine):
                        continue
                    if rel == "blender_manifest.toml":
                        z.writestr(rel, manifest + generated)
                        continue
                    stored = f.suffix in (".whl", ".npz", ".tflite")
                    z.write(f, rel, compress_type=zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED)
    missing = [z for z in zips if not z.is_file()]
    if missing:
        raise SystemExit(f"packing failed: {', '.join(map(str, missing))} not written")
    return zips


def main(argv: list[str] | None = None) -> list[Path]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default dist/)")
    ap.add_argument("--platforms", default=",".join(PLATFORMS),
                    help=f"comma-separated Blender platforms (default all: {','.join(PLATFORMS)})")
    args = ap.parse_args(argv)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    unknown = sorted(set(platforms) - set(PLATFORMS))
    if unknown or not platforms:
        raise SystemExit(f"--platforms: unknown {unknown}: use {', '.join(PLATFORMS)}")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    wheels = [w for p in platforms for w in fetch_wheels(p)]
    data = validate(stage(wheels, platforms, pose_model_files()), platforms)
    zips = pack(out, data)
    for zip_path in zips:
        print(f"{zip_path} {zip_path.stat().st_size / 2**20:.1f} MiB")
    return zips


if __name__ == "__main__":
    main()
