"""Colour from photographs (core.photo_texture): the occlusion test, view weighting, the
camera JSON format and its errors."""
import json

import numpy as np
import pytest

from shert_addon.core.texture.photo import Camera, CameraError, project_photos, read_cameras_json
from shert_addon.core.registration.targets import MeshTarget

BLUE, GREEN = (0.1, 0.2, 0.9), (0.1, 0.9, 0.2)


def plane(x0, x1, z0, z1, y, n=8):
    """An n x n grid in the plane y = const, facing -y (toward a camera at y < 0)."""
    xs, zs = np.meshgrid(np.linspace(x0, x1, n), np.linspace(z0, z1, n), indexing="ij")
    v = np.stack([xs.ravel(), np.full(xs.size, y), zs.ravel()], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + n, a + n + 1, a + 1
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])  # normal -y
    s = (xs.ravel() - x0) / (x1 - x0), (zs.ravel() - z0) / (z1 - z0)
    return v, f, np.stack(s, 1)


def front_camera(distance=2.0, f=600.0, size=256, x=0.0):
    """Camera at (x, -distance, 0) looking along +y (OpenCV: x right, y down = -z world)."""
    r = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = -r @ np.array([x, -distance, 0.0])
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    return Camera(K, m, size, size)


def render(cam: Camera, vertices, faces, face_colors):
    """(H, W, 4) image: each pixel's ray hits a face (its colour, alpha 1) or nothing (alpha 0)."""
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    d_cam = pix @ np.linalg.inv(cam.K).T
    d = d_cam @ cam.world_to_camera[:3, :3]          # R^T d_cam
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(cam.centre, d.shape)
    _, face, _ = MeshTarget(vertices, faces).cast(o.astype(np.float32), d.astype(np.float32))
    img = np.zeros((xs.size, 4), np.float32)
    hit = face >= 0
    img[hit, :3] = face_colors[face[hit]]
    img[hit, 3] = 1.0
    return img.reshape(cam.height, cam.width, 4)


@pytest.fixture(scope="module")
def scene():
    """A 'thigh' (60 cm plane, UVs on the left half) and a 'hand' 10 cm in front of it (UVs on
    the right half), one mesh."""
    tv, tf, ts = plane(-0.3, 0.3, -0.3, 0.3, 0.0, n=16)
    hv, hf, hs = plane(-0.1, 0.1, -0.1, 0.1, -0.1, n=6)
    vertices = np.concatenate([tv, hv])
    faces = np.concatenate([tf, hf + len(tv)])
    uv = np.concatenate([0.02 + 0.46 * ts, np.column_stack([0.52 + 0.46 * hs[:, 0], 0.02 + 0.46 * hs[:, 1]])])
    corner_uvs = uv[faces]
    colors = np.array([BLUE] * len(tf) + [GREEN] * len(hf), np.float32)
    return dict(vertices=vertices, faces=faces, uvs=corner_uvs, colors=colors, n_thigh=len(tf))


def _uv_box(res, u0, u1, v0, v1, inset=1.5):
    """(res, res) bool: texels whose centre UV lies in the box, ``inset`` texels inside it."""
    c = (np.arange(res) + 0.5) / res
    u, v = c[None, :], 1.0 - c[:, None]
    e = inset / res
    return (u > u0 + e) & (u < u1 - e) & (v > v0 + e) & (v < v1 - e)


def thigh_texels(res):
    return _uv_box(res, 0.02, 0.48, 0.02, 0.48)


def behind_hand(res):
    """Thigh texels straight behind the hand (x, z in [-0.1, 0.1] of [-0.3, 0.3])."""
    lo, hi = 0.02 + 0.46 / 3, 0.02 + 0.46 * 2 / 3
    return _uv_box(res, lo, hi, lo, hi)


