"""What ``torch.save`` and a pickled torch tensor hold, read without torch: tensors become
numpy arrays.

- :func:`load_torch_zip`: a ``torch.save`` file (a zip: ``<name>/data.pkl``, the storages
  ``<name>/data/<key>``, ``<name>/byteorder``).
- :class:`TensorUnpickler`: a plain pickle stream (e.g. ``np.save`` of a dict of tensors)
  whose tensors carry their storage as ``torch.storage._load_from_bytes(bytes)``: torch's
  legacy stream (magic, protocol, system info, the storage, its key, then int64 count + data).

Only plain containers, numpy arrays and torch's tensor-rebuilding functions and storage types
resolve; any other class or function raises :class:`RefusedObject` (no code runs). Tensors
are rebuilt as C-contiguous native-endian copies of (size, stride) views checked to lie
inside their storage.
"""
from __future__ import annotations

import io
import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001


class RefusedObject(pickle.UnpicklingError):
    """The pickle names a class or function outside the allowed set (``what``: "module.name")."""

    def __init__(self, what: str):
        super().__init__(f"refusing to load {what}")
        self.what = what


class _StorageType:
    """A torch storage class (``torch.FloatStorage``...) as the numpy dtype of its elements."""

    def __init__(self, name: str, dtype: str):
        self.name, self.dtype = name, np.dtype(dtype)


STORAGE_TYPES = {name: _StorageType(name, dt) for name, dt in (
    ("DoubleStorage", "f8"), ("FloatStorage", "f4"), ("HalfStorage", "f2"), ("LongStorage", "i8"),
    ("IntStorage", "i4"), ("ShortStorage", "i2"), ("CharStorage", "i1"), ("ByteStorage", "u1"),
    ("BoolStorage", "?"), ("ComplexFloatStorage", "c8"), ("ComplexDoubleStorage", "c16"))}
_TENSOR = object()  # stands for ``torch.Tensor`` (the plain tensor type in _rebuild_from_type_v2)


def _rebuild_tensor(storage, offset, size, stride, *_ignored) -> np.ndarray:
    """A copy of the (size, stride) view at element ``offset`` of ``storage`` (1-D array)."""
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise pickle.UnpicklingError("a tensor without a storage")
    size, stride, offset = tuple(map(int, size)), tuple(map(int, stride)), int(offset)
    if len(size) != len(stride) or min(size + stride + (offset,), default=0) < 0:
        raise pickle.UnpicklingError(f"a tensor of size {size} and stride {stride}")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= len(storage):
        raise pickle.UnpicklingError(f"a tensor of size {size} reaching past its storage of {len(storage)}")
    view = np.lib.stride_tricks.as_strided(storage[offset:], size, [s * storage.itemsize for s in stride],
                                           writeable=False)
    return np.array(view, order="C")


def _rebuild_parameter(data, *_ignored) -> np.ndarray:
    return data


def _rebuild_from_type(func, new_type, args, state) -> np.ndarray:
    if new_type is not _TENSOR or func is not _rebuild_tensor or state:
        raise RefusedObject("a tensor subclass or a tensor with attributes")
    return func(*args)


def _native(raw: bytes, dtype: np.dtype, little: bool, count: int, what: str) -> np.ndarray:
    """(count,) array of ``dtype`` from ``raw`` in the writer's byte order, as native order."""
    dt = dtype.newbyteorder("<" if little else ">")
    if len(raw) != count * dt.itemsize:
        raise pickle.UnpicklingError(f"{what}: {len(raw)} bytes for {count} elements of {dtype}")
    return np.frombuffer(raw, dt).astype(dtype)


def _storage_id(pid, fields: int) -> tuple[_StorageType, str, int]:
    """(type, key, element count) of a persistent id ("storage", type, key, location, count, ...)."""
    if not (isinstance(pid, tuple) and len(pid) == fields and pid[0] == "storage"
            and isinstance(pid[1], _StorageType)):
        raise pickle.UnpicklingError(f"an unknown persistent id {str(pid)[:60]}")
    return pid[1], str(pid[2]), int(pid[4])


