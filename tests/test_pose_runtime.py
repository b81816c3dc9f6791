"""The numpy TFLite runtime and MediaPipe Pose pipeline of core/pose: single ops against
plain references, the flatbuffer reader, the interpreter on hand-made models, the model
files, and the whole detector against real mediapipe on renders of synthetic subjects."""
from __future__ import annotations

import importlib.util
import itertools
import sys

import numpy as np
import pytest
from scipy.signal import correlate2d

from shert_addon.core.fitting import keypoints as kp
from shert_addon.core.fitting.pose import detection as det
from shert_addon.core.fitting.pose import landmarks as lms
from shert_addon.core.fitting.pose import model_files
from shert_addon.core.fitting.pose import tflite_ops as ops
from shert_addon.core.fitting.pose.flatbuffer import FlatBufferError, Table
from shert_addon.core.fitting.pose.image_crop import NormalizedRect, bilinear_uint8, crop_to_tensor, sample_positions
from shert_addon.core.fitting.pose.interpreter import Interpreter, UnsupportedOpError
from shert_addon.core.fitting.pose.tflite_model import (ModelError, OperatorInfo, Sparsity, TensorInfo, TFLiteModel, parse_model)

RNG = np.random.default_rng(7)
MODELS = model_files.find_model_files()
needs_models = pytest.mark.skipif(MODELS is None, reason="MediaPipe Pose model files not found (assets/mediapipe_pose/ "
                                                         "or an installed mediapipe==0.10.14)")


def randn(*shape):
    return RNG.standard_normal(shape).astype(np.float32)


# ---------------------------------------------------------------- single ops

def conv_reference(x, filters, bias, stride, dilation, padding):
    """CONV_2D by explicit loops over output pixels and taps (float64)."""
    n, h, w, _ = x.shape
    cout, kh, kw, _ = filters.shape
    (oh, ow), (top, bottom, left, right) = ops._geometry((h, w), (kh, kw), stride, dilation, padding)
    xp = np.zeros((n, h + top + bottom, w + left + right, x.shape[3]))
    xp[:, top:top + h, left:left + w] = x
    out = np.zeros((n, oh, ow, cout)) + bias
    for b, y, z, i, j in itertools.product(range(n), range(oh), range(ow), range(kh), range(kw)):
        out[b, y, z] += filters[:, i, j, :] @ xp[b, y * stride[0] + i * dilation[0], z * stride[1] + j * dilation[1]]
    return out


@pytest.mark.parametrize("stride,dilation,padding,kernel", [
    ((1, 1), (1, 1), "SAME", 1), ((1, 1), (1, 1), "SAME", 3), ((2, 2), (1, 1), "SAME", 3),
    ((2, 1), (1, 1), "VALID", 3), ((1, 1), (2, 2), "SAME", 3), ((2, 2), (1, 1), "VALID", 2)])
def test_conv2d_matches_explicit_loops(stride, dilation, padding, kernel):
    x, filters, bias = randn(2, 7, 6, 3), randn(4, kernel, kernel, 3), randn(4)
    got = ops.conv2d(x, filters, bias, stride, dilation, padding)
    ref = conv_reference(x, filters, bias, stride, dilation, padding)
    assert got.shape == ref.shape and got.dtype == np.float32
    assert np.abs(got - ref).max() < 1e-4


def test_conv2d_single_channel_is_scipy_correlation():
    x, filters = randn(1, 9, 8, 1), randn(1, 3, 3, 1)
    got = ops.conv2d(x, filters, None, padding="SAME")[0, :, :, 0]
    assert np.abs(got - correlate2d(x[0, :, :, 0], filters[0, :, :, 0], mode="same")).max() < 1e-5


def test_fused_activations():
    x = np.linspace(-8, 8, 33, dtype=np.float32)
    assert np.array_equal(ops.activate(x.copy(), "RELU6"), np.clip(x, 0, 6))
    assert np.array_equal(ops.activate(x.copy(), "RELU"), np.maximum(x, 0))
    assert np.array_equal(ops.activate(x.copy(), "RELU_N1_TO_1"), np.clip(x, -1, 1))
    with pytest.raises(NotImplementedError, match="SIGN_BIT"):
        ops.activate(x.copy(), "SIGN_BIT")


