"""Float32 numpy kernels of the TFLite ops MediaPipe Pose's models use, with TFLite's
semantics: NHWC tensors, SAME / VALID padding, fused activations, RESIZE_BILINEAR's
align_corners / half_pixel_centers, DENSIFY's sparse format. Array code only: conv is
im2col + matmul (one sgemm with the bias), depthwise conv is einsum over strided tap
views, bilinear resizing is a matmul per axis.

Kernels write into ``out`` when given one (the interpreter's reused buffers), else
allocate. ``Conv2D`` and ``DepthwiseConv`` are prepared for one input shape and keep their
work arrays in a ``Scratch`` shared by the kernels of one model.
"""
from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import as_strided
from scipy.linalg.blas import sgemm
from scipy.special import expit


class Scratch:
    """Work arrays reused from run to run, by (key, shape): ``zeros`` keeps its contents
    (kernels writing the same interior of it each time keep a zero border for free);
    ``empty`` is overwritten by whichever kernel uses that key and shape next."""

    def __init__(self):
        self._arrays: dict = {}

    def zeros(self, key, shape) -> np.ndarray:
        k = ("zeros", key, tuple(shape))
        if k not in self._arrays:
            self._arrays[k] = np.zeros(shape, np.float32)
        return self._arrays[k]

    def empty(self, key, shape) -> np.ndarray:
        k = ("empty", key, tuple(shape))
        if k not in self._arrays:
            self._arrays[k] = np.empty(shape, np.float32)
        return self._arrays[k]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays.values())


def activate(x: np.ndarray, activation: str) -> np.ndarray:
    """A fused activation ("NONE", "RELU", "RELU_N1_TO_1", "RELU6", "TANH"), in place."""
    if activation == "RELU":
        np.maximum(x, 0.0, out=x)
    elif activation == "RELU6":
        np.clip(x, 0.0, 6.0, out=x)
    elif activation == "RELU_N1_TO_1":
        np.clip(x, -1.0, 1.0, out=x)
    elif activation == "TANH":
        np.tanh(x, out=x)
    elif activation != "NONE":
        raise NotImplementedError(f"fused activation {activation} is not supported")
    return x


def _buffer(out: np.ndarray | None, shape) -> np.ndarray:
    if out is None:
        return np.empty(shape, np.float32)
    if out.shape != tuple(shape):
        raise ValueError(f"output buffer {out.shape} for a {tuple(shape)} result")
    return out


