"""Export the embedded default body model from the ``anny`` package into
``assets/anny_body.npz``.

Run once by a developer (``python tools/export_anny_asset.py``); the add-on never
imports anny. The first run of anny builds its cache (~1 minute, ~1.7 GB RAM).
``python tools/export_anny_asset.py --stamp [PATH]`` only adds the format's name and version
(``shert_addon.core.inputs.formats.ANNY_BODY``) to an asset exported before it had them,
leaving every other array's bytes as they are (no anny needed).

What is exported (all float32 / int32, metres, Z up, facing -Y):
- the body mesh of anny's "anny-noeyes-notongue" topology with the inner mouth
  and eye cavities removed (vertices renumbered, order otherwise kept),
- per-corner UVs, sparse skinning weights (V, 9) over 104 bones,
- anny's compact phenotype blendshape basis and the pieces needed to map the six
  phenotype parameters (gender, age, muscle, weight, height, proportions) to its
  coefficients (anchors, variation mask, projection),
- bone heads and the linear "cached" bone orientation matrices (rest frames by
  special Procrustes), bone names and parents,
- per-vertex body-part labels from anny's UV segmentation image,
- ``format`` / ``format_version``: the asset's format (checked when the add-on loads it).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shert_addon.core.inputs.formats import ANNY_BODY  # noqa: E402
PART_LABELS = ["body", "head", "face", "hand.L", "hand.R", "foot.L", "foot.R"]


def _segmentation_face_labels(corner_uv: np.ndarray) -> np.ndarray:
    """(F,) part id per face from anny's UV segmentation image (face UV centroid)."""
    import PIL.Image
    import yaml
    import anny.paths

    root = anny.paths.get_anny_root_dir() / "data/segmentation"
    image = np.asarray(PIL.Image.open(root / "body_parts_segmentation.png").convert("RGB"))
    colours = yaml.safe_load(open(root / "body_parts_segmentation.yaml"))["colors"]
    h, w = image.shape[:2]
    centre = corner_uv.mean(axis=1)
    col = np.clip(np.round(centre[:, 0] * w).astype(int), 0, w - 1)
    row = np.clip(np.round((1 - centre[:, 1]) * h).astype(int), 0, h - 1)
    face_colour = image[row, col]
    labels = np.zeros(len(corner_uv), dtype=np.int8)
    for name in ("head", "hand.L", "hand.R", "foot.L", "foot.R"):
        match = np.all(face_colour == np.asarray(colours[name]), axis=1)
        labels[match] = PART_LABELS.index(name)
    return labels