def depthwise_reference(x, filters, bias, stride, dilation, padding, multiplier):
    """DEPTHWISE_CONV_2D by explicit loops over taps (float64)."""
    n, h, w, _ = x.shape
    _, kh, kw, c = filters.shape
    x = np.repeat(x, multiplier, axis=3)
    (oh, ow), (top, bottom, left, right) = ops._geometry((h, w), (kh, kw), stride, dilation, padding)
    xp = np.zeros((n, h + top + bottom, w + left + right, c))
    xp[:, top:top + h, left:left + w] = x
    out = np.zeros((n, oh, ow, c)) + bias
    for y, z, i, j in itertools.product(range(oh), range(ow), range(kh), range(kw)):
        out[:, y, z] += xp[:, y * stride[0] + i * dilation[0], z * stride[1] + j * dilation[1]] * filters[0, i, j]
    return out


@pytest.mark.parametrize("channels", [5, ops.DepthwiseConv.WIDE + 8])  # both strategies: phases + rows, direct
@pytest.mark.parametrize("stride,dilation,padding,kernel,multiplier", [
    ((1, 1), (1, 1), "SAME", 3, 1), ((1, 1), (1, 1), "SAME", 5, 1), ((2, 2), (1, 1), "SAME", 3, 1),
    ((2, 2), (1, 1), "VALID", 5, 1), ((2, 1), (1, 1), "SAME", 3, 2), ((1, 1), (2, 2), "SAME", 3, 1),
    ((3, 3), (2, 1), "SAME", 3, 1)])
def test_depthwise_conv_matches_explicit_loops(channels, stride, dilation, padding, kernel, multiplier):
    x = randn(2, 11, 9, channels)
    filters, bias = randn(1, kernel, kernel, channels * multiplier), randn(channels * multiplier)
    got = ops.depthwise_conv2d(x, filters, bias, stride, dilation, padding, multiplier, "RELU6")
    ref = np.clip(depthwise_reference(x, filters, bias, stride, dilation, padding, multiplier), 0, 6)
    assert got.shape == ref.shape and np.abs(got - ref).max() < 1e-4


def test_depthwise_conv_with_explicit_pads_equals_pad_then_valid():
    """The interpreter folds PAD into the depthwise conv that reads it."""
    x, filters, bias = randn(1, 10, 10, 6), randn(1, 3, 3, 6), randn(6)
    padded = ops.pad(x, np.array([[0, 0], [1, 2], [0, 1], [0, 0]]))
    ref = ops.depthwise_conv2d(padded, filters, bias, (2, 2), padding="VALID")
    got = ops.DepthwiseConv(x.shape, filters, bias, (2, 2), pads=(1, 2, 0, 1))(x)
    assert got.shape == ref.shape and np.abs(got - ref).max() < 1e-5


def test_prepared_kernels_reuse_their_scratch_without_leaking_between_calls():
    """Zero borders kept in shared scratch stay zero: a second input gives its own result."""
    scratch = ops.Scratch()
    conv = ops.DepthwiseConv((1, 8, 8, 4), randn(1, 3, 3, 4), None, padding="SAME", scratch=scratch)
    a, b = randn(1, 8, 8, 4), randn(1, 8, 8, 4)
    first = conv(a).copy()
    conv(b)
    assert np.array_equal(conv(a), first)


def test_max_pool_ignores_same_padding():
    x = -np.abs(randn(1, 5, 5, 2)) - 1  # all negative: a zero border would win
    got = ops.max_pool2d(x, (2, 2), (2, 2), "SAME")
    ref = np.full((1, 3, 3, 2), -np.inf)
    for y, z, i, j in itertools.product(range(3), range(3), range(2), range(2)):
        if 2 * y + i < 5 and 2 * z + j < 5:
            ref[0, y, z] = np.maximum(ref[0, y, z], x[0, 2 * y + i, 2 * z + j])
    assert np.array_equal(got, ref)


