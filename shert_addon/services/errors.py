"""Error types of the services layer (our errors are ValueErrors with one-line messages)."""
from __future__ import annotations


class UsageError(ValueError):
    """Bad input from the user (a file, an option): one line, no traceback."""