def test_hand_in_front_does_not_paint_the_thigh(scene):
    cam = front_camera()
    image = render(cam, scene["vertices"], scene["faces"], scene["colors"])
    R = 128
    texture, known, _ = project_photos(scene["vertices"], scene["faces"], scene["uvs"], [(image, cam)], R)
    thigh = thigh_texels(R)
    shadow = behind_hand(R) & thigh
    assert shadow.sum() > 50
    assert not known[shadow].any()                       # hidden by the hand: unseen, left to the fill
    seen_thigh = known & thigh
    assert seen_thigh.sum() > 0.5 * (thigh & ~shadow).sum()
    assert np.abs(texture[seen_thigh] - BLUE).max() < 0.05   # no green on the thigh, rim included
    hand = _uv_box(R, 0.52, 0.98, 0.02, 0.48, inset=3)
    assert known[hand].mean() > 0.8 and np.abs(texture[hand & known] - GREEN).max() < 0.05
    # without the hand as occluder the thigh behind it would be painted green
    thigh_only = MeshTarget(scene["vertices"], scene["faces"][:scene["n_thigh"]])
    tex2, known2, _ = project_photos(scene["vertices"], scene["faces"], scene["uvs"], [(image, cam)], R,
                                     occluder=thigh_only)
    assert known2[shadow].mean() > 0.9 and (tex2[shadow & known2][:, 1] > 0.5).mean() > 0.9


def test_views_weighted_by_resolution(scene):
    near, far = front_camera(distance=1.0, f=300.0), front_camera(distance=3.0, f=300.0)
    red = np.zeros((256, 256, 3), np.float32)
    red[..., 0] = 1.0
    white = np.ones((256, 256, 3), np.float32)
    R = 64
    tex, known, weight = project_photos(scene["vertices"], scene["faces"], scene["uvs"],
                                        [(red, near), (white, far)], R)
    # the near view has ~9x the pixels per texel: colour ~ (9 * red + white) / 10
    m = known & thigh_texels(R) & ~behind_hand(R)
    g = np.median(tex[m][:, 1])
    assert 0.05 < g < 0.2


def test_back_is_unseen_in_a_single_view(scene):
    cam = front_camera()
    cam.world_to_camera = cam.world_to_camera @ np.diag([-1.0, -1.0, 1.0, 1.0])  # behind, looking -y
    image = np.ones((256, 256, 3), np.float32)
    _, known, _ = project_photos(scene["vertices"], scene["faces"], scene["uvs"], [(image, cam)], 64)
    assert not known.any()                     # the planes face away: nothing seen


def test_camera_json(tmp_path):
    cam = front_camera()
    good = {"cameras": [{"image": "front.png", "width": 256, "height": 256, "fx": 600, "fy": 600,
                         "cx": 127.5, "cy": 127.5, "world_to_camera": cam.world_to_camera.tolist()},
                        {"width": 256, "height": 256, "K": cam.K.tolist(),
                         "camera_to_world": np.linalg.inv(cam.world_to_camera).tolist()}]}
    p = tmp_path / "cams.json"
    p.write_text(json.dumps(good))
    cams = read_cameras_json(p)
    assert cams[0][0] == str(tmp_path / "front.png") and cams[1][0] is None
    for _, c in cams:
        assert np.allclose(c.centre, [0, -2, 0])
        assert np.allclose(c.project(np.array([[0.0, 0.0, 0.0]]))[0], [[127.5, 127.5]])
    bad = [({"cameras": []}, "at least one camera"),
           ({"cameras": [{"width": 256, "height": 256, "fx": 1, "fy": 1, "cx": 0, "cy": 0}]}, "world_to_camera"),
           ({"cameras": [{"width": 256, "height": 256, "K": [[1, 0], [0, 1]], "world_to_camera": np.eye(4).tolist()}]},
            "cameras[0].K"),
           ({"cameras": [{"width": 256, "height": 256, "fx": 1, "fy": 1, "cx": 0, "cy": 0,
                          "world_to_camera": (2 * np.eye(4)).tolist()}]}, "not a rotation")]
    for content, message in bad:
        p.write_text(json.dumps(content))
        with pytest.raises(CameraError, match=message.replace("[", r"\[").replace("]", r"\]")):
            read_cameras_json(p)