def resize_reference(x, size, align_corners, half_pixel_centers):
    """TFLite's reference ResizeBilinear, one output pixel at a time."""
    n, h, w, c = x.shape
    out = np.zeros((n, size[0], size[1], c))
    sy = (h - 1) / (size[0] - 1) if align_corners and size[0] > 1 else h / size[0]
    sx = (w - 1) / (size[1] - 1) if align_corners and size[1] > 1 else w / size[1]
    for y, z in itertools.product(range(size[0]), range(size[1])):
        fy = (y + 0.5) * sy - 0.5 if half_pixel_centers else y * sy
        fx = (z + 0.5) * sx - 0.5 if half_pixel_centers else z * sx
        y0, x0 = max(int(np.floor(fy)), 0), max(int(np.floor(fx)), 0)
        y1, x1 = min(int(np.ceil(fy)), h - 1), min(int(np.ceil(fx)), w - 1)
        dy, dx = fy - y0, fx - x0
        out[:, y, z] = (x[:, y0, x0] * (1 - dy) * (1 - dx) + x[:, y1, x0] * dy * (1 - dx)
                        + x[:, y0, x1] * (1 - dy) * dx + x[:, y1, x1] * dy * dx)
    return out


@pytest.mark.parametrize("align_corners,half_pixel_centers", [(False, True), (True, False), (False, False)])
@pytest.mark.parametrize("size", [(8, 10), (3, 2)])
def test_resize_bilinear_matches_tflite_reference(align_corners, half_pixel_centers, size):
    x = randn(2, 4, 5, 3)
    got = ops.resize_bilinear(x, size, align_corners, half_pixel_centers)
    assert np.abs(got - resize_reference(x, size, align_corners, half_pixel_centers)).max() < 1e-5


def test_depth_to_space_places_channel_blocks():
    x = randn(1, 2, 3, 8)  # block 2: 2 output channels
    got = ops.depth_to_space(x, 2)
    assert got.shape == (1, 4, 6, 2)
    for h, w, i, j, c in itertools.product(range(2), range(3), range(2), range(2), range(2)):
        assert got[0, 2 * h + i, 2 * w + j, c] == x[0, h, w, (i * 2 + j) * 2 + c]


def test_pad_and_logistic():
    x = randn(1, 2, 3, 1)
    got = ops.pad(x, np.array([[0, 0], [1, 0], [0, 2], [0, 0]]))
    assert got.shape == (1, 3, 5, 1) and np.array_equal(got[:, 1:, :3], x) and got.sum() == x.sum()
    assert np.allclose(ops.logistic(np.array([0.0, 2.0], np.float32)), [0.5, 1 / (1 + np.exp(-2))])


def test_densify_csr_matrix():
    """The schema's example: a 4x4 matrix with dimension 0 dense and dimension 1 CSR."""
    dense = np.array([[1, 0, 2, 0], [0, 0, 0, 0], [0, 3, 0, 4], [5, 0, 0, 6]], np.float32)
    values = np.array([1, 2, 3, 4, 5, 6], np.float32)
    got = ops.densify(values, (4, 4), np.array([0, 1]), np.array([], np.int64),
                      [("DENSE", 4), ("SPARSE_CSR", np.array([0, 2, 2, 4, 6]), np.array([0, 2, 1, 3, 0, 3]))])
    assert np.array_equal(got, dense)


def test_densify_block_sparse_with_traversal_order():
    """2x2 blocks of a 4x4 matrix: block rows dense, block columns CSR, blocks stored dense
    (traversal 0, 1, then the block dims of 0 and 1); blocks (0, 1) and (1, 0) present."""
    dense = np.zeros((4, 4), np.float32)
    dense[0:2, 2:4] = [[1, 2], [3, 4]]
    dense[2:4, 0:2] = [[5, 6], [7, 8]]
    got = ops.densify(np.arange(1, 9, dtype=np.float32), (4, 4), np.array([0, 1, 2, 3]), np.array([0, 1]),
                      [("DENSE", 2), ("SPARSE_CSR", np.array([0, 1, 2]), np.array([1, 0])), ("DENSE", 2),
                       ("DENSE", 2)])
    assert np.array_equal(got, dense)


# ---------------------------------------------------------------- flatbuffers and models