def main(out: Path) -> None:
    import torch
    import anny

    model = anny.Anny(rig="anny", topology="anny-noeyes-notongue", pose_parameterization="local-bone",
                      local_changes="none", facial_actions="none", phenotypes="default")
    assert model.bone_orientation == "cached"
    f64 = lambda t: t.detach().cpu().double().numpy()
    vertices = f64(model.template_vertices)
    faces = model.faces.cpu().numpy().astype(np.int64)
    uv = f64(model.texture_coordinates)
    face_uv = model.face_texture_coordinate_indices.cpu().numpy()

    # inner cavities (mouth, eye sockets), listed for anny's full default topology
    cav = torch.load(Path(anny.__file__).parent / "data/template_mesh_internal_cavities.pth", weights_only=False)
    base_index = model.base_mesh_vertex_indices.cpu().numpy()
    cavity = np.isin(base_index, np.asarray(cav["vertex_indices"]))
    drop_face = cavity[faces].all(axis=1)
    faces, face_uv = faces[~drop_face], face_uv[~drop_face]
    used = np.unique(faces)
    remap = -np.ones(len(vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[faces]

    corner_uv = uv[face_uv]
    face_part = _segmentation_face_labels(corner_uv)
    vertex_part = np.zeros(len(used), dtype=np.int8)
    for part in range(1, len(PART_LABELS)):
        vertex_part[np.unique(faces[face_part == part])] = part
    # "face": the front of the head (ahead of the head's centre, facing forward)
    v_used = vertices[used]
    head = vertex_part == PART_LABELS.index("head")
    centre_y = np.median(v_used[head, 1])
    face_zone = head & (v_used[:, 1] < centre_y - 0.02) & (v_used[:, 2] > v_used[head, 2].min() + 0.03)
    vertex_part[face_zone] = PART_LABELS.index("face")

    blend = f64(model.blendshapes)[:, used]
    arrays = dict(
        **ANNY_BODY.npz_header(),
        template_vertices=v_used.astype(np.float32),
        faces=faces.astype(np.int32),
        corner_uvs=corner_uv.astype(np.float32),
        blendshapes=blend.astype(np.float32),
        skin_indices=model.vertex_bone_indices.cpu().numpy()[used].astype(np.int16),
        skin_weights=f64(model.vertex_bone_weights)[used].astype(np.float32),
        bone_heads=f64(model.template_bone_heads).astype(np.float32),
        bone_heads_blendshapes=f64(model.bone_heads_blendshapes).astype(np.float32),
        bone_orient=f64(model.bone_template_orientation_matrices).astype(np.float32),
        bone_orient_blendshapes=f64(model.bone_orientation_blendshapes).astype(np.float32),
        bone_names=np.asarray(model.bone_labels),
        bone_parents=np.asarray(model.bone_parents, dtype=np.int16),
        variation_mask=f64(model.stacked_phenotype_blend_shapes_mask).astype(np.float32),
        phenotype_projection=f64(model.phenotype_blendshape_projection).astype(np.float32),
        phenotype_labels=np.asarray(model.phenotype_labels),
        vertex_part=vertex_part,
        part_labels=np.asarray(PART_LABELS),
        source=np.asarray(f"anny {anny.__version__ if hasattr(anny, '__version__') else '0.6.2'}; "
                          "topology anny-noeyes-notongue minus inner cavities"),
    )
    from anny.models.model_data import PHENOTYPE_VARIATIONS
    arrays["variation_names"] = np.asarray([k for v in PHENOTYPE_VARIATIONS.values() for k in v])
    arrays["variation_groups"] = np.asarray([g for g, v in PHENOTYPE_VARIATIONS.items() for _ in v])
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)

    # reference outputs for the parity test (a few shapes and a pose)
    rng = np.random.default_rng(0)
    refs = {}
    for i in range(3):
        pheno = rng.uniform(0.0, 1.0, size=len(model.phenotype_labels))
        pheno_dict = {k: torch.tensor([float(p)], dtype=model.dtype) for k, p in zip(model.phenotype_labels, pheno)}
        rot = rng.normal(scale=0.3, size=(model.bone_count, 3)) if i > 0 else np.zeros((model.bone_count, 3))
        import roma
        delta = torch.eye(4, dtype=model.dtype)[None, None].repeat(1, model.bone_count, 1, 1)
        delta[0, :, :3, :3] = roma.rotvec_to_rotmat(torch.as_tensor(rot, dtype=model.dtype))
        delta[0, 0, :3, 3] = torch.tensor([0.1, -0.2, 0.05], dtype=model.dtype)
        res = model(pose_parameters=delta, phenotype_kwargs=pheno_dict, pose_parameterization="local-bone")
        refs[f"phenotype_{i}"] = pheno.astype(np.float32)
        refs[f"rotvec_{i}"] = rot.astype(np.float32)
        refs[f"vertices_{i}"] = f64(res["vertices"][0])[used].astype(np.float32)
        refs[f"rest_vertices_{i}"] = f64(res["rest_vertices"][0])[used].astype(np.float32)
        refs[f"rest_bone_poses_{i}"] = f64(res["rest_bone_poses"][0]).astype(np.float32)
    np.savez_compressed(ROOT / "tests" / "data" / "anny_reference.npz", **refs)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {len(used)} vertices, {len(faces)} faces, "
          f"{blend.shape[0]} blendshapes, {model.bone_count} bones")


def stamp(path: Path) -> None:
    """Add ``format`` and ``format_version`` to an asset written without them (the other
    members of the zip stay byte for byte)."""
    import io
    import zipfile

    with zipfile.ZipFile(path) as zf:
        if any(n in zf.namelist() for n in ("format.npy", "format_version.npy")):
            raise SystemExit(f"{path} already names its format")
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in ANNY_BODY.npz_header().items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, value, allow_pickle=False)
            zf.writestr(f"{key}.npy", buf.getvalue())
    print(f"stamped {path}: {ANNY_BODY.name} version {ANNY_BODY.version}")


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] == ["--stamp"]:
        stamp(Path(args[1]) if len(args) > 1 else ROOT / "assets" / "anny_body.npz")
    else:
        (ROOT / "tests" / "data").mkdir(parents=True, exist_ok=True)
        main(Path(args[0]) if args else ROOT / "assets" / "anny_body.npz")
