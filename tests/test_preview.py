"""The picture per run (``core.preview``, ``core.picture``): scan, result and the scan coloured by its distance
to the result, front and back, as a PNG; ``register --preview`` writes it, checked before any
work like every output (never over an input, ``--overwrite`` to replace it)."""
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.metrics import picture, preview
from shert_addon.devkit.synthetic import implicit_mesh
from shert_addon.services.errors import UsageError
from shert_addon.services.files import check_preview_file
from test_cli import assert_one_line_error, shert, write_obj


def read_png(path) -> np.ndarray:
    """(H, W, 3) uint8 of an 8-bit RGB PNG without filters (as ``write_png`` writes it)."""
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        (n,), tag = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        assert struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0] == zlib.crc32(tag + body) & 0xFFFFFFFF
        chunks[tag] = chunks.get(tag, b"") + body
        pos += 12 + n
    w, h, depth, kind = struct.unpack(">IIBB", chunks[b"IHDR"][:10])
    assert (depth, kind) == (8, 2)
    rows = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(h, 1 + 3 * w)
    assert not rows[:, 0].any()  # filter type 0 on every row
    return rows[:, 1:].reshape(h, w, 3)


def sphere(radius: float, centre=(0.0, 0.0, 0.9)):
    return implicit_mesh(lambda p: np.linalg.norm(p - centre, axis=1) - radius, np.subtract(centre, radius + 0.02),
                         np.add(centre, radius + 0.02), 0.02)


def magenta_pixels(image: np.ndarray) -> int:
    r, g, b = (image[..., k].astype(float) for k in range(3))
    return int(((r > 1.8 * g + 10) & (b > 1.8 * g + 10)).sum())


def blue_pixels(image: np.ndarray) -> int:
    r, g, b = (image[..., k].astype(float) for k in range(3))
    return int(((b > 1.8 * r + 10) & (b > 1.8 * g + 10)).sum())


def test_png_round_trip(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    assert np.array_equal(read_png(picture.write_png(tmp_path / "x.png", image)), image)


def test_glyphs_and_colour_scale():
    assert all(len(code) == 14 and int(code, 16) >= 0 for code in picture._GLYPHS.values())
    canvas = np.ones((20, 200, 3))
    picture.draw_text(canvas, "SCAN > 3 CM: 4.2 %", 2, 2)
    assert (canvas < 0.5).any(axis=2).sum() > 50
    rgb = preview.distance_colours(np.array([0.0, 1.5, 3.0, 3.5]))
    assert np.allclose(rgb[0], preview.RAMP_RGB[0]) and np.allclose(rgb[2], preview.RAMP_RGB[-1])
    assert np.allclose(rgb[3], preview.BEYOND_RGB)


def test_the_picture_colours_the_scan_by_its_distance_to_the_result():
    sv, sf = sphere(0.3)
    same = preview.registration_picture(sv, sf, sv, sf, facing=(0.0, -1.0, 0.0), height_px=200)
    assert same.dtype == np.uint8 and same.shape[2] == 3
    swatch = magenta_pixels(same)  # the colour bar's "beyond" swatch only
    assert 0 < swatch < 1000 and blue_pixels(same) > 20_000  # both distance discs: 0 cm
    rv, rf = sphere(0.25)  # 5 cm inside the scan everywhere: every scan pixel is far
    far = preview.registration_picture(sv, sf, rv, rf, facing=(0.0, -1.0, 0.0), height_px=200, caption=["X"])
    assert far.shape[0] > same.shape[0]  # the caption line
    assert magenta_pixels(far) - swatch == pytest.approx(blue_pixels(same) - blue_pixels(far), rel=0.05)
    right, up, toward = preview.view_axes((0.0, -1.0, 0.0))
    assert np.allclose(right, (1, 0, 0)) and np.allclose(toward, (0, -1, 0))  # the person's left on the right
    assert np.allclose(preview.view_axes((0.0, -1.0, 0.0), back=True)[0], (-1, 0, 0))


def test_preview_file_checks(tmp_path):
    """A preview is a .png, replaced only with --overwrite (that it is no input and no other
    output is the run's FilePlan's check: the command-line test below)."""
    with pytest.raises(UsageError, match=r"\.png"):
        check_preview_file(tmp_path / "r.jpg", True)
    (tmp_path / "old.png").write_bytes(b"old")
    with pytest.raises(UsageError, match="--overwrite"):
        check_preview_file(tmp_path / "old.png", False)
    assert check_preview_file(tmp_path / "old.png", True) == tmp_path / "old.png"


def test_register_refuses_a_preview_over_an_input_or_an_output(tmp_path):
    v, f = sphere(0.3)
    write_obj(tmp_path / "scan.obj", v, f)
    before = (tmp_path / "scan.obj").read_bytes()
    proc = shert("register", tmp_path / "scan.obj", "--out", tmp_path / "r.glb", "--preview", tmp_path / "scan.obj",
                 "--overwrite")
    assert_one_line_error(proc, ".png")
    (tmp_path / "p.png").write_bytes(b"mine")
    proc = shert("register", tmp_path / "scan.obj", "--out", tmp_path / "r.glb", "--preview", tmp_path / "p.png")
    assert_one_line_error(proc, "--overwrite")
    assert (tmp_path / "scan.obj").read_bytes() == before and (tmp_path / "p.png").read_bytes() == b"mine"
    assert not (tmp_path / "r.glb").exists()


def test_register_writes_the_preview(tmp_path, anny_body):
    from shert_addon.core.inputs.params import save_body_params
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.services.register_command import RegisterRequest, register_file

    s = make_subject(anny_body, seed=4, scan_triangles=15_000)
    write_obj(tmp_path / "scan.obj", s.scan.vertices, s.scan.faces)
    save_body_params(tmp_path / "params.json", s.params, anny_body)
    request = RegisterRequest(tmp_path / "r.glb", tmp_path / "scan.obj", body_params=tmp_path / "params.json",
                              preview=tmp_path / "r.png", options={"texture": 64})
    report = register_file(request, progress=lambda *a: None)
    image = read_png(tmp_path / "r.png")
    assert image.shape[0] > 500 and image.shape[1] > 3 * 150
    assert 0.0 <= report["metrics"]["p2s_over_3cm_fraction"] < 0.01
    assert magenta_pixels(image) < 2000  # the swatch of the colour bar; the scan is on the result
