"""Sparse symmetric positive definite solves: the Laplacian systems of the hole, shard and
texture fills.

QDLDL (the ``qdldl`` package: an LDL^T factorisation with AMD ordering) when it is
installed: it factors half of what SuperLU factors; on the demo subject 1.8x faster on the
texture fill's 62k-unknown Laplacian and 1.45x on the completion's 18k-unknown bilaplacian
(``python -m shert_addon.devkit.solver_bench``, docs/benchmarks.md). Otherwise, or if QDLDL
fails on a matrix, SuperLU (the caller's choice of ordering). The solutions agree to 1e-12
relative.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:
    import qdldl as _qdldl
except ImportError:  # optional: SuperLU does the same job, slower
    _qdldl = None


def solver_name() -> str:
    """"qdldl" or "superlu": what :func:`solve_spd` factors with."""
    return "superlu" if _qdldl is None else "qdldl"


def solve_spd(a: sp.spmatrix, rhs: np.ndarray, use_qdldl: bool = True, symmetric_superlu: bool = True) -> np.ndarray:
    """x with ``a @ x = rhs``: ``a`` (K, K) sparse symmetric positive definite, ``rhs`` (K,)
    or (K, C) float64 (one factorisation for all columns). ``use_qdldl`` False: SuperLU.
    ``symmetric_superlu``: SuperLU with a symmetric ordering (MMD on A + A^T) and no pivoting
    (faster for bilaplacians) rather than its default (COLAMD, partial pivoting)."""
    rhs = np.ascontiguousarray(rhs, np.float64)
    if use_qdldl and _qdldl is not None:
        try:
            x = _solve_columns(_qdldl.Solver(sp.triu(a, format="csc").astype(np.float64), upper=True), rhs)
            if np.isfinite(x).all():
                return x
        except (ValueError, RuntimeError):
            pass  # e.g. a zero pivot: SuperLU below
    if not symmetric_superlu:
        return spla.splu(sp.csc_matrix(a)).solve(rhs)
    lu = spla.splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options=dict(SymmetricMode=True))
    return lu.solve(rhs)


def _solve_columns(factor, rhs: np.ndarray) -> np.ndarray:
    """x of a QDLDL factor for ``rhs`` (K,) or (K, C) (column by column)."""
    if rhs.ndim == 1:
        return factor.solve(rhs)
    return np.stack([factor.solve(np.ascontiguousarray(rhs[:, c])) for c in range(rhs.shape[1])], axis=1)


class SamePatternSolver:
    """:func:`solve_spd` for a run of matrices that share one sparsity pattern (e.g. one
    system under changing weights): QDLDL orders and factors symbolically for the first, then
    only refactors numerically (qdldl's ``update``: the same bits as a fresh factorisation,
    several times cheaper). A matrix of another pattern, or one QDLDL fails on, is solved
    as :func:`solve_spd` would (a fresh factorisation; SuperLU where that fails)."""

    def __init__(self):
        self._factor, self._pattern = None, None

    def solve(self, a, rhs: np.ndarray, upper: sp.csc_matrix | None = None) -> np.ndarray:
        """x with ``a @ x = rhs`` (``a`` (K, K) sparse SPD, ``rhs`` (K,) or (K, C)).
        ``upper``: ``a``'s upper triangle (CSC, float64, as ``sp.triu(a, format="csc")``)
        where the caller has it; ``a`` may then be a callable that makes ``a`` (only a
        fallback needs it)."""
        rhs = np.ascontiguousarray(rhs, np.float64)
        full = a if not callable(a) else None
        if _qdldl is not None:
            if upper is None:
                upper = sp.triu(a, format="csc").astype(np.float64)
            try:
                if self._factor is not None and _same_pattern(upper, self._pattern):
                    self._factor.update(upper, upper=True)
                else:
                    self._factor, self._pattern = _qdldl.Solver(upper, upper=True), (upper.indptr, upper.indices)
                x = _solve_columns(self._factor, rhs)
                if np.isfinite(x).all():
                    return x
            except (ValueError, RuntimeError):
                pass
            self._factor = None  # a failed factorisation is not reused
        return solve_spd(a() if full is None else full, rhs, use_qdldl=False)


def _same_pattern(m: sp.csc_matrix, pattern: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether ``m``'s (indptr, indices) are ``pattern``: the same memory (a caller that
    shares one pattern's index arrays, never written), or equal arrays."""
    def same(a, b):
        return a.shape == b.shape and a.dtype == b.dtype and a.ctypes.data == b.ctypes.data and a.strides == b.strides

    if same(m.indptr, pattern[0]) and same(m.indices, pattern[1]):
        return True
    return np.array_equal(m.indptr, pattern[0]) and np.array_equal(m.indices, pattern[1])
