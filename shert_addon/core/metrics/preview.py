"""A registration as one picture, without a GPU: the scan, the result and the scan coloured
by its distance to the result, seen from the front and from the back (orthographic Embree
ray casts, smooth grey shading), with labels, a colour bar and optional caption lines, as
an 8-bit RGB array (``picture.write_png`` writes it; no imaging library needed).

Coordinates: metres, Z up. ``facing`` is the horizontal direction the person faces; the
front view looks against it (the person's left on the image's right).
"""
from __future__ import annotations

import numpy as np

from .. import mesh_ops
from .picture import draw_text, text_width, wrap_text
from ..registration.targets import MeshTarget

FAR_CM = 3.0  # the colour scale's end: farther scan points are drawn magenta
BACKGROUND = 0.94
GREY = (0.78, 0.78, 0.8)
COMPLETED = (0.93, 0.66, 0.45)  # result vertices that were completed or replaced, not sampled
GARMENT = (0.55, 0.72, 0.93)  # a kept skirt or dress (``result.garment_mesh``), drawn with the result
# distance ramp (fraction of FAR_CM -> RGB): blue, cyan, green, yellow, red; beyond: magenta
RAMP_AT = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
RAMP_RGB = np.array([[0.15, 0.3, 0.85], [0.1, 0.75, 0.9], [0.2, 0.8, 0.3], [0.95, 0.85, 0.15], [0.9, 0.15, 0.1]])
BEYOND_RGB = np.array([0.85, 0.1, 0.85])


def distance_colours(d_cm: np.ndarray, far_cm: float = FAR_CM) -> np.ndarray:
    """(K, 3) RGB in [0, 1] of distances (K,) in cm: the ramp up to ``far_cm``, magenta beyond."""
    t = np.clip(np.asarray(d_cm, np.float64) / far_cm, 0.0, 1.0)
    rgb = np.stack([np.interp(t, RAMP_AT, RAMP_RGB[:, k]) for k in range(3)], axis=1)
    rgb[np.asarray(d_cm) > far_cm] = BEYOND_RGB
    return rgb


