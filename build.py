"""Build the SHERT Blender extension: ``python build.py [--out dist/]``.

Stages ``build/staging`` (the add-on package at the top level, the body asset under
``assets/``, LICENSE, the downloaded runtime wheels under ``wheels/`` and a manifest
listing them), then packs it with Blender's own extension builder (the ``blender_ext.py``
that ``blender --command extension build`` runs, shipped with the bpy module) into
``<out>/shert-<version>-linux_x64.zip``. Wheels are cached in ``build/wheel-cache``,
so a second build is offline.
"""
from __future__ import annotations

import argparse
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
# Runtime wheels for linux-x64 / CPython 3.11. Not numpy (Blender ships it), not torch
# (optional, installed by the user), not bpy or pytest.
WHEELS = ["embreex==4.4.0.post1", "scipy==1.17.1", "xatlas==0.0.11"]  # xatlas: UVs of SMPL-X files without any
PLATFORM = "linux-x64"
# Blender 4.2+ needs glibc 2.28, and embreex / scipy only publish manylinux_2_28 wheels (xatlas: 2_17).
PIP_PLATFORMS = ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"]
# devkit (virtual scanner, demo, benchmarks) is development tooling: the add-on never imports it.
EXCLUDE = shutil.ignore_patterns("__pycache__", "*.pyc", "tests", "devkit")


def cached_wheel(req: str) -> Path | None:
    name, version = req.split("==")
    hits = sorted(CACHE.glob(f"{name.replace('-', '_')}-{version}-*.whl"))
    return hits[0] if hits else None


def fetch_wheels() -> list[Path]:
    """Download the pinned wheels into the cache (only those not there yet)."""
    missing = [r for r in WHEELS if cached_wheel(r) is None]
    if missing:
        CACHE.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
               "--python-version", "3.11", "--implementation", "cp", "-d", str(CACHE)]
        for p in PIP_PLATFORMS:
            cmd += ["--platform", p]
        subprocess.run(cmd + missing, check=True)
    wheels = [cached_wheel(r) for r in WHEELS]
    if None in wheels:
        raise SystemExit(f"wheel download failed: {WHEELS}")
    return wheels


def stage(wheels: list[Path]) -> Path:
    """Fill the staging folder; returns its manifest path."""
    shutil.rmtree(STAGING, ignore_errors=True)
    shutil.copytree(ROOT / "shert_addon", STAGING, ignore=EXCLUDE)
    (STAGING / "assets").mkdir()
    shutil.copy2(ROOT / "assets" / "anny_body.npz", STAGING / "assets")
    if (ROOT / "assets" / "completion_unet.pt").exists():  # learned completion weights (~2 MB; torch optional)
        shutil.copy2(ROOT / "assets" / "completion_unet.pt", STAGING / "assets")
    shutil.copy2(ROOT / "LICENSE", STAGING)
    (STAGING / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, STAGING / "wheels")
    text = (ROOT / "blender_manifest.toml").read_text()
    listing = "wheels = [\n" + "".join(f'  "./wheels/{w.name}",\n' for w in wheels) + "]"
    text, n = re.subn(r"^wheels = \[[^\]]*\]", listing, text, count=1, flags=re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml needs a top-level 'wheels = [...]' line")
    manifest = STAGING / "blender_manifest.toml"
    manifest.write_text(text)
    return manifest


def validate(manifest: Path) -> dict:
    data = tomllib.loads(manifest.read_text())
    for key in ("schema_version", "id", "version", "name", "tagline", "maintainer", "type",
                "blender_version_min", "license"):
        if not data.get(key):
            raise SystemExit(f"manifest: missing {key}")
    if len(data["tagline"]) > 64:
        raise SystemExit("manifest: tagline longer than 64 characters")
    if data.get("platforms") != [PLATFORM]:
        raise SystemExit(f"manifest: platforms must be [{PLATFORM!r}]")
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


def pack(out: Path, data: dict) -> Path:
    zip_path = out / f"{data['id']}-{data['version']}-{PLATFORM.replace('-', '_')}.zip"
    zip_path.unlink(missing_ok=True)
    packer = blender_packer()
    if packer is not None:
        # --split-platforms names the zip <id>-<version>-linux_x64.zip and records the platform.
        subprocess.run([sys.executable, str(packer), "build", "--source-dir", str(STAGING),
                        "--output-dir", str(out), "--split-platforms"], check=True)
    else:  # no bpy here: same layout, written by hand
        with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(STAGING.rglob("*")):
                if f.is_file():
                    stored = f.suffix in (".whl", ".npz")
                    z.write(f, f.relative_to(STAGING).as_posix(),
                            compress_type=zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED)
    if not zip_path.is_file():
        raise SystemExit(f"packing failed: {zip_path} not written")
    return zip_path


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default dist/)")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    data = validate(stage(fetch_wheels()))
    zip_path = pack(out, data)
    print(f"{zip_path} {zip_path.stat().st_size / 2**20:.1f} MiB")
    return zip_path


if __name__ == "__main__":
    main()
