"""Inputs are never overwritten. A command lists the files it reads and writes in a
:class:`FilePlan`; ``check()`` refuses, before any work and whatever ``--overwrite`` says,
an output that is one of the inputs (the same file by device and inode: symlinks, hard
links and a case-insensitive file system's other spellings included) or another output.
While the command runs its inputs are protected (:func:`protecting`), and every writer
calls :func:`check_destination` just before it puts a file in place, so a file named only
by an exporter (a texture copied beside an OBJ) cannot replace an input either.
Pure Python."""
from __future__ import annotations

import contextlib
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path


class InputOverwriteError(ValueError):
    """An output would replace one of the command's inputs (or another output)."""


def file_key(path: Path | str) -> tuple[int, int] | None:
    """(device, inode) of the file ``path`` leads to (links followed), None if there is none."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def spelled(path: Path | str) -> str:
    """``path`` absolute and normalised (links in its folders resolved; case folded where the
    platform folds it): two outputs with the same spelling are the same file."""
    p = Path(path).expanduser()
    return os.path.normcase(str(p.parent.resolve() / p.name))


@dataclass
class FilePlan:
    """The files one command reads (``inputs``) and writes (``outputs``), each with its role
    as the user names it (e.g. "scan", "--report")."""

    inputs: list[tuple[str, Path]] = field(default_factory=list)
    outputs: list[tuple[str, Path]] = field(default_factory=list)
    protected: set = field(default_factory=set, repr=False)  # keys this plan added to the protected set

    def read(self, role: str, *paths) -> "FilePlan":
        self.inputs += [(role, Path(p)) for p in paths if p]
        return self

    def write(self, role: str, *paths) -> "FilePlan":
        self.outputs += [(role, Path(p)) for p in paths if p]
        return self

    def check(self) -> None:
        """InputOverwriteError when an output is an input, or two outputs are one file."""
        inputs = {}
        for role, path in self.inputs:
            key = file_key(path)
            if key is not None:
                inputs.setdefault(key, (role, path))
        seen: dict = {}
        for role, path in self.outputs:
            key = file_key(path)
            if key in inputs:
                raise InputOverwriteError(overwrite_message(role, path, *inputs[key]))
            for name in (spelled(path), key):
                if name is not None and name in seen:
                    other_role, other = seen[name]
                    raise InputOverwriteError(f"{role} {path} is also the {other_role} ({other}): give each output "
                                              "its own file")
                seen[name] = (role, path)

    def keys(self) -> dict[tuple[int, int], tuple[str, Path]]:
        return {k: (r, p) for r, p in self.inputs if (k := file_key(p)) is not None}


def overwrite_message(role: str, path: Path, input_role: str, input_path: Path) -> str:
    same = " itself" if spelled(path) == spelled(input_path) else f" ({input_path}, the same file)"
    return (f"{role} {path} would replace the {input_role}{same}: an input is never overwritten, with or without "
            "--overwrite; write to another file")


_lock = threading.Lock()
_protected: dict[tuple[int, int], tuple[str, Path]] = {}


@contextlib.contextmanager
def protecting(plan: FilePlan):
    """Protect ``plan``'s inputs from every writer (:func:`check_destination`) until the end."""
    _protect(plan)
    try:
        yield plan
    finally:
        with _lock:
            for k in plan.protected:
                _protected.pop(k, None)
            plan.protected.clear()


def _protect(plan: FilePlan) -> None:
    with _lock:
        for k, v in plan.keys().items():
            if k not in _protected:
                _protected[k] = v
                plan.protected.add(k)


def protect_more(plan: FilePlan, role: str, paths) -> None:
    """Add ``paths`` (found during the work, e.g. the images a .blend links) to a plan being
    protected (:func:`protecting`), and protect them too."""
    plan.read(role, *paths)
    _protect(plan)


def check_destination(path: Path | str, role: str = "output") -> None:
    """InputOverwriteError if putting a file at ``path`` would replace a protected input."""
    key = file_key(path)
    if key is None:
        return
    with _lock:
        hit = _protected.get(key)
    if hit is not None:
        raise InputOverwriteError(overwrite_message(role, Path(path), *hit))
