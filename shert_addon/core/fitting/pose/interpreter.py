"""Runs a float TFLite model with the numpy kernels of ``tflite_ops``.

Loading prunes the operators no requested output depends on (e.g. Pose's segmentation
head), folds the constant ones (DEQUANTIZE of float16 weights, DENSIFY of sparse ones),
merges each zero PAD into the depthwise convs that read it, prepares the conv kernels and
plans the memory: every intermediate tensor gets a buffer, reused once its last reader
has run, so a run allocates (and page-faults) almost nothing. A run uses one BLAS thread
(``blas_threads``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from . import tflite_ops as ops
from .blas_threads import single_blas_thread
from .tflite_model import ModelError, OperatorInfo, TFLiteModel, load_model


class UnsupportedOpError(ModelError):
    """The model uses an operator (or a form of one) this runtime does not implement."""


Env = dict  # tensor index -> np.ndarray
Kernel = Callable[[Env, "np.ndarray | None"], np.ndarray]  # (tensors, output buffer or None) -> output


def _bias(op: OperatorInfo, const) -> np.ndarray | None:
    if len(op.inputs) < 3 or op.inputs[2] < 0:
        return None
    return np.asarray(const(op.inputs[2], "bias"), np.float32)


def _conv(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    filters, x, o = const(op.inputs[1], "filter"), op.inputs[0], op.options
    cin = model.tensors[x].shape[-1]
    if filters.shape[3] != cin:
        raise UnsupportedOpError(f"CONV_2D with groups ({cin} input channels, filters for {filters.shape[3]})")
    conv = ops.Conv2D(model.tensors[x].shape, filters, _bias(op, const), o["stride"], o["dilation"], o["padding"],
                      o["activation"], o.get("pads"), scratch)
    return lambda env, out: conv(env[x], out)


def _depthwise(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    o, x = op.options, op.inputs[0]
    conv = ops.DepthwiseConv(model.tensors[x].shape, const(op.inputs[1], "filter"), _bias(op, const), o["stride"],
                             o["dilation"], o["padding"], max(o["depth_multiplier"], 1), o["activation"],
                             o.get("pads"), scratch)
    return lambda env, out: conv(env[x], out)


def _max_pool(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    o, x = op.options, op.inputs[0]
    return lambda env, out: ops.max_pool2d(env[x], o["filter"], o["stride"], o["padding"], o["activation"], out)


def _add(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    a, b, act = op.inputs[0], op.inputs[1], op.options["activation"]
    return lambda env, out: ops.activate(np.add(env[a], env[b], out=out, dtype=np.float32), act)


def _concatenation(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    inputs, axis, act = list(op.inputs), op.options["axis"], op.options["activation"]
    return lambda env, out: ops.activate(np.concatenate([env[i] for i in inputs], axis=axis, out=out), act)


def _reshape(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    if len(op.inputs) > 1 and op.inputs[1] >= 0:
        shape = tuple(int(s) for s in np.asarray(const(op.inputs[1], "shape")).ravel())
    elif op.options.get("new_shape"):
        shape = tuple(op.options["new_shape"])
    else:
        shape = model.tensors[op.outputs[0]].shape
    x = op.inputs[0]

    def reshape(env, out):
        view = env[x].reshape(shape)
        if out is None:
            return view.copy()
        np.copyto(out, view)  # a copy: buffers are reused, a view would outlive its source
        return out
    return reshape


def _resize_bilinear(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    size = tuple(int(s) for s in np.asarray(const(op.inputs[1], "size")).ravel())
    o, x = op.options, op.inputs[0]
    resize = ops.ResizeBilinear(model.tensors[x].shape, size, o["align_corners"], o["half_pixel_centers"], scratch)
    return lambda env, out: resize(env[x], out)


def _depth_to_space(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    block, x = op.options["block_size"], op.inputs[0]
    return lambda env, out: ops.depth_to_space(env[x], block, out)


def _pad(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    paddings, x = const(op.inputs[1], "paddings"), op.inputs[0]
    return lambda env, out: ops.pad(env[x], paddings, out)


def _logistic(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    x = op.inputs[0]
    return lambda env, out: ops.logistic(env[x], out)


def _dequantize(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    source = model.tensors[op.inputs[0]]
    if source.dtype != np.float16:
        raise UnsupportedOpError(f"DEQUANTIZE of {source.dtype} tensor {source.name!r} (only float16 -> float32)")
    x = op.inputs[0]
    return lambda env, out: env[x].astype(np.float32)


def _densify(op: OperatorInfo, const, model: TFLiteModel, scratch: ops.Scratch) -> Kernel:
    t = model.tensors[op.inputs[0]]
    if t.sparsity is None or t.data is None:
        raise ModelError(f"DENSIFY input {t.name!r} is not a constant sparse tensor")
    s = t.sparsity
    dense = ops.densify(t.data, t.shape, s.traversal_order, s.block_map, s.dims)
    return lambda env, out: dense


KERNELS: dict[str, Callable[..., Kernel]] = {
    "ADD": _add, "CONCATENATION": _concatenation, "CONV_2D": _conv, "DEPTHWISE_CONV_2D": _depthwise,
    "DEPTH_TO_SPACE": _depth_to_space, "DEQUANTIZE": _dequantize, "DENSIFY": _densify, "LOGISTIC": _logistic,
    "MAX_POOL_2D": _max_pool, "PAD": _pad, "RESHAPE": _reshape, "RESIZE_BILINEAR": _resize_bilinear,
}


class Interpreter:
    """A TFLite float model ready to run: ``Interpreter(path_or_model, outputs=[names])``
    (default: all the model's outputs); ``run(x)`` -> {output name: float32 array}."""

    def __init__(self, model: TFLiteModel | str | Path, outputs: list[str] | None = None):
        self.model = model if isinstance(model, TFLiteModel) else load_model(model)
        m = self.model
        if len(m.inputs) != 1:
            raise ModelError(f"expected one input tensor, the model has {len(m.inputs)}")
        self.input_index = m.inputs[0]
        self.input_shape = m.tensors[self.input_index].shape
        self.output_indices = list(m.outputs) if outputs is None else [m.tensor_index(n) for n in outputs]
        needed = self._needed_operators()
        missing = sorted({m.operators[k].op for k in needed if m.operators[k].op not in KERNELS})
        if missing:
            raise UnsupportedOpError(f"the model uses TFLite ops this runtime does not support: {', '.join(missing)} "
                                     f"(supported: {', '.join(sorted(KERNELS))})")
        self._constants: Env = {i: t.data for i, t in enumerate(m.tensors)
                                if t.data is not None and t.sparsity is None}
        self.scratch = ops.Scratch()
        self._steps: list[tuple[Kernel, int, tuple[int, ...]]] = []
        for op in self._fuse_pads(needed):
            self._add_step(op)
        self._plan_buffers()

    def _needed_operators(self) -> list[int]:
        """Indices of the operators the requested outputs depend on, in file order."""
        producer = {out: k for k, op in enumerate(self.model.operators) for out in op.outputs}
        wanted, stack = set(), list(self.output_indices)
        while stack:
            k = producer.get(stack.pop())
            if k is not None and k not in wanted:
                wanted.add(k)
                stack.extend(i for i in self.model.operators[k].inputs if i >= 0)
        return sorted(wanted)

    def _fuse_pads(self, needed: list[int]) -> list[OperatorInfo]:
        """The needed operators, with each zero PAD of rows / columns that only VALID
        depthwise convs read folded into them (they pad their stride phases anyway)."""
        m = self.model
        readers: dict[int, list[int]] = {}
        for k in needed:
            for i in m.operators[k].inputs:
                readers.setdefault(i, []).append(k)
        out, dropped = {k: m.operators[k] for k in needed}, set()
        for k in needed:
            op = m.operators[k]
            if op.op != "PAD" or op.outputs[0] in self.output_indices or op.inputs[1] not in self._constants:
                continue
            amounts = np.asarray(self._constants[op.inputs[1]]).reshape(-1, 2)
            users = readers.get(op.outputs[0], [])
            if (len(amounts) != 4 or amounts[0].any() or amounts[3].any() or not users
                    or any(m.operators[u].op != "DEPTHWISE_CONV_2D" or m.operators[u].options["padding"] != "VALID"
                           or m.operators[u].inputs[0] != op.outputs[0] for u in users)):
                continue
            pads = (int(amounts[1, 0]), int(amounts[1, 1]), int(amounts[2, 0]), int(amounts[2, 1]))
            for u in users:
                user = out[u]
                out[u] = OperatorInfo(user.op, [op.inputs[0]] + user.inputs[1:], user.outputs,
                                      {**user.options, "pads": pads})
            dropped.add(k)
        return [out[k] for k in needed if k not in dropped]

    def _const(self, index: int, what: str) -> np.ndarray:
        if index not in self._constants:
            raise UnsupportedOpError(f"non-constant {what} tensor {self.model.tensors[index].name!r}")
        return self._constants[index]

    def _is_constant(self, index: int) -> bool:
        t = self.model.tensors[index]
        return index in self._constants or (t.sparsity is not None and t.data is not None)

    def _add_step(self, op: OperatorInfo) -> None:
        if len(op.outputs) != 1:
            raise UnsupportedOpError(f"{op.op} with {len(op.outputs)} outputs")
        kernel = KERNELS[op.op](op, self._const, self.model, self.scratch)
        inputs = tuple(i for i in op.inputs if i >= 0)
        if all(self._is_constant(i) for i in inputs):  # constant folding (weights)
            self._constants[op.outputs[0]] = kernel(self._constants, None)
            return
        t = self.model.tensors[op.outputs[0]]
        if t.dtype != np.float32:
            raise UnsupportedOpError(f"{op.op} computing a {t.dtype} tensor ({t.name!r}): float32 only")
        self._steps.append((kernel, op.outputs[0], inputs))

    def _plan_buffers(self) -> None:
        """One float32 buffer per step output (its static shape), taken from those whose
        tensor no later step reads; the outputs' buffers are never reused."""
        last = {}
        for s, (_, _, inputs) in enumerate(self._steps):
            for i in inputs:
                if i not in self._constants:
                    last[i] = s
        keep = set(self.output_indices) | {self.input_index}
        free: dict[tuple, list[np.ndarray]] = {}
        self._buffers = []
        for s, (_, out, inputs) in enumerate(self._steps):
            shape = self.model.tensors[out].shape
            pool = free.get(shape)
            self._buffers.append(pool.pop() if pool else np.empty(shape, np.float32))
            for i in set(inputs):
                if last.get(i) == s and i not in keep:
                    producer = next(k for k, step in enumerate(self._steps) if step[1] == i)
                    free.setdefault(self._buffers[producer].shape, []).append(self._buffers[producer])

    @property
    def n_steps(self) -> int:
        return len(self._steps)

    @property
    def nbytes(self) -> int:
        """Memory held for running: distinct step buffers and the kernels' work arrays."""
        return sum({id(b): b.nbytes for b in self._buffers}.values()) + self.scratch.nbytes

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Outputs {name: array (a copy)} for the input x (the model's input shape), float32."""
        x = np.asarray(x, np.float32)
        if x.shape != self.input_shape:
            raise ValueError(f"input shape {x.shape}, the model expects {self.input_shape}")
        env = dict(self._constants)
        env[self.input_index] = x
        with single_blas_thread():
            for (kernel, out, _), buffer in zip(self._steps, self._buffers):
                env[out] = kernel(env, buffer)
        return {self.model.tensors[i].name: env[i].copy() for i in self.output_indices}