def _load_from_bytes(data: bytes) -> np.ndarray:
    """The one storage (1-D array) of torch's legacy stream ``data`` (a pickled storage)."""
    f = io.BytesIO(data)
    if TensorUnpickler(f).load() != LEGACY_MAGIC or TensorUnpickler(f).load() != LEGACY_PROTOCOL:
        raise pickle.UnpicklingError("not a torch legacy storage")
    little = bool(TensorUnpickler(f).load().get("little_endian", True))
    found: dict[str, tuple[_StorageType, int]] = {}

    def storage(pid):
        kind, key, count = _storage_id(pid, 6)
        if pid[5] is not None:
            raise RefusedObject("a storage view (torch before 1.0)")
        found[key] = (kind, count)
        return key

    key = TensorUnpickler(f, storage).load()
    keys = TensorUnpickler(f).load()
    if not isinstance(key, str) or key not in found or list(keys) != [key]:
        raise RefusedObject("a legacy torch stream holding more than one storage")
    kind, count = found[key]
    stored = int.from_bytes(f.read(8), "little" if little else "big")
    if stored != count:
        raise pickle.UnpicklingError(f"storage {key}: {stored} elements stored, {count} expected")
    return _native(f.read(count * kind.dtype.itemsize), kind.dtype, little, count, f"storage {key}")


# (module, name) -> the object it resolves to; None: numpy's own (imported by pickle)
ALLOWED = {
    ("builtins", "dict"): dict, ("builtins", "list"): list, ("builtins", "set"): set,
    ("builtins", "tuple"): tuple, ("collections", "OrderedDict"): OrderedDict,
    ("_codecs", "encode"): None,  # bytes in a protocol-2 pickle
    ("numpy", "ndarray"): None, ("numpy", "dtype"): None,
    ("numpy.core.multiarray", "_reconstruct"): None, ("numpy._core.multiarray", "_reconstruct"): None,
    ("numpy.core.multiarray", "scalar"): None, ("numpy._core.multiarray", "scalar"): None,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor, ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type, ("torch", "Tensor"): _TENSOR,
    ("torch", "Size"): tuple, ("torch.storage", "_load_from_bytes"): _load_from_bytes,
    **{("torch", name): kind for name, kind in STORAGE_TYPES.items()},
}


class TensorUnpickler(pickle.Unpickler):
    """An unpickler of :data:`ALLOWED` names only; torch tensors come back as numpy arrays.
    ``storages(pid)``: what a persistent id (a zip file's storage) stands for; without it a
    persistent id is refused."""

    def __init__(self, file, storages=None, **kwargs):
        super().__init__(file, **kwargs)
        self._storages = storages

    def find_class(self, module, name):
        module = "builtins" if module == "__builtin__" else module  # protocol 2 (torch.save) names
        if (module, name) not in ALLOWED:
            raise RefusedObject(f"{module}.{name}")
        found = ALLOWED[(module, name)]
        return super().find_class(module, name) if found is None else found

    def persistent_load(self, pid):
        if self._storages is None:
            raise pickle.UnpicklingError("a persistent id outside a torch file")
        return self._storages(pid)


def load_torch_zip(path: str | Path):
    """The object a ``torch.save`` (zip format, torch >= 1.6) file holds, tensors as numpy
    arrays. Raises RefusedObject for a disallowed name, zipfile / pickle / EOF errors for a
    damaged file."""
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        pkl = next((n for n in names if n.endswith("/data.pkl") and n.count("/") == 1), None)
        if pkl is None:
            raise pickle.UnpicklingError("no <name>/data.pkl: not a torch.save file")
        prefix = pkl[: -len("data.pkl")]
        little = (z.read(prefix + "byteorder").decode() if prefix + "byteorder" in names else "little") == "little"
        loaded: dict[str, np.ndarray] = {}

        def storage(pid):
            kind, key, count = _storage_id(pid, 5)
            if key not in loaded:
                loaded[key] = _native(z.read(f"{prefix}data/{key}"), kind.dtype, little, count, f"storage {key}")
            if loaded[key].dtype != kind.dtype:
                raise pickle.UnpicklingError(f"storage {key} read as two types")
            return loaded[key]

        return TensorUnpickler(io.BytesIO(z.read(pkl)), storage).load()
