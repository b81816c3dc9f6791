"""Issue 26, large scans: the quick binary PLY path gives Blender's importer's arrays bit for
bit (or steps aside), and the quicker face components give the same labels."""
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from shert_addon.core import mesh_ops
from shert_addon.core.inputs.ply_triangles import read_ply_triangles

RNG = np.random.default_rng(7)


def write_ply(path: Path, v, f, colours=None, alpha=False, normals=False, extra="", count="uchar") -> Path:
    props = "".join(f"property float {a}\n" for a in "xyz")
    fields = [(a, "<f4") for a in "xyz"]
    if normals:
        props += "".join(f"property float n{a}\n" for a in "xyz")
        fields += [(f"n{a}", "<f4") for a in "xyz"]
    names = ["red", "green", "blue"] + (["alpha"] if alpha else [])
    if colours is not None:
        props += "".join(f"property uchar {c}\n" for c in names)
        fields += [(c, "u1") for c in names]
    if extra:
        props += f"property float {extra}\n"
        fields += [(extra, "<f4")]
    rec = np.zeros(len(v), fields)
    for k, a in enumerate("xyz"):
        rec[a] = v[:, k]
        if normals:
            rec[f"n{a}"] = 1.0 if a == "z" else 0.0
    if colours is not None:
        for k, c in enumerate(names):
            rec[c] = colours[:, k]
    n_corners = len(f[0])
    ct = {"uchar": "u1", "int": "<i4"}[count]
    frec = np.zeros(len(f), [("n", ct), ("i", "<i4", n_corners)])
    frec["n"], frec["i"] = n_corners, f
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n{props}element face {len(f)}\n"
            f"property list {count} int vertex_indices\nend_header\n")
    path.write_bytes(head.encode() + rec.tobytes() + frec.tobytes())
    return path


