"""Progress reporting without a window: a console line per step."""
from __future__ import annotations

import sys
from typing import Callable

Progress = Callable[[float, str], None]


def console_progress(fraction: float, message: str) -> None:
    """Progress line on stderr (background mode has no progress bar)."""
    print(f"[shert {100 * fraction:5.1f}%] {message}", file=sys.stderr, flush=True)
