"""Writes the hostile corpus's small files into ``files/`` (committed; run again after a
change: ``python tests/data/hostile/make_files.py``). Deterministic: the same bytes every
run. Cases that would be large, or that need a person's scan, are made by the test itself
(``tests/hostile_corpus.py``); ``cases.json`` says what every file must end with."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

FILES = Path(__file__).resolve().parent / "files"
TETRA_V = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.7]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
PLY_HEAD = ("ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty {t} x\nproperty {t} y\nproperty {t} z\n"
            "element face {m}\nproperty list uchar int vertex_indices\nend_header\n")


def obj_text(v, f, first=None) -> str:
    lines = [f"v {x!r} {y!r} {z!r}" if first is None or k else first for k, (x, y, z) in enumerate(v)]
    return "\n".join(["# hostile corpus", *lines, *(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f)]) + "\n"


def ply_ascii(v, f, tokens=None) -> str:
    rows = [" ".join(tokens) if tokens is not None and k == 0 else f"{x!r} {y!r} {z!r}"
            for k, (x, y, z) in enumerate(v)]
    return PLY_HEAD.format(fmt="ascii", n=len(v), t="float", m=len(f)) + "\n".join(
        rows + [f"3 {a} {b} {c}" for a, b, c in f]) + "\n"


def ply_binary(v, f, kind="float", n=None) -> bytes:
    head = PLY_HEAD.format(fmt="binary_little_endian", n=len(v) if n is None else n, t=kind, m=len(f)).encode()
    rec = np.zeros(len(f), [("n", "u1"), ("i", "<i4", 3)])
    rec["n"], rec["i"] = 3, f
    return head + v.astype("<f4" if kind == "float" else "<f8").tobytes() + rec.tobytes()


def stl_binary(v, f, count=None) -> bytes:
    rec = np.zeros(len(f), [("normal", "<f4", 3), ("corners", "<f4", 9), ("attr", "<u2")])
    rec["corners"] = v[f].reshape(len(f), 9)
    return b"hostile corpus".ljust(80, b" ") + struct.pack("<I", len(f) if count is None else count) + rec.tobytes()


def gltf_parts(v, f, count=None) -> tuple[dict, bytes]:
    """(glTF JSON, binary buffer) of one triangle mesh (POSITION float VEC3, uint32 indices)."""
    positions, indices = v.astype("<f4").tobytes(), f.astype("<u4").tobytes()
    gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"name": "corpus", "primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(v) if count is None else count,
                           "type": "VEC3"},
                          {"bufferView": 1, "componentType": 5125, "count": f.size, "type": "SCALAR"}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(positions)},
                            {"buffer": 0, "byteOffset": len(positions), "byteLength": len(indices)}],
            "buffers": [{"byteLength": len(positions) + len(indices)}]}
    return gltf, positions + indices


def glb(v, f, count=None) -> bytes:
    gltf, binary = gltf_parts(v, f, count)
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def icosphere(radius: float, levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5 ** 0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]]
    v = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(levels):
        mid, out = {}, []

        def middle(a, b):
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = v[a] + v[b]
                v.append(p / np.linalg.norm(p))
                mid[key] = len(v) - 1
            return mid[key]

        for a, b, c in f:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            out += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = out
    return np.array(v) * radius, np.array(f)


def unwelded_cube(size: float) -> tuple[np.ndarray, np.ndarray]:
    """Six separate squares (each its own four vertices): a box exported without welding."""
    vs, fs = [], []
    for axis in range(3):
        for side in (0.0, size):
            a, b = [k for k in range(3) if k != axis]
            quad = np.zeros((4, 3))
            quad[:, axis] = side
            quad[:, a] = [0, size, size, 0]
            quad[:, b] = [0, 0, size, size]
            base = 4 * len(fs) // 2
            vs.append(quad)
            fs += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.concatenate(vs), np.array(fs)


def write_all() -> None:
    FILES.mkdir(exist_ok=True)
    rng = np.random.default_rng(25)
    v, f = TETRA_V, TETRA_F
    text = {
        "obj_overflow.obj": obj_text(v, f, "v 1e400 0 0"),
        "obj_float32_overflow.obj": obj_text(v, f, "v 4e38 0 0"),
        "obj_nan.obj": obj_text(v, f, "v nan 0 0"),
        "ply_named_obj.obj": ply_ascii(v, f),
        "ply_overflow_ascii.ply": ply_ascii(v, f, ["1e400", "0", "0"]),
        "ply_inf_ascii.ply": ply_ascii(v, f, ["0", "-inf", "0"]),
        "ply_truncated_ascii.ply": "\n".join(ply_ascii(v, f).splitlines()[:-3]) + "\n",
        "stl_ascii_overflow.stl": "solid corpus\n" + "".join(
            f"facet normal 0 0 1\nouter loop\n{''.join(f'vertex {x!r} {y!r} {z!r}' + chr(10) for x, y, z in v[t])}"
            "endloop\nendfacet\n" for t in f).replace("vertex 0.0 0.0 0.0", "vertex 0 0 5e38", 1) + "endsolid\n",
        "all_equal.obj": obj_text(np.zeros((4, 3)), f),
        "blend_is_obj.blend": obj_text(v, f),
        "photo_text.png": "root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n",
        "manifest_duplicate.csv": "scan,units\nperson.obj,m\nperson.obj,m\n",
        "params_truncated.json": '{"body_model": "anny", "shape": [',
        "params_nan.json": '{"body_model": "anny", "translation": [NaN, 0, 0]}',
        "params_height_inf.json": '{"body_model": "anny", "shape": {"height": Infinity}}',
        "landmarks_nan.json": '{"wrist.L": [NaN, 0, 1]}',
    }
    sphere_v, sphere_f = icosphere(0.8)
    outlier = sphere_v.copy()
    outlier[5] = 1e30
    text["outlier.obj"] = obj_text(outlier, sphere_f)
    text["head_only.obj"] = obj_text(icosphere(0.14)[0] + [0, 0, 0.14], sphere_f)
    cube_v, cube_f = unwelded_cube(1.7)
    text["cube_unwelded.obj"] = obj_text(cube_v, cube_f)
    text["flat_plane.obj"] = obj_text(np.array([[0, 0, 0], [1.7, 0, 0], [1.7, 1.7, 0], [0, 1.7, 0.0]]),
                                      np.array([[0, 1, 2], [0, 2, 3]]))
    gltf, binary = gltf_parts(np.vstack([v[:3], [[np.nan, 0, 0]]]), f)
    gltf["buffers"][0]["uri"] = "gltf_nan.bin"
    text["gltf_nan.gltf"] = json.dumps(gltf)
    gltf_missing, _ = gltf_parts(v, f)
    gltf_missing["buffers"][0]["uri"] = "missing.bin"
    text["gltf_missing_bin.gltf"] = json.dumps(gltf_missing)
    good_camera = {"image": "photo_text.png", "width": 64, "height": 64, "fx": 80.0, "fy": 80.0, "cx": 31.5,
                   "cy": 31.5, "world_to_camera": [[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 2.5], [0, 0, 0, 1]]}
    jsons = {
        "params_typo_translaton.json": {"body_model": "anny", "rotations": {}, "translaton": [0, 0, 0]},
        "params_typo_shapes.json": {"body_model": "anny", "shapes": {"height": 0.5}},
        "params_version_99.json": {"version": 99, "body_model": "anny"},
        "params_gender_true.json": {"body_model": "anny", "shape": {"gender": True}},
        "params_smplx_typo.json": {"betas": [0.0] * 10, "body_pose": [0.0] * 63, "trans": [0, 0, 0]},
        "params_translation_dict.json": {"body_model": "anny", "translation": {"x": 0.0, "y": 0.0, "z": 0.0}},
        "params_translation_short.json": {"body_model": "anny", "translation": [0.0, 0.0]},
        "params_rotation_text.json": {"body_model": "anny", "rotations": {"root": "abc"}},
        "params_number.json": 5,
        "params_list.json": [1, 2, 3],
        "landmarks_dict.json": {"wrist.L": {"x": 1.0}},
        "landmarks_short.json": {"wrist.L": [1.0, 2.0]},
        "landmarks_list.json": [1, 2, 3],
        "landmarks_far.json": {"wrist.L": [1e9, 0.0, 1.0]},
        "landmarks_unknown_bone.json": {"wrst.L": [0.1, 0.0, 1.0]},
        "landmarks_bool.json": {"wrist.L": [True, 0.0, 1.0]},
        "landmarks_version_9.json": {"version": 9, "landmarks": {"wrist.L": [0.1, 0.0, 1.0]}},
        "cameras_unknown_key.json": {"cameras": [{**good_camera, "fxx": 80.0}]},
        "cameras_bool.json": {"cameras": [{**good_camera, "width": True}]},
        "cameras_version_5.json": {"version": 5, "cameras": [good_camera]},
        "cameras_good.json": {"cameras": [good_camera]},
    }
    binaries = {
        "ply_count_4e9.ply": ply_binary(v, f, n=4_000_000_000)[:200],
        "ply_count_1p5e9.ply": ply_binary(v, f, n=1_500_000_000),
        "ply_truncated_binary.ply": ply_binary(v, f)[:-20],
        "ply_nan_binary.ply": ply_binary(np.vstack([v[:2], [[0, np.nan, 0]], v[3:]]), f),
        "ply_double_overflow.ply": ply_binary(np.vstack([v[:3], [[1e39, 0, 0]]]), f, kind="double"),
        "obj_garbage.obj": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "obj_empty.obj": b"",
        "stl_garbage.stl": rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(),
        "stl_truncated.stl": stl_binary(v, f, count=12),
        "stl_nan_binary.stl": stl_binary(np.vstack([v[:3], [[np.nan, 0, 0]]]), f),
        "glb_nan.glb": glb(np.vstack([v[:3], [[0, 0, np.inf]]]), f),
        "glb_truncated.glb": glb(v, f)[:-40],
        "glb_count_overflow.glb": glb(v, f, count=1_000_000),
        "glb_named_ply.ply": glb(v, f),
        "gltf_nan.bin": binary,
        "blend_garbage.blend": rng.integers(0, 256, 2048, dtype=np.uint8).tobytes(),
        "params_binary.json": bytes(range(256)),
        "photo_garbage.png": b"\x89PNG" + rng.integers(0, 256, 500, dtype=np.uint8).tobytes(),
        "motion_garbage.npz": rng.integers(0, 256, 700, dtype=np.uint8).tobytes(),
        "fake_result.blend": b"BLENDER-v500" + bytes(500),  # passes the first-bytes check: refused before it is opened
    }
    for name, content in text.items():
        (FILES / name).write_text(content)
    for name, content in jsons.items():
        (FILES / name).write_text(json.dumps(content, indent=1))
    for name, content in binaries.items():
        (FILES / name).write_bytes(content)


if __name__ == "__main__":
    write_all()