def test_flatbuffer_reader_reads_what_the_builder_wrote():
    flatbuffers = pytest.importorskip("flatbuffers", reason="the flatbuffers package builds the test buffer")
    b = flatbuffers.Builder(0)
    name = b.CreateString("conv")
    b.StartVector(4, 3, 4)
    for v in (7, -2, 5)[::-1]:
        b.PrependInt32(v)
    shape = b.EndVector()
    b.StartObject(2)  # child: field 0 = int8 9
    b.PrependInt8Slot(0, 9, 0)
    child = b.EndObject()
    b.StartObject(5)  # root: 0 uint32, 1 string, 2 int32 vector, 3 table, 4 absent
    b.PrependUint32Slot(0, 3, 0)
    b.PrependUOffsetTRelativeSlot(1, name, 0)
    b.PrependUOffsetTRelativeSlot(2, shape, 0)
    b.PrependUOffsetTRelativeSlot(3, child, 0)
    b.Finish(b.EndObject())
    t = Table.root(bytes(b.Output()))
    assert t.scalar(0, "I") == 3 and t.string(1) == "conv"
    assert t.vector(2, np.int32).tolist() == [7, -2, 5]
    assert t.table(3).scalar(0, "b") == 9 and t.table(3).scalar(1, "i", 42) == 42
    assert t.table(4) is None and t.vector(4, np.int32).size == 0 and not t.has(4)


def test_malformed_model_is_a_clear_error():
    with pytest.raises(ModelError, match="TFL3"):
        parse_model(b"\x00" * 64)
    with pytest.raises(FlatBufferError):
        Table.root(b"\xff\xff\xff\x7f" + b"TFL3" + b"\x00" * 8)


def _model(ops_list, tensors, inputs, outputs):
    return TFLiteModel(tensors, ops_list, inputs, outputs)


def test_interpreter_folds_constants_prunes_and_reuses_buffers():
    """x -> CONV(1x1, float16 filters via DEQUANTIZE, sparse bias via DENSIFY) -> ADD(x) ->
    RESHAPE; a second branch no requested output needs is left out."""
    filters16 = randn(3, 1, 1, 3).astype(np.float16)
    bias_values = np.array([0.5, -1.0], np.float32)  # the dense bias is [0.5, 0, -1]
    sparsity = Sparsity(np.array([0]), np.array([], np.int64), [("SPARSE_CSR", np.array([0, 2]), np.array([0, 2]))])
    tensors = [TensorInfo("x", (1, 4, 4, 3), np.dtype(np.float32)),
               TensorInfo("w16", (3, 1, 1, 3), np.dtype(np.float16), filters16),
               TensorInfo("w", (3, 1, 1, 3), np.dtype(np.float32)),
               TensorInfo("b_sparse", (3,), np.dtype(np.float32), bias_values, sparsity),
               TensorInfo("b", (3,), np.dtype(np.float32)),
               TensorInfo("conv", (1, 4, 4, 3), np.dtype(np.float32)),
               TensorInfo("sum", (1, 4, 4, 3), np.dtype(np.float32)),
               TensorInfo("shape", (2,), np.dtype(np.int32), np.array([1, 48], np.int32)),
               TensorInfo("out", (1, 48), np.dtype(np.float32)),
               TensorInfo("unused", (1, 4, 4, 3), np.dtype(np.float32))]
    conv_options = {"padding": "SAME", "stride": (1, 1), "dilation": (1, 1), "activation": "NONE"}
    operators = [OperatorInfo("DEQUANTIZE", [1], [2]), OperatorInfo("DENSIFY", [3], [4]),
                 OperatorInfo("CONV_2D", [0, 2, 4], [5], conv_options),
                 OperatorInfo("ADD", [5, 0], [6], {"activation": "RELU"}),
                 OperatorInfo("RESHAPE", [6, 7], [8], {"new_shape": []}),
                 OperatorInfo("SOFTMAX", [0], [9])]  # unsupported, but nothing requested reads it
    model = _model(operators, tensors, [0], [8, 9])
    x = randn(1, 4, 4, 3)
    it = Interpreter(model, outputs=["out"])
    assert it.n_steps == 3  # DEQUANTIZE and DENSIFY folded into constants, SOFTMAX pruned
    ref = np.maximum(x @ filters16.astype(np.float32)[:, 0, 0, :].T + [0.5, 0.0, -1.0] + x, 0).reshape(1, 48)
    first = it.run(x)["out"]
    assert np.abs(first - ref).max() < 1e-5
    it.run(randn(1, 4, 4, 3))  # buffers are reused: the first result was a copy
    assert np.abs(first - ref).max() < 1e-5
    with pytest.raises(UnsupportedOpError, match="SOFTMAX"):
        Interpreter(model)  # every output requested: the unsupported op is needed
    with pytest.raises(ValueError, match="input shape"):
        it.run(randn(1, 4, 4, 2))


