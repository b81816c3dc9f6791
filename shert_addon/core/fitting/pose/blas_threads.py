"""One BLAS thread while a pose model runs: ``with single_blas_thread(): ...``.

The models' matrices are small; OpenBLAS's worker threads spin-waiting for a busy core
made a view about 10x slower on the 2-core test machine under load (500 ms instead of
58), and single-threaded is what mediapipe itself runs (as ``core.fitting`` runs torch).
The OpenBLAS builds numpy's and SciPy's wheels bundle (in ``numpy.libs`` / ``scipy.libs``,
``.libs`` or ``.dylibs``) are set to one thread and restored afterwards; where none is
found (another BLAS, e.g. Accelerate) this does nothing. The setting is the process's:
other threads' BLAS calls meanwhile run single-threaded too.
"""
from __future__ import annotations

import ctypes
import importlib.util
import os
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

# C entry points (not the Fortran ones ending in "_"): plain, numpy's 64-bit-integer build's
# "64_" suffix, SciPy's "scipy_" prefix
SYMBOL_PREFIXES = ("", "scipy_")
SYMBOL_SUFFIXES = ("", "64_")


def _library_files() -> list[Path]:
    """OpenBLAS shared libraries shipped beside or inside the numpy and scipy packages."""
    files = []
    for package in ("numpy", "scipy"):
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        folder = Path(list(spec.submodule_search_locations)[0])
        for libs in (folder.parent / f"{package}.libs", folder / ".libs", folder / ".dylibs"):
            if libs.is_dir():
                files += sorted(p for p in libs.iterdir() if "openblas" in p.name.lower())
    return files


@lru_cache(maxsize=1)
def openblas_controls() -> tuple:
    """((get_num_threads, set_num_threads) ctypes functions) of each OpenBLAS found that
    is loaded (POSIX: asked for with RTLD_NOLOAD, the copy numpy / SciPy use; Windows
    hands back the loaded module for the same path)."""
    mode = os.RTLD_NOLOAD | os.RTLD_NOW if hasattr(os, "RTLD_NOLOAD") else ctypes.DEFAULT_MODE
    controls = []
    for path in _library_files():
        try:
            lib = ctypes.CDLL(str(path), mode=mode)
        except OSError:  # not loaded (nothing calls it), or not loadable on its own
            continue
        for prefix in SYMBOL_PREFIXES:
            for suffix in SYMBOL_SUFFIXES:
                get = getattr(lib, f"{prefix}openblas_get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}openblas_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    get.restype, get.argtypes = ctypes.c_int, []
                    put.restype, put.argtypes = None, [ctypes.c_int]
                    controls.append((get, put))
    return tuple(controls)


@contextmanager
def single_blas_thread():
    """Run the body with every OpenBLAS found at one thread; their counts are restored."""
    controls = openblas_controls()
    previous = [get() for get, _ in controls]
    for _, put in controls:
        put(1)
    try:
        yield
    finally:
        for (_, put), count in zip(controls, previous):
            put(count)
