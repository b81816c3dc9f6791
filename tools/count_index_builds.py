"""Count the acceleration structures one command-line run builds, on any version of the code
(developers only; used for docs/benchmarks.md, "One index per scan"):

    python tools/count_index_builds.py register scan.ply --out r.glb --report r.json --overwrite
    python tools/count_index_builds.py demo --out /tmp/d

Wraps embreex's EmbreeScene, scipy's cKDTree and metrics.ClosestPointIndex before the package
is imported and prints, per construction site, how many were built (the fit's per-update
k-d trees of body vertices are summed on one line)."""
from __future__ import annotations

import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import embreex.rtcore_scene as rtcs  # noqa: E402
import scipy.spatial  # noqa: E402

COUNTS: collections.Counter = collections.Counter()


def _site(depth: int = 2) -> str:
    f = sys._getframe(depth)
    return f"{f.f_code.co_filename.split('shert_addon/')[-1]}:{f.f_code.co_name}"


class _KDTree(scipy.spatial.cKDTree):
    def __init__(self, data, *args, **kwargs):
        COUNTS[f"cKDTree {_site()} n={len(data)}"] += 1
        super().__init__(data, *args, **kwargs)


class _Scene(rtcs.EmbreeScene):
    def __init__(self, *args, **kwargs):
        COUNTS[f"EmbreeScene {_site()}"] += 1
        super().__init__(*args, **kwargs)


scipy.spatial.cKDTree = _KDTree
rtcs.EmbreeScene = _Scene

from shert_addon import cli  # noqa: E402
from shert_addon.core.metrics import measures as metrics  # noqa: E402

_cpi_init = metrics.ClosestPointIndex.__init__


def _cpi(self, vertices, faces, *args, **kwargs):
    COUNTS[f"ClosestPointIndex {_site()} faces={len(faces)}"] += 1
    _cpi_init(self, vertices, faces, *args, **kwargs)


metrics.ClosestPointIndex.__init__ = _cpi

if __name__ == "__main__":
    try:
        cli.main()
    finally:
        out = {k: v for k, v in sorted(COUNTS.items()) if "correspond" not in k and "metrics.py:__init__" not in k}
        out["cKDTree fitting/optimise.py:correspond (body vertices, one per update)"] = sum(
            v for k, v in COUNTS.items() if "correspond" in k)
        out["cKDTree metrics.py (inside the ClosestPointIndex structures above)"] = sum(
            v for k, v in COUNTS.items() if "metrics.py:__init__" in k)
        print("INDEX_BUILDS " + json.dumps(out, indent=1))
