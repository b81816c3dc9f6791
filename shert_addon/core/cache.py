"""Where derived data (sub-templates, UV rasterisations) is cached on disk."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    """$SHERT_CACHE_DIR, else ~/.cache/shert."""
    return Path(os.environ.get("SHERT_CACHE_DIR", Path.home() / ".cache" / "shert"))


def save_arrays(path: Path, **arrays) -> None:
    """Write an .npz atomically (temporary name, then rename); best effort: a read-only or
    full disk only costs the cache."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except OSError:
        pass


def load_arrays(path: Path) -> dict | None:
    """The arrays of a cached .npz, or None when missing or unreadable (then rebuilt)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception:  # noqa: BLE001 - a corrupt cache entry is rebuilt
        return None
