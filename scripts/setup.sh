#!/usr/bin/env bash
# Create .venv in the repo root and install the pinned dependencies (idempotent): everything the
# best registration needs, the body keypoint detector's model included (requirements-keypoints.txt:
# the pinned mediapipe wheel carries MediaPipe Pose's .tflite files, which core/pose_net runs with
# numpy; mediapipe itself is imported only by the test that checks our runtime against it), and
# requirements-diffusion.txt (diffusion inpainting; the tests use it).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(cat requirements.txt requirements-diffusion.txt requirements-keypoints.txt | sha1sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r requirements.txt
  .venv/bin/python -m pip install -q -r requirements-diffusion.txt
  .venv/bin/python -m pip install -q --no-deps -r requirements-keypoints.txt
  echo "$want" > "$stamp"
fi
# Optional batch extras (ray, matplotlib): the tests start a local Ray cluster, so installed by default;
# SHERT_NO_BATCH=1 skips them.
bstamp=.venv/.requirements-batch.sha
bwant=$(sha1sum requirements-batch.txt | cut -d' ' -f1)
if [ -z "${SHERT_NO_BATCH:-}" ] && [ "$(cat "$bstamp" 2>/dev/null)" != "$bwant" ]; then
  .venv/bin/python -m pip install -q -r requirements-batch.txt
  echo "$bwant" > "$bstamp"
fi