def test_interpreter_glue_and_pad_fusion_match_the_kernels_composed():
    """x -> PAD -> DEPTHWISE (VALID, stride 2: the PAD is folded into it) -> MAX_POOL ->
    RESIZE_BILINEAR -> DEPTH_TO_SPACE, concatenated with a second DEPTH_TO_SPACE branch,
    -> LOGISTIC: the interpreter's result equals the kernels called one after another."""
    f32 = np.dtype(np.float32)
    x, filters, bias = randn(1, 12, 12, 8), randn(1, 3, 3, 8), randn(8)
    paddings = np.array([[0, 0], [1, 1], [1, 1], [0, 0]], np.int32)
    tensors = [TensorInfo("x", (1, 12, 12, 8), f32), TensorInfo("paddings", (4, 2), np.dtype(np.int32), paddings),
               TensorInfo("padded", (1, 14, 14, 8), f32), TensorInfo("w", (1, 3, 3, 8), f32, filters),
               TensorInfo("b", (8,), f32, bias), TensorInfo("dw", (1, 6, 6, 8), f32),
               TensorInfo("pool", (1, 3, 3, 8), f32), TensorInfo("size", (2,), np.dtype(np.int32), np.array([6, 6])),
               TensorInfo("up", (1, 6, 6, 8), f32), TensorInfo("d2s", (1, 12, 12, 2), f32),
               TensorInfo("d2s_x", (1, 24, 24, 2), f32), TensorInfo("half", (1, 12, 12, 2), f32),
               TensorInfo("cat", (1, 12, 12, 4), f32), TensorInfo("out", (1, 12, 12, 4), f32)]
    dw = {"padding": "VALID", "stride": (2, 2), "dilation": (1, 1), "depth_multiplier": 1, "activation": "RELU6"}
    operators = [OperatorInfo("PAD", [0, 1], [2]), OperatorInfo("DEPTHWISE_CONV_2D", [2, 3, 4], [5], dw),
                 OperatorInfo("MAX_POOL_2D", [5], [6], {"padding": "VALID", "stride": (2, 2), "filter": (2, 2),
                                                        "activation": "NONE"}),
                 OperatorInfo("RESIZE_BILINEAR", [6, 7], [8], {"align_corners": False, "half_pixel_centers": True}),
                 OperatorInfo("DEPTH_TO_SPACE", [8], [9], {"block_size": 2}),
                 OperatorInfo("DEPTH_TO_SPACE", [0], [10], {"block_size": 2}),
                 OperatorInfo("MAX_POOL_2D", [10], [11], {"padding": "VALID", "stride": (2, 2), "filter": (2, 2),
                                                         "activation": "NONE"}),
                 OperatorInfo("CONCATENATION", [9, 11], [12], {"axis": -1, "activation": "NONE"}),
                 OperatorInfo("LOGISTIC", [12], [13])]
    it = Interpreter(_model(operators, tensors, [0], [13]))
    assert it.n_steps == len(operators) - 1  # the PAD went into the depthwise conv
    step = ops.depthwise_conv2d(ops.pad(x, paddings), filters, bias, (2, 2), padding="VALID", activation="RELU6")
    step = ops.depth_to_space(ops.resize_bilinear(ops.max_pool2d(step, (2, 2), (2, 2)), (6, 6), False, True), 2)
    other = ops.max_pool2d(ops.depth_to_space(x, 2), (2, 2), (2, 2))
    ref = ops.logistic(np.concatenate([step, other], axis=-1))
    assert np.abs(it.run(x)["out"] - ref).max() < 1e-6