def padding_amounts(size: int, kernel: int, stride: int, dilation: int, padding: str) -> tuple[int, int, int]:
    """(output size, pad before, pad after) along one axis, as TFLite computes them."""
    effective = (kernel - 1) * dilation + 1
    if padding == "VALID":
        return (size - effective) // stride + 1, 0, 0
    out = -(-size // stride)
    total = max((out - 1) * stride + effective - size, 0)
    return out, total // 2, total - total // 2


def _geometry(hw, kernel, stride, dilation, padding, pads=None):
    """Output (OH, OW) and padding (top, bottom, left, right) of a windowed op on an
    (H, W) input: from "SAME" / "VALID", or explicit ``pads``."""
    if pads is None:
        oh, top, bottom = padding_amounts(hw[0], kernel[0], stride[0], dilation[0], padding)
        ow, left, right = padding_amounts(hw[1], kernel[1], stride[1], dilation[1], padding)
        return (oh, ow), (top, bottom, left, right)
    top, bottom, left, right = pads
    oh = (hw[0] + top + bottom - (kernel[0] - 1) * dilation[0] - 1) // stride[0] + 1
    ow = (hw[1] + left + right - (kernel[1] - 1) * dilation[1] - 1) // stride[1] + 1
    return (oh, ow), tuple(pads)


def conv_weight_matrix(filters: np.ndarray) -> np.ndarray:
    """TFLite conv filters (Cout, KH, KW, Cin) as the (KH * KW * Cin, Cout) float32 matrix
    that multiplies im2col rows."""
    cout = filters.shape[0]
    return np.ascontiguousarray(np.asarray(filters).reshape(cout, -1).T, dtype=np.float32)


class Conv2D:
    """CONV_2D prepared for one input shape (N, H, W, Cin): filters (Cout, KH, KW, Cin),
    bias (Cout,), padding "SAME" / "VALID" or explicit ``pads`` (top, bottom, left, right).
    1x1 convs are one matmul; others copy the windows into an im2col matrix first."""

    def __init__(self, input_shape, filters: np.ndarray, bias: np.ndarray | None, stride=(1, 1), dilation=(1, 1),
                 padding: str = "VALID", activation: str = "NONE", pads=None, scratch: Scratch | None = None):
        n, h, w, cin = input_shape
        cout, kh, kw, fin = filters.shape
        if fin != cin:
            raise ValueError(f"conv: filters for {fin} input channels, the input has {cin}")
        (oh, ow), self.pads = _geometry((h, w), (kh, kw), stride, dilation, padding, pads)
        self.input_shape, self.output_shape = tuple(input_shape), (n, oh, ow, cout)
        self.kernel, self.stride, self.dilation, self.activation = (kh, kw), tuple(stride), tuple(dilation), activation
        self.weights = conv_weight_matrix(filters)
        self.bias = None
        if bias is not None:  # tiled over enough output pixels that filling the output is a long-row copy
            rows = max(1, min(n * oh * ow, 1024 // cout))
            while (n * oh * ow) % rows:
                rows -= 1
            self.bias = np.tile(np.asarray(bias, np.float32), rows)
        self.pointwise = (kh, kw) == (1, 1) and self.stride == (1, 1) and not any(self.pads)
        self.scratch = scratch or Scratch()

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        n, oh, ow, cout = self.output_shape
        out = _buffer(out, self.output_shape)
        if self.pointwise:
            cols = x.reshape(-1, x.shape[3])
        else:
            top, bottom, left, right = self.pads
            xp = x
            if any(self.pads):
                xp = self.scratch.zeros(("pad", self.pads), (n, x.shape[1] + top + bottom, x.shape[2] + left + right,
                                                             x.shape[3]))
                xp[:, top:top + x.shape[1], left:left + x.shape[2]] = x
            sn, sh, sw, sc = xp.strides
            windows = as_strided(xp, (n, oh, ow, *self.kernel, x.shape[3]),
                                 (sn, sh * self.stride[0], sw * self.stride[1], sh * self.dilation[0],
                                  sw * self.dilation[1], sc), writeable=False)
            cols = self.scratch.empty("im2col", (n * oh * ow, self.weights.shape[0]))
            np.copyto(cols.reshape(windows.shape), windows)
        flat = out.reshape(-1, cout)
        if self.bias is None:
            np.matmul(cols, self.weights, out=flat)
        else:  # flat = bias + cols @ weights in one BLAS pass (row-major arrays as transposed column-major)
            flat.reshape(-1, len(self.bias))[...] = self.bias
            if not np.shares_memory(sgemm(1.0, self.weights.T, cols.T, beta=1.0, c=flat.T, overwrite_c=1), flat):
                raise RuntimeError("sgemm did not write into the output buffer")
        activate(flat, self.activation)
        return out


def conv2d(x: np.ndarray, filters: np.ndarray, bias: np.ndarray | None, stride=(1, 1), dilation=(1, 1),
           padding: str = "VALID", activation: str = "NONE") -> np.ndarray:
    """CONV_2D of x (N, H, W, Cin) with filters (Cout, KH, KW, Cin) and bias (Cout,):
    (N, OH, OW, Cout) float32."""
    return Conv2D(x.shape, filters, bias, stride, dilation, padding, activation)(x)


def _progression(values: list[int]) -> tuple[int, int, int]:
    """(start, step, count) of distinct ``values`` that form an arithmetic progression."""
    values = sorted(set(values))
    step = values[1] - values[0] if len(values) > 1 else 1
    if values != list(range(values[0], values[0] + step * len(values), step)):
        raise ValueError(f"depthwise conv: taps {values} are not evenly spaced")
    return values[0], step, len(values)


class DepthwiseConv:
    """DEPTHWISE_CONV_2D prepared for one input shape (N, H, W, C): filters
    (1, KH, KW, C * M) (output channel c * M + m reads input channel c), bias (C * M,),
    padding "SAME" / "VALID" or explicit ``pads`` (top, bottom, left, right).

    Tap sums are ``einsum`` calls over strided views of the zero-padded input, written
    straight into the output. Wide layers (``WIDE`` channels and more) sum all taps at once
    with channels as the inner loop. Narrow ones split the padded input into its stride
    phases (one for stride 1), whose taps form regular grids of shifts, and sum whole
    output rows (width x channels: long inner loops) per phase."""

    WIDE = 192

    def __init__(self, input_shape, filters: np.ndarray, bias: np.ndarray | None, stride=(1, 1), dilation=(1, 1),
                 padding: str = "VALID", depth_multiplier: int = 1, activation: str = "NONE", pads=None,
                 scratch: Scratch | None = None):
        n, h, w, cin = input_shape
        _, kh, kw, c = filters.shape
        if cin * depth_multiplier != c:
            raise ValueError(f"depthwise conv: {cin} input channels x {depth_multiplier} for {c} filters")
        (oh, ow), (top, _, left, _) = _geometry((h, w), (kh, kw), stride, dilation, padding, pads)
        self.input_shape, self.output_shape = tuple(input_shape), (n, oh, ow, c)
        self.multiplier, self.activation = depth_multiplier, activation
        self.stride, self.dilation, self.origin = tuple(stride), tuple(dilation), (top, left)
        self.wide = c >= self.WIDE
        self.scratch = scratch or Scratch()
        self._tap_views = None  # made at the first call (``_views``)
        filters = np.asarray(filters, np.float32)[0]
        bias = np.zeros(c, np.float32) if bias is None else np.asarray(bias, np.float32)
        if self.wide:
            # the padded input as far as the taps reach
            self.padded_hw = ((oh - 1) * stride[0] + (kh - 1) * dilation[0] + 1,
                              (ow - 1) * stride[1] + (kw - 1) * dilation[1] + 1)
            self.weights, self.bias = np.ascontiguousarray(filters), bias
            return
        # tap (i, j) reads phase (i * dh % sh, j * dw % sw) at shift (i * dh // sh, j * dw // sw)
        rows = {a: [(i, (i * dilation[0]) // stride[0]) for i in range(kh) if (i * dilation[0]) % stride[0] == a]
                for a in range(stride[0])}
        cols = {b: [(j, (j * dilation[1]) // stride[1]) for j in range(kw) if (j * dilation[1]) % stride[1] == b]
                for b in range(stride[1])}
        self.phase_keys = [(a, b) for a in sorted(rows) if rows[a] for b in sorted(cols) if cols[b]]
        max_r = max(r for taps in rows.values() for _, r in taps)
        max_q = max(q for taps in cols.values() for _, q in taps)
        self.phase_hw = (oh + max_r + 1, ow + max_q)
        pw = self.phase_hw[1]
        self.row = pw * c
        self.groups = []  # per phase: (element offset, (row step, count), (column step, count), weights)
        for a, b in self.phase_keys:
            (r0, dr, nr), (q0, dq, nq) = _progression([r for _, r in rows[a]]), _progression([q for _, q in cols[b]])
            weights = filters[np.ix_([i for i, _ in rows[a]], [j for j, _ in cols[b]])]  # (nr, nq, C)
            self.groups.append(((r0 * pw + q0) * c, (dr, nr), (dq, nq), np.tile(weights, (1, 1, ow))))
        self.bias = np.tile(bias, ow)

    def _padded(self) -> np.ndarray:
        """(N, PH, PW, C) scratch for x zero-padded as far as the taps reach (wide layers)."""
        n, c = self.input_shape[0], self.output_shape[3]
        return self.scratch.zeros(("padded", self.input_shape, self.origin), (n, *self.padded_hw, c))

    def _phases(self) -> np.ndarray:
        """(P, N, PH, PW, C) scratch for the zero-padded stride phases of x (narrow layers)."""
        n, c = self.input_shape[0], self.output_shape[3]
        key = ("phases", self.input_shape, self.stride, self.origin, tuple(self.phase_keys))
        return self.scratch.zeros(key, (len(self.phase_keys), n, *self.phase_hw, c))

    def _fill(self, x: np.ndarray) -> None:
        """Copy x into the interior of its padded scratch (the border stays zero)."""
        (sh, sw), (top, left) = self.stride, self.origin
        if self.wide:
            ph, pw = self.padded_hw
            src = x[:, :ph - top, :pw - left]
            self._padded()[:, top:top + src.shape[1], left:left + src.shape[2]] = src
            return
        ph, pw = self.phase_hw
        phases = self._phases()
        for k, (a, b) in enumerate(self.phase_keys):
            # phase row u holds padded row u * sh + a, i.e. input row u * sh + a - top
            u0, v0 = max(0, -(-(top - a) // sh)), max(0, -(-(left - b) // sw))
            src = x[:, u0 * sh + a - top::sh, v0 * sw + b - left::sw][:, :ph - u0, :pw - v0]
            phases[k, :, u0:u0 + src.shape[1], v0:v0 + src.shape[2]] = src

    def _views(self) -> list:
        """The strided tap views the einsums read, made once: their scratch is reused."""
        if self._tap_views is None:
            n, oh, ow, c = self.output_shape
            if self.wide:
                xp = self._padded()
                sn, sh, sw, sc = xp.strides
                self._tap_views = [as_strided(xp, (n, oh, ow, *self.weights.shape[:2], c),
                                              (sn, sh * self.stride[0], sw * self.stride[1], sh * self.dilation[0],
                                               sw * self.dilation[1], sc), writeable=False)]
            else:
                phases, row, f = self._phases().reshape(len(self.phase_keys), n, -1), self.row, 4
                # per image and phase: its rows, each read over its first OW * C values
                self._tap_views = [[as_strided(phases[g, image, offset:], (oh, nr, nq, ow * c),
                                               (row * f, dr * row * f, dq * c * f, f), writeable=False)
                                    for g, (offset, (dr, nr), (dq, nq), _) in enumerate(self.groups)]
                                   for image in range(n)]
        return self._tap_views

    def _wide(self, out: np.ndarray) -> None:
        np.einsum("nhwijc,ijc->nhwc", self._views()[0], self.weights, out=out)
        out += self.bias
        activate(out, self.activation)

    def _narrow(self, out: np.ndarray) -> None:
        n, oh, ow, c = self.output_shape
        for image, views in enumerate(self._views()):
            acc = out[image].reshape(oh, ow * c)
            for g, (view, group) in enumerate(zip(views, self.groups)):
                target = acc if g == 0 else self.scratch.empty("phase sum", (oh, ow * c))
                np.einsum("rijl,ijl->rl", view, group[3], out=target)
                if g:
                    acc += target
            acc += self.bias
            activate(acc, self.activation)

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if x.shape != self.input_shape:
            raise ValueError(f"depthwise conv prepared for {self.input_shape}, got {x.shape}")
        if x.dtype != np.float32:
            x = x.astype(np.float32)
        if self.multiplier > 1:
            x = np.repeat(x, self.multiplier, axis=3)
        out = _buffer(out, self.output_shape)
        self._fill(x)
        (self._wide if self.wide else self._narrow)(out)
        return out


def depthwise_conv2d(x: np.ndarray, filters: np.ndarray, bias: np.ndarray | None, stride=(1, 1), dilation=(1, 1),
                     padding: str = "VALID", depth_multiplier: int = 1, activation: str = "NONE") -> np.ndarray:
    """DEPTHWISE_CONV_2D of x (N, H, W, C) with filters (1, KH, KW, C * M) and bias
    (C * M,): (N, OH, OW, C * M) float32."""
    return DepthwiseConv(x.shape, filters, bias, stride, dilation, padding, depth_multiplier, activation)(x)


def max_pool2d(x: np.ndarray, filter_hw: tuple[int, int], stride=(1, 1), padding: str = "VALID",
               activation: str = "NONE", out: np.ndarray | None = None) -> np.ndarray:
    """MAX_POOL_2D of x (N, H, W, C): (N, OH, OW, C); SAME padding never wins a maximum."""
    (oh, ow), (top, bottom, left, right) = _geometry(x.shape[1:3], filter_hw, stride, (1, 1), padding)
    xp = x
    if top or bottom or left or right:
        xp = np.full((x.shape[0], x.shape[1] + top + bottom, x.shape[2] + left + right, x.shape[3]), -np.inf,
                     np.float32)
        xp[:, top:top + x.shape[1], left:left + x.shape[2]] = x
    out = _buffer(out, (x.shape[0], oh, ow, x.shape[3]))
    for i in range(filter_hw[0]):
        for j in range(filter_hw[1]):
            tap = xp[:, i:i + (oh - 1) * stride[0] + 1:stride[0], j:j + (ow - 1) * stride[1] + 1:stride[1]]
            if i == 0 and j == 0:
                np.copyto(out, tap)
            else:
                np.maximum(out, tap, out=out)
    return activate(out, activation)


def interpolation_matrix(n_in: int, size: int, align_corners: bool, half_pixel_centers: bool) -> np.ndarray:
    """(size, n_in) float32 weights of TFLite's linear resampling along one axis: sample
    position (o + 0.5) * scale - 0.5 (half pixel centres) or o * scale, its floor and ceil
    clamped to the input, weights 1 - f, f with f measured from the clamped floor."""
    scale = np.float32((n_in - 1) / (size - 1) if align_corners and size > 1 else n_in / size)
    pos = np.arange(size, dtype=np.float32)
    pos = (pos + np.float32(0.5)) * scale - np.float32(0.5) if half_pixel_centers else pos * scale
    lo = np.maximum(np.floor(pos), 0)
    frac = pos - lo
    hi = np.minimum(np.ceil(pos), n_in - 1).astype(np.int64)
    weights = np.zeros((size, n_in), np.float32)
    np.add.at(weights, (np.arange(size), lo.astype(np.int64)), 1 - frac)
    np.add.at(weights, (np.arange(size), hi), frac)
    return weights


class ResizeBilinear:
    """RESIZE_BILINEAR prepared for one input shape (N, H, W, C) and ``size`` (OH, OW): one
    matmul per axis with its ``interpolation_matrix`` (two non-zero weights a row)."""

    def __init__(self, input_shape, size: tuple[int, int], align_corners: bool = False,
                 half_pixel_centers: bool = False, scratch: Scratch | None = None):
        if align_corners and half_pixel_centers:
            raise ValueError("RESIZE_BILINEAR: align_corners and half_pixel_centers cannot both be set")
        n, h, w, c = input_shape
        self.input_shape, self.output_shape = tuple(input_shape), (n, size[0], size[1], c)
        self.rows = interpolation_matrix(h, size[0], align_corners, half_pixel_centers)
        self.cols = interpolation_matrix(w, size[1], align_corners, half_pixel_centers)
        self.scratch = scratch or Scratch()

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        n, oh, ow, c = self.output_shape
        h, w = self.input_shape[1:3]
        out = _buffer(out, self.output_shape)
        tmp = self.scratch.empty("resize rows", (oh, w * c))
        for image in range(n):
            np.matmul(self.rows, x[image].reshape(h, w * c), out=tmp)
            np.matmul(self.cols, tmp.reshape(oh, w, c), out=out[image])
        return out


def resize_bilinear(x: np.ndarray, size: tuple[int, int], align_corners: bool = False,
                    half_pixel_centers: bool = False) -> np.ndarray:
    """RESIZE_BILINEAR of x (N, H, W, C) to (N, size[0], size[1], C)."""
    return ResizeBilinear(x.shape, size, align_corners, half_pixel_centers)(np.asarray(x, np.float32))


def depth_to_space(x: np.ndarray, block: int, out: np.ndarray | None = None) -> np.ndarray:
    """DEPTH_TO_SPACE (NHWC): (N, H, W, b * b * C) -> (N, H * b, W * b, C), channel
    (i * b + j) * C + c going to row offset i, column offset j."""
    n, h, w, c = x.shape
    out_c = c // (block * block)
    out = _buffer(out, (n, h * block, w * block, out_c))
    np.copyto(out.reshape(n, h, block, w, block, out_c),
              x.reshape(n, h, w, block, block, out_c).transpose(0, 1, 3, 2, 4, 5))
    return out


def pad(x: np.ndarray, paddings: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """PAD with zeros: paddings (rank, 2) (before, after) per axis."""
    paddings = np.asarray(paddings, np.int64).reshape(x.ndim, 2)
    out = _buffer(out, [s + int(a) + int(b) for s, (a, b) in zip(x.shape, paddings)])
    out.fill(0.0)
    out[tuple(slice(int(a), int(a) + s) for s, (a, _) in zip(x.shape, paddings))] = x
    return out


def logistic(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    return expit(x, out=_buffer(out, x.shape))


def densify(values: np.ndarray, shape: tuple[int, ...], traversal_order: np.ndarray, block_map: np.ndarray,
            dims: list[tuple]) -> np.ndarray:
    """The dense tensor ``shape`` of a TFLite sparse tensor: ``values`` packed in traversal
    order; ``dims`` per traversed dimension ("DENSE", size) or ("SPARSE_CSR", segments,
    indices); traversed dimension k is original dimension ``traversal_order[k]``, or for
    k >= rank the block dimension of original dimension ``block_map[k - rank]``."""
    rank = len(shape)
    if len(traversal_order) != len(dims) or len(traversal_order) != rank + len(block_map):
        raise ValueError("densify: traversal_order, block_map and dim_metadata do not agree")
    pos = np.zeros(1, np.int64)  # each node's index among its level's elements
    coords = []  # per traversed level: each node's coordinate along it
    sizes = []
    for dim in dims:
        if dim[0] == "DENSE":
            size = int(dim[1])
            coords = [np.repeat(c, size) for c in coords] + [np.tile(np.arange(size), len(pos))]
            pos = (pos[:, None] * size + np.arange(size)).ravel()
        else:
            segments, indices = dim[1], dim[2]
            counts = segments[pos + 1] - segments[pos]
            parent = np.repeat(np.arange(len(pos)), counts)
            first = np.repeat(segments[pos], counts)
            offset = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
            pos = first + offset
            coords = [c[parent] for c in coords] + [indices[pos]]
            size = None
        sizes.append(size)
    full = {}
    for level, d in enumerate(traversal_order):
        if d < rank:
            full[int(d)] = coords[level]
    for level, d in enumerate(traversal_order):
        if d >= rank:
            if sizes[level] is None:
                raise ValueError("densify: a sparse block dimension is not supported")
            original = int(block_map[d - rank])
            full[original] = full[original] * sizes[level] + coords[level]
    dense = np.zeros(shape, values.dtype)
    dense[tuple(full[d] for d in range(rank))] = values[pos]
    return dense
