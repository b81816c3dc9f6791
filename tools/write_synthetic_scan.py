"""Write a synthetic subject's virtual scan as a binary PLY with vertex colours, and its true
body parameters beside it (developers only; used for docs/benchmarks.md):

    python tools/write_synthetic_scan.py 2000000 1 /tmp/scan2m.ply   # -> scan2m.ply, scan2m_params.json
    python tools/write_synthetic_scan.py --family realistic 60000 3001 /tmp/clothed.ply
    python tools/write_synthetic_scan.py --family realistic --subdivide 2 140000 4003 /tmp/big.ply  # ~2.3M triangles

``--family realistic``: a clothed subject (devkit/realistic.py: fists, hair, baggy clothes,
hoods, skirts); default ``tight`` (devkit/subjects.py).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shert_addon.core.body import load_body_model  # noqa: E402
from shert_addon.core.inputs.params import save_body_params  # noqa: E402
from shert_addon.devkit.subjects import make_subject  # noqa: E402
from shert_addon.devkit.synthetic import write_ply  # noqa: E402


if __name__ == "__main__":
    args = sys.argv[1:]
    family, levels = "tight", 0
    if args[:1] == ["--family"]:
        family, args = args[1], args[2:]
    if args[:1] == ["--subdivide"]:  # a large scan: N midpoint subdivisions, 0.5 mm noise, no colours
        levels, args = int(args[1]), args[2:]
    triangles, seed, out = int(args[0]), int(args[1]), Path(args[2])
    body = load_body_model("anny")
    if family == "realistic":
        from shert_addon.devkit.realistic import make_realistic_subject

        subject = make_realistic_subject(body, seed=seed, scan_triangles=triangles)
    elif family == "tight":
        subject = make_subject(body, seed=seed, scan_triangles=triangles)
    else:
        raise SystemExit(f"unknown family {family!r}: use tight or realistic")
    vertices, faces, colors = subject.scan.vertices, subject.scan.faces, subject.scan.colors
    if levels:
        from shert_addon.core.registration.subdivision import subdivide

        sub = subdivide(faces, len(vertices), levels=levels)
        vertices = sub.apply(vertices) + np.random.default_rng(0).normal(scale=0.0005, size=(sub.n_vertices, 3))
        faces, colors = sub.faces.astype(np.int64), None
    write_ply(out, vertices, faces, colors)
    save_body_params(out.with_name(out.stem + "_params.json"), subject.params, body)
    print(out, len(vertices), "vertices", len(faces), "triangles")