@needs_models
def test_the_pose_models_parse_as_published():
    detector = Interpreter(MODELS.detection)
    m = detector.model
    assert detector.input_shape == (1, 224, 224, 3)
    assert [m.tensors[i].shape for i in m.outputs] == [(1, 2254, 12), (1, 2254, 1)]
    assert sum(t.sparsity is not None for t in m.tensors) == 38  # its sparse float16 weights
    assert {op.op for op in m.operators} <= set(ops_names := {"PAD", "DEQUANTIZE", "CONV_2D", "DEPTHWISE_CONV_2D",
                                                              "DENSIFY", "ADD", "DEPTH_TO_SPACE", "RESIZE_BILINEAR",
                                                              "RESHAPE", "CONCATENATION", "MAX_POOL_2D", "LOGISTIC"})
    landmarker = Interpreter(MODELS.landmark)
    assert landmarker.input_shape == (1, 256, 256, 3)
    assert [landmarker.model.tensors[i].shape for i in landmarker.model.outputs] == [
        (1, 195), (1, 1), (1, 256, 256, 1), (1, 64, 64, 39), (1, 117)]
    assert {op.op for op in landmarker.model.operators} <= ops_names
    pruned = Interpreter(MODELS.landmark, outputs=["Identity", "Identity_1", "Identity_3"])
    assert pruned.n_steps < landmarker.n_steps  # no segmentation or world-landmark head


def test_models_run_with_one_blas_thread_and_restore_the_count():
    from shert_addon.core.fitting.pose.blas_threads import openblas_controls, single_blas_thread

    controls = openblas_controls()
    if not controls:
        pytest.skip("no OpenBLAS bundled with numpy / scipy here (another BLAS): nothing to set")
    before = [get() for get, _ in controls]
    for _, put in controls:
        put(2)
    with single_blas_thread():
        assert [get() for get, _ in controls] == [1] * len(controls)
    assert [get() for get, _ in controls] == [2] * len(controls)
    for (_, put), count in zip(controls, before):
        put(count)


# ---------------------------------------------------------------- model files

