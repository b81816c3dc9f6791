"""A TFLite model file read into plain Python objects: its tensors (shape, dtype, constant
data, sparsity) and its operators (name, inputs, outputs, builtin options), for the first
subgraph. Reads the flatbuffer with ``flatbuffer.Table`` (field indices follow TFLite's
schema.fbs); no tflite / flatbuffers package needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .flatbuffer import FlatBufferError, Table


class ModelError(ValueError):
    """The file is not a TFLite model this reader can use."""


# TensorType -> numpy dtype (the types a float model uses)
TENSOR_TYPES = {0: np.float32, 1: np.float16, 2: np.int32, 3: np.uint8, 4: np.int64, 6: np.bool_, 7: np.int16,
                9: np.int8, 10: np.float64}
# BuiltinOperator codes of the ops the interpreter knows, and a few more for readable errors
BUILTIN_OPS = {0: "ADD", 1: "AVERAGE_POOL_2D", 2: "CONCATENATION", 3: "CONV_2D", 4: "DEPTHWISE_CONV_2D",
               5: "DEPTH_TO_SPACE", 6: "DEQUANTIZE", 9: "FULLY_CONNECTED", 14: "LOGISTIC", 17: "MAX_POOL_2D",
               18: "MUL", 19: "RELU", 21: "RELU6", 22: "RESHAPE", 23: "RESIZE_BILINEAR", 25: "SOFTMAX",
               28: "TANH", 32: "CUSTOM", 34: "PAD", 39: "TRANSPOSE", 40: "MEAN", 41: "SUB", 49: "SPLIT",
               54: "PRELU", 60: "PADV2", 67: "TRANSPOSE_CONV", 97: "RESIZE_NEAREST_NEIGHBOR", 98: "LEAKY_RELU",
               114: "QUANTIZE", 117: "HARD_SWISH", 124: "DENSIFY"}
ACTIVATIONS = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6", 4: "TANH", 5: "SIGN_BIT"}
PADDINGS = {0: "SAME", 1: "VALID"}


def _conv_options(t: Table) -> dict:
    return {"padding": PADDINGS[t.scalar(0, "b")], "stride": (t.scalar(2, "i"), t.scalar(1, "i")),
            "activation": ACTIVATIONS[t.scalar(3, "b")], "dilation": (t.scalar(5, "i", 1), t.scalar(4, "i", 1))}


def _depthwise_options(t: Table) -> dict:
    return {"padding": PADDINGS[t.scalar(0, "b")], "stride": (t.scalar(2, "i"), t.scalar(1, "i")),
            "depth_multiplier": t.scalar(3, "i"), "activation": ACTIVATIONS[t.scalar(4, "b")],
            "dilation": (t.scalar(6, "i", 1), t.scalar(5, "i", 1))}


def _pool_options(t: Table) -> dict:
    return {"padding": PADDINGS[t.scalar(0, "b")], "stride": (t.scalar(2, "i"), t.scalar(1, "i")),
            "filter": (t.scalar(4, "i"), t.scalar(3, "i")), "activation": ACTIVATIONS[t.scalar(5, "b")]}


# op name -> reader of its builtin options table (an op without one gets {})
OPTION_READERS = {
    "CONV_2D": _conv_options,
    "DEPTHWISE_CONV_2D": _depthwise_options,
    "MAX_POOL_2D": _pool_options,
    "AVERAGE_POOL_2D": _pool_options,
    "ADD": lambda t: {"activation": ACTIVATIONS[t.scalar(0, "b")]},
    "CONCATENATION": lambda t: {"axis": t.scalar(0, "i"), "activation": ACTIVATIONS[t.scalar(1, "b")]},
    "RESHAPE": lambda t: {"new_shape": [int(v) for v in t.vector(0, np.int32)]},
    "RESIZE_BILINEAR": lambda t: {"align_corners": t.scalar(2, "?", False),
                                  "half_pixel_centers": t.scalar(3, "?", False)},
    "DEPTH_TO_SPACE": lambda t: {"block_size": t.scalar(0, "i")},
}


@dataclass
class Sparsity:
    """TFLite's SparsityParameters: traversal_order (n,), block_map (b,), and per traversed
    dimension ("DENSE", size) or ("SPARSE_CSR", segments (m+1,), indices (nnz,))."""

    traversal_order: np.ndarray
    block_map: np.ndarray
    dims: list[tuple]


@dataclass
class TensorInfo:
    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    data: np.ndarray | None = None  # constant values (for a sparse tensor: its packed values, 1-D)
    sparsity: Sparsity | None = None


@dataclass
class OperatorInfo:
    op: str
    inputs: list[int]  # tensor indices, -1 for an omitted optional input
    outputs: list[int]
    options: dict = field(default_factory=dict)


@dataclass
class TFLiteModel:
    tensors: list[TensorInfo]
    operators: list[OperatorInfo]
    inputs: list[int]
    outputs: list[int]
    version: int = 3

    def tensor_index(self, name: str) -> int:
        for i, t in enumerate(self.tensors):
            if t.name == name:
                return i
        raise KeyError(f"no tensor named {name!r}")


class _NoOptions:
    """Stands for an absent options table: every field at its schema default."""

    @staticmethod
    def scalar(index, fmt, default=0):
        return default

    @staticmethod
    def vector(index, dtype):
        return np.zeros(0, dtype)


def _sparsity(t: Table) -> Sparsity:
    dims = []
    index_types = {1: np.int32, 2: np.uint16, 3: np.uint8}
    for d in t.tables(2):
        if d.scalar(0, "b") == 0:
            dims.append(("DENSE", d.scalar(1, "i")))
            continue
        seg_type, idx_type = d.scalar(2, "B"), d.scalar(4, "B")
        if seg_type not in index_types or idx_type not in index_types:
            raise ModelError(f"sparse tensor: unknown index vector types {seg_type}, {idx_type}")
        segments = d.table(3).vector(0, index_types[seg_type]).astype(np.int64)
        indices = d.table(5).vector(0, index_types[idx_type]).astype(np.int64)
        dims.append(("SPARSE_CSR", segments, indices))
    return Sparsity(t.vector(0, np.int32).astype(np.int64), t.vector(1, np.int32).astype(np.int64), dims)


def _buffer_bytes(buf: Table | None, file: memoryview) -> memoryview:
    """A Buffer's bytes: inline data, or (models over 2 GB) ``offset``/``size`` into the file."""
    if buf is None:
        return memoryview(b"")
    offset, size = buf.scalar(1, "Q"), buf.scalar(2, "Q")
    if offset > 1:
        if offset + size > len(file):
            raise ModelError("tensor buffer runs past the end of the file")
        return file[offset: offset + size]
    return buf.bytes_view(0)