def view_axes(facing, back: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, toward the camera) unit axes of the front (or back) view of a person facing
    ``facing`` (3,; its horizontal part is used)."""
    f = np.array([facing[0], facing[1], 0.0], np.float64)
    f = f / np.linalg.norm(f) if np.linalg.norm(f) > 1e-9 else np.array([0.0, -1.0, 0.0])
    toward = -f if back else f
    up = np.array([0.0, 0.0, 1.0])
    return np.cross(-toward, up), up, toward


def body_facing(body, params) -> np.ndarray:
    """(3,) the horizontal direction a body posed by ``params`` faces: across its hips (left
    hip minus right hip), turned a quarter about up (the body's left is at +X when it faces -Y)."""
    joints = body.pose(params.shape, params.pose).joints
    left, right = (joints[body.bone_index(n)] for n in body.hip_bones)
    return np.cross(left - right, [0.0, 0.0, 1.0])


class _Frame:
    """Pixel grid of one panel: ``size`` (rows, cols) of ``pixel`` metres, top-left at
    (u0, v0) in the view's (right, up) coordinates."""

    def __init__(self, points: np.ndarray, axes, pixel: float, margin: int = 6):
        right, up, toward = axes
        u, v = points @ right, points @ up
        self.axes, self.pixel = axes, pixel
        self.u0, self.v0 = u.min() - margin * pixel, v.max() + margin * pixel
        self.size = (int(np.ceil((v.max() - v.min()) / pixel)) + 2 * margin,
                     int(np.ceil((u.max() - u.min()) / pixel)) + 2 * margin)
        self.depth = float((points @ toward).max()) + 1.0

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        right, up, toward = self.axes
        rows, cols = np.mgrid[0:self.size[0], 0:self.size[1]]
        u = self.u0 + (cols.ravel() + 0.5) * self.pixel
        v = self.v0 - (rows.ravel() + 0.5) * self.pixel
        origins = u[:, None] * right + v[:, None] * up + self.depth * toward
        return origins, np.broadcast_to(-toward, origins.shape)


def _panel(frame: _Frame, rgb: np.ndarray) -> np.ndarray:
    return rgb.reshape(frame.size[0], frame.size[1], 3)


class _Mesh:
    """A mesh to draw: vertices (N, 3), faces (M, 3), vertex normals, and its Embree target
    (given, e.g. the scan's own, or built here)."""

    def __init__(self, vertices, faces, target: MeshTarget | None = None):
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.normals = mesh_ops.vertex_normals(self.vertices, self.faces)
        self.target = target if target is not None else MeshTarget(self.vertices, self.faces, oriented=False)

    def hits(self, frame: _Frame):
        """The frame's rays on the mesh: face (P,) (-1: miss), barycentric weights (P, 3), points (P, 3)."""
        origins, dirs = frame.rays()
        t, face, _ = self.target.cast(origins, dirs)
        face = face.astype(np.int64)
        points = origins + np.where(face >= 0, t, 0.0)[:, None] * dirs
        bary = np.zeros((len(face), 3))
        ok = face >= 0
        bary[ok] = mesh_ops.triangle_barycentrics(points[ok], self.vertices[self.faces[face[ok]]], clip=False)
        return face, bary, points

    def shade(self, face, bary, axes, colours=None) -> np.ndarray:
        """(P, 3) shaded RGB of the hits (background where ``face`` < 0): interpolated vertex
        normals turned to the camera, a head light and a key light from the upper left;
        ``colours`` (N, 3) per vertex (default ``GREY``)."""
        right, up, toward = axes
        ok = face >= 0
        f = self.faces[face[ok]]
        n = np.einsum("pk,pkd->pd", bary[ok], self.normals[f])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        facing = n @ toward
        n *= np.where(facing < 0, -1.0, 1.0)[:, None]
        key = toward + 0.6 * up - 0.5 * right
        key /= np.linalg.norm(key)
        light = 0.22 + 0.5 * np.abs(facing) + 0.33 * np.clip(n @ key, 0.0, 1.0)
        base = np.broadcast_to(GREY, (len(f), 3)) if colours is None else np.einsum("pk,pkd->pd", bary[ok], colours[f])
        out = np.full((len(face), 3), BACKGROUND)
        out[ok] = np.clip(base * light[:, None], 0.0, 1.0)
        return out


def _block_distances_cm(frame: _Frame, face: np.ndarray, points: np.ndarray, index, block: int = 2) -> np.ndarray:
    """(P,) distance (cm) of each hit pixel's point to the indexed surface, measured once per
    ``block`` x ``block`` pixels (at one of its hits) and shared by the block; 0 on misses."""
    rows, cols = np.divmod(np.arange(len(face)), frame.size[1])
    hit = np.flatnonzero(face >= 0)
    blocks = (rows[hit] // block) * (frame.size[1] // block + 1) + cols[hit] // block
    _, first, which = np.unique(blocks, return_index=True, return_inverse=True)
    out = np.zeros(len(face))
    if len(hit):
        out[hit] = (index.query(points[hit[first]])[0] * 100.0)[which]
    return out


def registration_picture(scan_vertices, scan_faces, result_vertices, result_faces, facing,
                         result_colours=None, height_px: int = 560, caption: list[str] | None = None,
                         far_cm: float = FAR_CM, scan_target: MeshTarget | None = None) -> np.ndarray:
    """(H, W, 3) uint8: columns scan | result | scan coloured by its distance to the result
    (cm, ``distance_colours``; measured per 2 x 2 pixels), rows front | back, one pixel size for
    all panels. ``result_colours`` (N, 3) RGB in [0, 1] colours the result (default grey);
    ``scan_target``: the scan's Embree target when one is built already."""
    from .measures import ClosestPointIndex

    scan = _Mesh(scan_vertices, scan_faces, scan_target)
    result = _Mesh(result_vertices, result_faces)
    both = np.concatenate([scan.vertices, result.vertices])
    pixel = float(np.ptp(both[:, 2])) / (height_px - 12)
    index = ClosestPointIndex(result.vertices, result.faces)
    colours = None if result_colours is None else np.asarray(result_colours, np.float64)
    rows = []
    for back in (False, True):
        axes = view_axes(facing, back)
        frame = _Frame(both, axes, pixel)
        face, bary, points = scan.hits(frame)
        hit = face >= 0
        light = scan.shade(face, bary, axes, np.ones((len(scan.vertices), 3)))
        dist_rgb = np.full_like(light, BACKGROUND)
        dist = _block_distances_cm(frame, face, points, index)
        dist_rgb[hit] = np.clip(distance_colours(dist[hit], far_cm) * light[hit], 0.0, 1.0)
        scan_rgb = np.where(hit[:, None], light * np.asarray(GREY), BACKGROUND)
        rface, rbary, _ = result.hits(frame)
        result_rgb = result.shade(rface, rbary, axes, colours)
        rows.append([_panel(frame, x) for x in (scan_rgb, result_rgb, dist_rgb)])
    return _layout(rows, caption or [], far_cm)


# --------------------------------------------------------------------------- layout

def _layout(rows: list[list[np.ndarray]], caption: list[str], far_cm: float) -> np.ndarray:
    """Panels (2 x 3) with titles, row labels, a colour bar and the caption (wrapped to the
    picture's width), as uint8."""
    gap, label_w, line_h = 10, 28, 18
    ph, pw = rows[0][0].shape[:2]
    width = label_w + 3 * pw + 2 * gap
    lines = [part for line in caption for part in wrap_text(line, width - 16)]
    titles = [wrap_text(t, pw) for t in ("SCAN", "RESULT", "SCAN: DISTANCE TO RESULT")]
    cap_h = line_h * len(lines) + (8 if lines else 0)
    title_h = line_h * max(len(t) for t in titles) + 10
    bar_h = 52
    img = np.full((cap_h + title_h + 2 * ph + gap + bar_h, width, 3), 1.0)
    for k, line in enumerate(lines):
        draw_text(img, line, 6 + line_h * k, 8)
    top = cap_h + title_h
    for c, title in enumerate(titles):
        x = label_w + c * (pw + gap)
        for k, line in enumerate(title):
            draw_text(img, line, top - title_h + 4 + line_h * k, x + max(0, (pw - text_width(line)) // 2))
    for r, (label, panels) in enumerate(zip(("FRONT", "BACK"), rows)):
        y = top + r * (ph + gap)
        for c, panel in enumerate(panels):
            x = label_w + c * (pw + gap)
            img[y:y + ph, x:x + pw] = panel
        for k, ch in enumerate(label):  # vertical label, one letter per line
            draw_text(img, ch, y + ph // 2 - 40 + 16 * k, 8)
    _colour_bar(img, top + 2 * ph + gap + 10, label_w + 2 * (pw + gap), pw, far_cm)
    return (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def _colour_bar(img: np.ndarray, row: int, col: int, width: int, far_cm: float) -> None:
    """The distance scale under the distance panels: 0 .. far_cm (cm), then the beyond swatch,
    its name to the left."""
    beyond = 36
    ramp_w = max(40, width - beyond - 8)
    t = (np.arange(ramp_w) + 0.5) / ramp_w * far_cm
    img[row:row + 14, col:col + ramp_w] = distance_colours(t, far_cm)[None]
    img[row:row + 14, col + ramp_w + 8:col + ramp_w + 8 + beyond] = BEYOND_RGB
    for k in range(int(far_cm) + 1):
        x = col + int(round(k / far_cm * (ramp_w - 1)))
        img[row + 14:row + 19, x] = 0.1
        draw_text(img, str(k), row + 22, min(max(0, x - 5), col + ramp_w - 12))
    draw_text(img, f">{far_cm:g}", row + 22, col + ramp_w + 8)
    label = "DISTANCE (CM)"
    draw_text(img, label, row + 2, max(0, col - text_width(label) - 12))


def result_picture(scan_vertices, scan_faces, result, figures: dict | None = None, height_px: int = 560,
                   scan_target: MeshTarget | None = None) -> np.ndarray:
    """``registration_picture`` of a ``pipeline.RegistrationResult`` on its scan (same frame):
    the result grey, ``COMPLETED`` where completed or template-replaced; the caption says
    ``figures`` (cm) when given: scan -> result ``p2s_cm``, ``p2s_over_3cm_fraction``, result
    -> scan ``p2s_result_to_gt_cm`` (as report.json's metrics against the scan)."""
    body = result.subtemplate.body
    tint = np.where(np.asarray(result.completed_mask)[:, None], [COMPLETED], [GREY])
    caption = ["RESULT: ORANGE WHERE COMPLETED OR REPLACED BY THE TEMPLATE, GREY WHERE SAMPLED FROM THE SCAN"]
    vertices, faces = result.posed_vertices, result.subtemplate.faces
    garment = getattr(result, "garment_mesh", None)
    if garment is not None:  # drawn (and measured) with the result: blue
        vertices, faces = np.concatenate([vertices, garment.vertices]), np.concatenate([faces, garment.faces + len(vertices)])
        tint = np.concatenate([tint, np.tile(GARMENT, (len(garment.vertices), 1))])
        caption[0] += "; BLUE: THE SKIRT KEPT AS A GARMENT MESH"
    if figures:
        caption.insert(0, f"SCAN TO RESULT {figures['p2s_cm']:.2f} CM MEAN; "
                          f"{100 * figures['p2s_over_3cm_fraction']:.1f} % OVER 3 CM; "
                          f"RESULT TO SCAN {figures['p2s_result_to_gt_cm']:.2f} CM MEAN")
    return registration_picture(scan_vertices, scan_faces, vertices, faces, body_facing(body, result.params), tint,
                                height_px, caption, scan_target=scan_target)
