#!/usr/bin/env bash
# The built extension in a Blender with nothing else installed: its own venv per Blender version
# holding only the bpy module and the numpy Blender ships (nothing of .venv is importable: no
# torch, no mediapipe, no SciPy but the zip's), the linux zip built and installed with Blender's
# installer into a throw-away HOME and user config, SCAN imported, then the N-panel operators
# Fit Body to Scan -> Register (default settings) -> Register with the learned completion and one
# refinement pass, through bpy.ops. Prints one JSON line last, per Blender version and then a
# summary: keypoints_method, fit_method, fit_score, result_vertices, seconds, zip_mb, ...
#   bash scripts/check_extension_clean.sh [SCAN]            # Blender 5.0.1 and 4.2 LTS
#   BLENDERS=5.0 bash scripts/check_extension_clean.sh       # one of them (5.0 or 4.2)
# SCAN (.ply / .obj / .glb / .stl) defaults to a clothed subject of the realistic family
# (tools/write_synthetic_scan.py --family realistic). Exit code 1 when a check fails.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
[ -x .venv/bin/python ] || bash scripts/setup.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
scan=${1:-}
if [ -z "$scan" ]; then
  scan="$work/clothed.ply"
  .venv/bin/python tools/write_synthetic_scan.py --family realistic 60000 3001 "$scan" >&2
fi
scan=$(readlink -f "$scan")
.venv/bin/python build.py --out "$work/dist" --platforms linux-x64 >&2
zip="$work/dist/shert-0.1.0-linux_x64.zip"
clean_venv() {  # $1 folder, $2 requirements file
  if [ ! -x "$1/bin/python" ]; then "$PY" -m venv "$1"; fi
  local want
  want=$(sha1sum "$2" | cut -d' ' -f1)
  if [ "$(cat "$1/.requirements.sha" 2>/dev/null)" != "$want" ]; then
    "$1/bin/python" -m pip install -q -r "$2" >&2
    echo "$want" > "$1/.requirements.sha"
  fi
}
status=0
lines=()
for version in ${BLENDERS:-5.0 4.2}; do
  case "$version" in
    5.0) venv=build/clean-venv50; reqs=requirements-blender50-clean.txt ;;
    4.2) venv=${VENV42:-.venv42}; reqs=requirements-blender42.txt ;;
    *) echo "shert: error: unknown Blender version $version (use 5.0 or 4.2)" >&2; exit 2 ;;
  esac
  clean_venv "$venv" "$reqs"
  home="$work/home$version"
  mkdir -p "$home"
  set +e
  line=$(cd "$work" && env -i PATH=/usr/bin:/bin HOME="$home" \
         BLENDER_USER_RESOURCES="$home/blender" "$ROOT/$venv/bin/python" -I \
         "$ROOT/tools/clean_blender_driver.py" "$zip" "$scan" 2> "$work/driver$version.log" | tail -n 1)
  rc=$?
  set -e
  if [ $rc -ne 0 ] || [ -z "$line" ]; then
    echo "shert: the clean Blender $version check failed (exit $rc):" >&2
    tail -n 40 "$work/driver$version.log" >&2
    status=1
    line="{\"blender\": \"$version\", \"ok\": false}"
  fi
  echo "$line"
  lines+=("$line")
done
printf '%s\n' "${lines[@]}" | .venv/bin/python -c '
import json, sys
runs = [json.loads(l) for l in sys.stdin if l.strip()]
print(json.dumps({"ok": all(r.get("ok") for r in runs), "runs": runs}))'
exit $status