def parse_model(data: bytes) -> TFLiteModel:
    """Parse the bytes of a .tflite file (its first subgraph)."""
    file = memoryview(data)
    try:
        if bytes(file[4:8]) != b"TFL3":
            raise ModelError("not a TFLite flatbuffer (no 'TFL3' identifier)")
        root = Table.root(file)
        version = root.scalar(0, "I")
        codes = []
        for c in root.tables(1):
            code = max(c.scalar(0, "b"), c.scalar(3, "i"))
            codes.append(c.string(1) if code == 32 else BUILTIN_OPS.get(code, f"builtin op {code}"))
        buffers = root.tables(4)
        subgraphs = root.tables(2)
        if not subgraphs:
            raise ModelError("the model has no subgraph")
        graph = subgraphs[0]
        tensors = []
        for t in graph.tables(0):
            type_code = t.scalar(1, "b")
            if type_code not in TENSOR_TYPES:
                raise ModelError(f"tensor {t.string(3)!r}: unsupported tensor type {type_code}")
            dtype = np.dtype(TENSOR_TYPES[type_code])
            shape = tuple(int(s) for s in t.vector(0, np.int32))
            raw = _buffer_bytes(buffers[t.scalar(2, "I")] if t.scalar(2, "I") < len(buffers) else None, file)
            sparsity = _sparsity(t.table(6)) if t.has(6) else None
            values = None
            if len(raw):
                values = np.frombuffer(raw, dtype.newbyteorder("<"))
                if sparsity is None:
                    values = values.reshape(shape)
            tensors.append(TensorInfo(t.string(3), shape, dtype, values, sparsity))
        operators = []
        for o in graph.tables(3):
            name = codes[o.scalar(0, "I")]
            options = o.table(4)
            reader = OPTION_READERS.get(name)
            operators.append(OperatorInfo(name, [int(i) for i in o.vector(1, np.int32)],
                                          [int(i) for i in o.vector(2, np.int32)],
                                          reader(options or _NoOptions) if reader else {}))
        return TFLiteModel(tensors, operators, [int(i) for i in graph.vector(1, np.int32)],
                           [int(i) for i in graph.vector(2, np.int32)], version)
    except (FlatBufferError, KeyError, IndexError) as e:
        raise ModelError(f"malformed TFLite model: {e}") from e


def load_model(path: str | Path) -> TFLiteModel:
    return parse_model(Path(path).read_bytes())
