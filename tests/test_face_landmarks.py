"""Head orientation from face landmarks (nose, ears): the body vertices under them, and the
fit turning a head that the scan's geometry cannot (a hood hides it)."""
import numpy as np

from shert_addon.core.fitting import diff_body
from shert_addon.core.fitting.optimise import FitState, Objective, StageSettings
from shert_addon.core.fitting.priors import face_vertices
from shert_addon.core.mesh_ops import vertex_normals
from shert_addon.core.inputs.params import Pose
from shert_addon.devkit.fit_bench import head_angle_deg


def test_face_vertices_sit_on_the_face(anny_body):
    b = anny_body
    f = face_vertices(b)
    assert set(f) == {"nose", "ear.L", "ear.R"}
    v = b.rest_vertices(b.default_shape())
    frames = b.rest_frames(b.default_shape())
    eye_l, eye_r = frames[b.bone_index("eye.L"), :3, 3], frames[b.bone_index("eye.R"), :3, 3]
    assert v[f["nose"], 1] < min(eye_l[1], eye_r[1]) - 0.02  # ahead of the eyes (the body faces -Y)
    assert abs(v[f["nose"], 0]) < 0.005
    assert v[f["ear.L"], 0] > eye_l[0] + 0.03 and v[f["ear.R"], 0] < eye_r[0] - 0.03  # the left ear at +X
    assert v[f["ear.L"], 1] > eye_l[1] + 0.03  # behind the eyes


def test_face_landmarks_turn_a_hidden_head(anny_body):
    """The scan's points leave out the head (a hood): only the nose and ear landmarks can
    tell the fit that the head is turned 30 degrees."""
    b = anny_body
    shape = b.default_shape()
    turned = np.zeros((b.n_bones, 3))
    head = b.bone_index("head")
    frames = b.rest_frames(shape)
    turned[head] = frames[head, :3, :3].T @ np.array([0.0, 0.0, np.radians(30)])  # about up, in the bone's frame
    truth = b.pose(shape, Pose(turned, np.zeros(3))).vertices
    labels = np.array([b.part_labels[k] for k in b.vertex_part])
    keep = ~np.isin(labels, ("head", "face"))
    points, normals = truth[keep], vertex_normals(truth, b.faces)[keep]
    landmarks = {i: (truth[i], 1.0) for i in face_vertices(b).values()}
    start = FitState(np.eye(3), np.zeros(3), np.zeros(3), np.zeros((b.n_bones, 3)), shape.copy(), "straight")
    cfg = StageSettings(iters=40, n_points=2000, sigma_cm=1.5, bones=1, shape=False, n_body=2000)
    angles = {}
    for name, lm in (("with", landmarks), ("without", None)):
        obj = Objective(diff_body(b), points, normals, vertex_landmarks=lm)
        state = obj.run(start.copy(), cfg)
        fitted = b.pose(shape, Pose(state.rotations, state.t)).vertices
        angles[name] = head_angle_deg(b, truth, fitted)
    assert angles["without"] > 20.0, angles  # nothing else turns the head
    assert angles["with"] < 8.0, angles
