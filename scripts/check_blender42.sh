#!/usr/bin/env bash
# Install and run the built extension (Add Body, Register: tests/test_extension.py's driver) on the
# bpy module of Blender 4.2 LTS, in its own .venv42 (requirements-blender42.txt). Not part of the
# default test run (it would double the extension test); the 5.0 run is tests/test_extension.py.
#   bash scripts/check_blender42.sh            # after bash scripts/setup.sh
#   BPY_VERSION=4.2.0 bash scripts/check_blender42.sh   # another 4.2.x patch release
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
VENV=${VENV42:-.venv42}
[ -x .venv/bin/python ] || bash scripts/setup.sh
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
want=$(sha1sum requirements-blender42.txt | cut -d' ' -f1)${BPY_VERSION:+-$BPY_VERSION}
if [ "$(cat "$VENV/.requirements.sha" 2>/dev/null)" != "$want" ]; then
  if [ -n "${BPY_VERSION:-}" ]; then
    "$VENV/bin/python" -m pip install -q "bpy==$BPY_VERSION" numpy==1.26.4
  else
    "$VENV/bin/python" -m pip install -q -r requirements-blender42.txt
  fi
  echo "$want" > "$VENV/.requirements.sha"
fi
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
.venv/bin/python build.py --out "$out/dist" --platforms linux-x64 >/dev/null
"$VENV/bin/python" -c "import bpy, sys; print('shert: checking on Blender', bpy.app.version_string, 'Python', sys.version.split()[0])"
PYTHONPATH=tests:. .venv/bin/python - "$VENV/bin/python" "$out" <<'PY'
import os
import sys
from pathlib import Path
from test_extension import run_driver

python, out = os.path.abspath(sys.argv[1]), Path(sys.argv[2])  # abspath: a venv python is a symlink
r = run_driver(python, out / "dist" / "shert-0.1.0-linux_x64.zip", out, timeout=400)
print(f"shert: installed in {r['install_s']:.1f} s, Add Body ok, registered in {r['register_s']:.1f} s: "
      f"{r['result_vertices']} vertices, distance to the scan median {r['dist_median_mm']:.2f} mm, "
      f"p95 {r['dist_p95_mm']:.2f} mm")
PY