def random_mesh(n=300, m=500):
    """Random triangles of distinct vertices, no two on the same three vertices; a few loose vertices."""
    v = RNG.normal(size=(n, 3)).astype(np.float32)
    f = RNG.integers(0, n - 5, size=(m, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return v, f[np.sort(first)]


def colours_for(n, channels):
    c = RNG.integers(0, 256, size=(n, channels))
    c[:256, 0] = np.arange(256)  # every byte value in red ...
    c[:256, channels - 1] = np.arange(256)[::-1]  # ... and in the last channel
    return c


def test_plain_ply_is_read_without_blender(tmp_path):
    v, f = random_mesh()
    c = colours_for(len(v), 3)
    data = read_ply_triangles(write_ply(tmp_path / "a.ply", v, f, c))
    assert data is not None
    assert data["vertices"].dtype == np.float64 and np.array_equal(data["vertices"], v.astype(np.float64))
    assert data["faces"].dtype == np.int32 and np.array_equal(data["faces"], f)
    assert np.array_equal(data["colour_bytes"], c)


@pytest.mark.parametrize("make", [
    lambda v, f: (v, np.concatenate([f, f[:1]])),  # a repeated face
    lambda v, f: (v, np.concatenate([f, f[:1, ::-1]])),  # the same vertices, the other winding
    lambda v, f: (v, np.concatenate([f, [[0, 0, 1]]])),  # a repeated vertex
    lambda v, f: (v, np.concatenate([f, [[0, 1, len(v)]]])),  # out of range (the checks say so first)
])
@pytest.mark.parametrize("one_key", [True, False])
def test_what_blender_would_change_goes_to_blender(tmp_path, make, one_key, monkeypatch):
    from shert_addon.core.inputs import ply_triangles

    monkeypatch.setattr(ply_triangles, "ONE_KEY_VERTICES", 2**21 if one_key else 0)  # 0: the lexsort path
    v, f = random_mesh()
    assert read_ply_triangles(write_ply(tmp_path / "ok.ply", v, f)) is not None
    v, f = make(v, f)
    assert read_ply_triangles(write_ply(tmp_path / "b.ply", v, f)) is None


def test_other_layouts_go_to_blender(tmp_path):
    v, f = random_mesh(60, 80)
    quads = np.concatenate([f, f[:, :1]], axis=1)
    assert read_ply_triangles(write_ply(tmp_path / "q.ply", v, quads)) is None  # Blender triangulates
    assert read_ply_triangles(write_ply(tmp_path / "s.ply", v, f, extra="s")) is None  # a UV coordinate
    assert read_ply_triangles(write_ply(tmp_path / "t.ply", v, f, extra="quality")) is None
    text = tmp_path / "c.ply"
    text.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    assert read_ply_triangles(text) is None
    assert read_ply_triangles(write_ply(tmp_path / "i.ply", v, f, count="int")) is not None  # int counts: fine


@pytest.mark.parametrize("layout", ["plain", "rgb", "rgba", "normals"])
def test_quick_ply_equals_blenders_importer(tmp_path, layout, monkeypatch):
    pytest.importorskip("bpy")
    from shert_addon.blender import io as bio

    v, f = random_mesh()
    channels = {"rgb": 3, "rgba": 4}.get(layout)
    path = write_ply(tmp_path / f"{layout}.ply", v, f, None if channels is None else colours_for(len(v), channels),
                     alpha=layout == "rgba", normals=layout == "normals")
    assert read_ply_triangles(path) is not None  # the quick path is taken
    quick = bio.import_mesh_file(path, with_texture=True)
    monkeypatch.setattr(bio, "quick_ply", lambda *a: None)
    blender = bio.import_mesh_file(path, with_texture=True)
    assert sorted(quick) == sorted(blender)
    for key, value in blender.items():
        if value is None:
            assert quick[key] is None, key
        else:
            assert quick[key].dtype == value.dtype and np.array_equal(quick[key], value), key


def test_colours_go_to_blender_when_its_table_fails(tmp_path, monkeypatch):
    """A colour table Blender cannot give (its importer failing on the probe) hands the file to
    the importer: the same arrays, not a raw error."""
    pytest.importorskip("bpy")
    from shert_addon.blender import io as bio
    from shert_addon.blender import ply_fast

    v, f = random_mesh()
    path = write_ply(tmp_path / "rgb.ply", v, f, colours_for(len(v), 3))
    expected = bio.import_mesh_file(path, with_texture=False)

    def broken():
        raise RuntimeError("Error: PLY import failed")

    monkeypatch.setattr(ply_fast, "colour_table", broken)
    assert ply_fast.quick_ply(path, False) is None
    got = bio.import_mesh_file(path, with_texture=False)
    for key, value in expected.items():
        assert (got[key] is None) if value is None else np.array_equal(got[key], value), key


def incidence_components(faces):
    """face_components as it was: connected components of the face-edge incidence graph."""
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    _, face_edges = mesh_ops.unique_edges(faces)
    e = face_edges.ravel()
    inc = sp.csr_matrix((np.ones_like(e), (np.repeat(np.arange(m), 3), e)), shape=(m, int(e.max()) + 1))
    return connected_components(inc @ inc.T, directed=False)[1]


def test_face_components_label_as_before():
    from grid_mesh import grid

    pieces = []
    offset = 0
    for n in (4, 7, 3):  # three grids, shuffled together; one edge shared by three faces (non-manifold)
        _, f = grid(n)
        pieces.append(f + offset)
        offset += int(f.max()) + 1
    faces = np.concatenate(pieces + [[[0, 1, offset], [1, 0, offset + 1]]])  # two fins on the first grid's edge 0-1
    faces = faces[RNG.permutation(len(faces))]
    labels = mesh_ops.face_components(faces)
    assert np.array_equal(labels, incidence_components(faces))
    assert labels.max() == 2
    # a face touching another at a vertex only is a piece of its own
    touching = np.array([[0, 1, 2], [2, 3, 4]])
    assert mesh_ops.face_components(touching).tolist() == [0, 1]


def test_prebuilt_scan_index_is_the_one_index():
    from shert_addon.core.metrics import measures
    from shert_addon.core.registration.targets import MeshTarget, index_builds

    from grid_mesh import grid

    v, f = grid(30, size=0.5)
    v[:, 2] = 0.05 * np.sin(8 * v[:, 0])  # not flat: distances vary
    target = MeshTarget(v, f)
    before = index_builds().get("closest_point_index", 0)
    measures.prebuild_target_index(target)
    measures.prebuild_target_index(target)  # started once
    index = measures.target_index(target)
    assert measures.target_index(target) is index
    assert index_builds().get("closest_point_index", 0) == before + 1
    points = RNG.random((500, 3)) * [0.5, 0.5, 0.2] - [0, 0, 0.1]
    fresh = measures.ClosestPointIndex(target.vertices.astype(np.float64), target.faces)
    for a, b in zip(index.query(points), fresh.query(points)):
        assert np.array_equal(a, b)
    after = index_builds().get("closest_point_index", 0)  # the fresh one's counted too
    measures.prebuild_target_index(target)  # built: nothing started again
    assert measures.target_index(target) is index
    assert index_builds().get("closest_point_index", 0) == after


def test_colour_table_leaves_the_scene_as_it_was():
    bpy = pytest.importorskip("bpy")
    from shert_addon.blender import ply_fast

    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.active_object
    counts = (len(bpy.data.objects), len(bpy.data.meshes))
    ply_fast.colour_table.cache_clear()
    table = ply_fast.colour_table()
    assert (len(bpy.data.objects), len(bpy.data.meshes)) == counts
    assert bpy.context.view_layer.objects.active == cube and cube.select_get()
    assert table.shape == (4, 256) and table[:, 0].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert np.all(np.diff(table[:3]) > 0) and np.abs(table[:3] - np.arange(256) / 255).max() < 1e-3
    assert np.abs(table[3] - np.arange(256) / 255).max() < 1e-6  # alpha stays linear
    bpy.data.objects.remove(cube)


def test_a_failed_run_leaves_no_index_build_behind(anny_body, anny_subtemplate, monkeypatch):
    """The scan's exact index builds in a background thread (``prebuild_target_index``): when the
    registration fails meanwhile, ``register_scan`` raises the run's own error only once that
    build has ended (a running one is waited for, a queued one cancelled and forgotten)."""
    import threading

    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.core.metrics import measures
    from shert_addon.devkit.subjects import make_subject
    from shert_addon.services import registration

    s = make_subject(anny_body, seed=6, scan_triangles=20_000)
    scan = ScanData(s.scan.vertices, s.scan.faces, s.scan.colors)
    started, release = threading.Event(), threading.Event()

    def slow_build(target):
        started.set()
        release.wait(2.0)  # still building when the run fails
        return "index"

    def failing_band(*args, **kwargs):
        assert started.wait(5.0)
        raise RuntimeError("the run failed")

    monkeypatch.setattr(measures, "_index_of_target", slow_build)
    monkeypatch.setattr(registration, "skirt_band", failing_band)
    with pytest.raises(RuntimeError, match="the run failed"):
        registration.register_scan(scan, anny_subtemplate, s.params, texture_resolution=None)
    pending = scan.target.cached(measures._PENDING, lambda: None)
    assert pending is not None and pending.done() and not pending.cancelled()
    assert measures.target_index(scan.target) == "index"  # the finished build is the one index

    # a build still queued behind another is cancelled and forgotten: target_index builds anew
    monkeypatch.setattr(measures, "_index_of_target", lambda target: "fresh")
    v, f = random_mesh(40, 60)
    from shert_addon.core.registration.targets import MeshTarget

    queued = MeshTarget(v, f)
    block = threading.Event()
    busy = measures._PREBUILD[0].submit(block.wait, 5.0)
    with pytest.raises(KeyError):
        with measures.prebuilt_index(queued):
            raise KeyError("failed")
    block.set()
    busy.result()
    assert not queued.has_cached(measures._PENDING) and measures.target_index(queued) == "fresh"


def test_an_index_build_that_fails_raises_its_error_where_the_index_is_asked_for(monkeypatch):
    """The background build's exception is the caller's (each time it asks), never a hang or None."""
    from shert_addon.core.metrics import measures
    from shert_addon.core.registration.targets import MeshTarget

    def broken(target):
        raise MemoryError("no memory for the index")

    monkeypatch.setattr(measures, "_index_of_target", broken)
    v, f = random_mesh(40, 60)
    target = MeshTarget(v, f)
    measures.prebuild_target_index(target)
    for _ in range(2):
        with pytest.raises(MemoryError, match="no memory for the index"):
            measures.target_index(target)