def test_model_files_are_found_in_the_zip_layout(tmp_path, monkeypatch):
    """In the built zip the package root is the add-on root: <root>/core/fitting/pose/model_files.py
    looks in <root>/assets/mediapipe_pose/ first."""
    root = tmp_path / "addon"
    (root / "core" / "fitting" / "pose").mkdir(parents=True)
    (root / "core" / "fitting" / "pose" / "model_files.py").write_text(open(model_files.__file__).read())
    assets = root / "assets" / "mediapipe_pose"
    assets.mkdir(parents=True)
    for name in (model_files.DETECTION_FILE, model_files.LANDMARK_FILE):
        (assets / name).write_bytes(b"stand-in")
    spec = importlib.util.spec_from_file_location("zip_model_files", root / "core" / "fitting" / "pose" / "model_files.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "zip_model_files", module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    found = module.find_model_files()
    assert found.detection == assets / model_files.DETECTION_FILE and found.landmark.parent == assets
    (assets / model_files.LANDMARK_FILE).unlink()  # one file missing: that place does not count
    monkeypatch.setattr(module, "mediapipe_folder", lambda: None)
    assert module.find_model_files() is None
    with pytest.raises(module.ModelFilesMissing, match="pip install --no-deps mediapipe==0.10.14"):
        module.require_model_files()


def test_mediapipe_is_looked_up_without_being_imported():
    before = "mediapipe" in sys.modules
    model_files.mediapipe_folder()
    model_files.find_model_files()
    assert ("mediapipe" in sys.modules) == before


def test_without_model_files_the_detector_says_what_to_do(monkeypatch):
    monkeypatch.setattr(model_files, "asset_folders", lambda: [])
    monkeypatch.setattr(model_files, "mediapipe_folder", lambda: None)
    assert not kp.detector_available()
    with pytest.raises(FileNotFoundError, match="reinstall the add-on .*pip install --no-deps mediapipe==0.10.14"):
        kp.keypoint_detector()


# ---------------------------------------------------------------- pipeline pieces

def test_anchors_follow_the_ssd_options():
    anchors = det.ssd_anchors()
    assert anchors.shape == (2254, 2)  # 28x28x2 + 14x14x2 + 7x7x6
    assert np.allclose(anchors[:2], [0.5 / 28, 0.5 / 28]) and np.allclose(anchors[2], [1.5 / 28, 0.5 / 28])
    assert np.allclose(anchors[1568], [0.5 / 14, 0.5 / 14]) and np.allclose(anchors[-1], [6.5 / 7, 6.5 / 7])
    assert np.allclose(anchors[1960:1966], 0.5 / 7)  # the three stride-32 layers merged per cell


def test_weighted_nms_averages_overlapping_boxes_by_score():
    kps = np.zeros((4, 2))
    a = det.Detection(0.9, np.array([0.1, 0.1, 0.5, 0.5]), kps + 0.2)
    b = det.Detection(0.6, np.array([0.12, 0.1, 0.52, 0.5]), kps + 0.3)  # overlaps a
    c = det.Detection(0.7, np.array([0.6, 0.6, 0.9, 0.9]), kps + 0.8)  # apart
    out = det.weighted_nms([b, c, a])
    assert [d.score for d in out] == [0.9, 0.7]
    assert np.allclose(out[0].box, (0.9 * a.box + 0.6 * b.box) / 1.5)
    assert np.allclose(out[0].keypoints, (0.9 * 0.2 + 0.6 * 0.3) / 1.5) and np.allclose(out[1].box, c.box)


def test_decode_keeps_confident_boxes_relative_to_their_anchor():
    anchors = np.array([[0.25, 0.5], [0.75, 0.5]], np.float32)
    raw = np.zeros((2, 12), np.float32)
    raw[0, :4] = [22.4, 0, 44.8, 22.4]  # centre 0.1 right of its anchor, 0.2 x 0.1
    raw[0, 4:6] = [-22.4, 11.2]
    found = det.decode(raw, np.array([3.0, -3.0]), anchors, 0.5)
    assert len(found) == 1 and abs(found[0].score - 1 / (1 + np.exp(-3))) < 1e-6
    assert np.allclose(found[0].box, [0.25, 0.45, 0.45, 0.55]) and np.allclose(found[0].keypoints[0], [0.15, 0.55])


def test_roi_is_centred_on_the_hips_turned_to_the_size_point():
    upright = det.Detection(1.0, np.zeros(4), np.array([[0.5, 0.6], [0.5, 0.4], [0, 0], [0, 0]]))
    roi = det.detection_to_roi(upright, (200, 100))  # size point 20 px above the hips
    assert roi.rotation == 0 and (roi.x_center, roi.y_center) == (0.5, 0.6)
    assert np.isclose(roi.width * 200, 50) and np.isclose(roi.height * 100, 50)  # 2 x 20 px x 1.25, square
    lying = det.Detection(1.0, np.zeros(4), np.array([[0.5, 0.5], [0.6, 0.5], [0, 0], [0, 0]]))
    assert np.isclose(det.detection_to_roi(lying, (100, 100)).rotation, np.pi / 2)  # head to the right


def test_bilinear_crop_samples_on_the_subpixel_grid():
    image = RNG.integers(0, 256, (6, 7, 3), dtype=np.uint8)
    pos = np.array([[[2.25, 1.5], [0.0, 0.0], [6.5, 5.0], [-1.0, 2.0]]])  # 1/32 multiples; the last two outside
    got = bilinear_uint8(image, pos, "replicate").transpose(1, 2, 0)  # channels last
    v = image.astype(float)
    assert np.array_equal(got[0, 0], np.floor(0.5 * (0.75 * v[1, 2] + 0.25 * v[1, 3])
                                              + 0.5 * (0.75 * v[2, 2] + 0.25 * v[2, 3]) + 0.5))
    assert np.array_equal(got[0, 1], image[0, 0]) and np.array_equal(got[0, 3], image[2, 0])
    assert np.array_equal(got[0, 2], image[5, 6])  # replicated edge
    zero = bilinear_uint8(image, pos, "zero").transpose(1, 2, 0)
    assert np.array_equal(zero[0, 2], np.floor(0.5 * v[5, 6] + 0.5)) and not zero[0, 3].any()


def test_crop_maps_the_rectangle_corners_to_the_tensor_corners():
    rect = NormalizedRect(0.5, 0.5, 0.5, 0.25, np.pi / 2)  # 100 x 50 px of a 200 x 200 image, turned
    pos = sample_positions((100.0, 100.0, 100.0, 50.0, np.pi / 2), (4, 2))
    assert np.allclose(pos[0, 0], [125, 50]) and np.allclose(pos[0, 2], [125, 100])  # width runs down
    tensor, padding = crop_to_tensor(np.zeros((200, 200, 3), np.uint8), rect, (4, 4), (-1.0, 1.0), "zero")
    assert tensor.shape == (1, 4, 4, 3) and np.all(tensor == -1.0) and padding == (0.0, 0.25, 0.0, 0.25)


def test_heatmap_refinement_moves_to_the_weighted_peak():
    heatmap = np.full((64, 64, 2), -20.0, np.float32)
    heatmap[30, 40, 0] = 10.0  # a sharp peak near the first landmark
    points = np.array([[41.5 / 64, 31.2 / 64, 0, 0.9], [0.5, 0.5, 0, 0.9]])
    refined = lms.refine_from_heatmap(points, heatmap)
    assert np.allclose(refined[0, :2], [40 / 64, 30 / 64], atol=1e-6)  # cell index / size
    assert np.array_equal(refined[1], points[1])  # not confident: unchanged


def test_projection_turns_about_the_roi_centre():
    roi = NormalizedRect(0.4, 0.6, 0.2, 0.2, np.pi / 2)
    out = lms.project(np.array([[0.5, 0.5], [1.0, 0.5]]), roi)
    assert np.allclose(out, [[0.4, 0.6], [0.4, 0.7]])  # the crop's right edge points down the image


# ---------------------------------------------------------------- against mediapipe

@pytest.fixture(scope="module")
def subject_views(anny_body):
    """8 grey 512 x 512 renders (keypoints.render_views) of each of three synthetic scans:
    tight clothes, arms out at shoulder height, and a realistic clothed one (fists, hood)."""
    from shert_addon.devkit.pose_bench import subject_renders

    return subject_renders(anny_body)


@pytest.fixture(scope="module")
def mediapipe_pose():
    from shert_addon.devkit.pose_bench import mediapipe_detector

    try:
        return mediapipe_detector()
    except ImportError as exc:
        pytest.skip(f"real mediapipe is not installed ({exc}): bash scripts/setup.sh")


def test_arms_out_pose_puts_the_elbows_at_shoulder_height(anny_body):
    from shert_addon.core.body import lbs
    from shert_addon.devkit.pose_bench import arms_out
    from shert_addon.devkit.subjects import random_params

    params = arms_out(anny_body, random_params(anny_body, 2))
    frames = anny_body.rest_frames(params.shape)
    world, _ = lbs.forward_kinematics(frames, anny_body.parents, params.pose.matrices(), params.pose.translation)
    for side in (".L", ".R"):
        shoulder, elbow = (world[anny_body.bone_index(b + side), :3, 3] for b in ("upperarm01", "lowerarm01"))
        arm = elbow - shoulder
        assert abs(arm[2]) < 0.25 * np.linalg.norm(arm), side  # within ~15 degrees of horizontal


JOINTS = [kp.MP_NOSE] + [j for pair in (*kp.MP_JOINTS.values(), *kp.MP_FACE.values()) for j in pair]


@needs_models
def test_runtime_matches_mediapipe_on_subject_renders(subject_views, mediapipe_pose):
    """Per landmark pixel error and visibility difference to mediapipe 0.10.14 over 8 views
    of three subjects: median < 1 px, max < 3 px on the visible joints (mediapipe's
    visibility >= 0.5), and a person found in exactly the views mediapipe finds one."""
    ours = kp.keypoint_detector()
    errors, joint_errors, visibility, found = [], [], [], 0
    for name, (views, images) in subject_views.items():
        for k, image in enumerate(images):
            ref, got = mediapipe_pose(image), ours(image)
            assert (ref is None) == (got is None), f"{name} view {k}: mediapipe found {ref is not None}"
            if ref is None:
                continue
            found += 1
            err = np.linalg.norm(got[:, :2] - ref[:, :2], axis=1)
            visible = [j for j in JOINTS if ref[j, 2] >= 0.5]
            errors.append(err)
            joint_errors.append(err[visible])
            visibility.append(np.abs(got[:, 2] - ref[:, 2]))
    errors, joint_errors, visibility = map(np.concatenate, (errors, joint_errors, visibility))
    print(f"\n{found} of {sum(len(v[1]) for v in subject_views.values())} views with a person; "
          f"landmark error median {np.median(errors):.4f} px, max {errors.max():.4f} px; visible joints max "
          f"{joint_errors.max():.4f} px ({len(joint_errors)}); visibility difference max {visibility.max():.2e}")
    assert found >= 20  # the subjects are found in most views
    assert np.median(errors) < 1.0 and joint_errors.max() < 3.0
    assert visibility.max() < 0.02
