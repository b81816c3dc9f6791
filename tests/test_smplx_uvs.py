"""SMPL-X UVs when the model file has none: smplx_uv.obj beside it, else an xatlas atlas."""
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.body import BodyModelError, load_body_model
from shert_addon.core.body.smplx import EYEBALL_START
from shert_addon.core.registration.subtemplate import build_subtemplate
from shert_addon.core.texture.uvmap import UVRaster, uv_islands


def model_without_uvs(src: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with np.load(src) as z:
        np.savez(folder / "SMPLX_NEUTRAL.npz", **{k: z[k] for k in z.files if k not in ("vt", "ft")})
    return folder


def write_uv_obj(path: Path, faces: np.ndarray, vt: np.ndarray, ft: np.ndarray) -> None:
    lines = [f"v 0 0 0" for _ in range(int(faces.max()) + 1)] + [f"vt {u:.6f} {v:.6f}" for u, v in vt]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}" for (a, b, c), (ta, tb, tc) in zip(faces, ft)]
    path.write_text("\n".join(lines) + "\n")


def test_uvs_from_the_official_uv_file(smplx_file, smplx_body, tmp_path):
    folder = model_without_uvs(smplx_file, tmp_path / "with_obj")
    with np.load(smplx_file) as z:
        f, vt, ft = z["f"].astype(np.int64), z["vt"], z["ft"].astype(np.int64)
    write_uv_obj(folder / "smplx_uv.obj", f, vt, ft)
    body = load_body_model("smplx", folder)
    assert body.uv_source == "smplx_uv.obj" and smplx_body.uv_source == "model file"
    np.testing.assert_allclose(body.corner_uvs, smplx_body.corner_uvs, atol=1e-6)
    write_uv_obj(folder / "smplx_uv.obj", f[::-1], vt, ft[::-1])  # another mesh's faces
    with pytest.raises(BodyModelError, match="not the model's"):
        load_body_model("smplx", folder)


def test_xatlas_atlas_is_packed_with_padding_and_survives_subdivision(smplx_file, tmp_path):
    body = load_body_model("smplx", model_without_uvs(smplx_file, tmp_path / "bare"))
    assert body.uv_source == "xatlas" and body.n_vertices == EYEBALL_START
    uv = body.corner_uvs
    assert uv.shape == (len(body.faces), 3, 2) and uv.min() >= 0.0 and uv.max() <= 1.0
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    # no collapsed face (but the template's 6 sliver faces, ~1/600 of the median area)
    assert (np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0).sum() >= len(uv) - 6
    # charts never touch: at 1024 texels, texels of different islands are >= 3 texels apart
    islands = uv_islands(body.faces, uv)
    raster = UVRaster.from_uvs(uv, 1024, use_cache=False)
    label = np.where(raster.mask, islands[np.maximum(raster.face_id, 0)], -1)
    for shift in (1, 2):
        for a, b in ((label[shift:], label[:-shift]), (label[:, shift:], label[:, :-shift])):
            assert not ((a >= 0) & (b >= 0) & (a != b)).any(), f"charts {shift} texel(s) apart"
    assert raster.mask.mean() > 0.3  # a usable share of the texture
    # carried through the subdivision like the model's own UVs: same islands, seams kept
    st = build_subtemplate(body)
    assert st.corner_uvs.shape == (len(st.faces), 3, 2)
    assert len(np.unique(uv_islands(st.faces, st.corner_uvs))) == len(np.unique(islands))
    np.testing.assert_array_equal(load_body_model("smplx", tmp_path / "bare").corner_uvs, uv)  # cached, stable
