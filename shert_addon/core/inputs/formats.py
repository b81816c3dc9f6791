"""The versioned file formats SHERT writes and reads back: each file names its format and
version, and a loader checks both before anything else, saying in one line what to do with a
file of another format, without a name where one is required, or newer than this code reads.

JSON files carry ``"format"`` and ``"version"`` keys; ``.npz`` files ``format`` (a string)
and ``format_version`` (an integer). Files written before a format had a name (no format
key, no version) are read as version 1 unless the format requires its name. numpy only.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


class FormatError(ValueError):
    """A file is of another format, unnamed where a name is required, or of a version this
    code does not read (the message says what to do)."""


def check_version_number(version, current: int, where: str, error: type[Exception] = FormatError) -> int:
    """``version`` as an int when it is an integer from 1 to ``current``; ``error`` otherwise."""
    if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or version < 1:
        raise error(f"{where}: version must be an integer >= 1, got {version!r}")
    if version > current:
        raise error(f"{where}: version {version} is newer than this SHERT reads (version {current}): update SHERT")
    return int(version)


@dataclass(frozen=True)
class FileFormat:
    """name: what files of this format say they are; version: the newest version this code
    reads (and the one it writes); what: the format in words; remedy: what to do with a file
    that is not of it; required: whether a file without a name is refused."""

    name: str
    version: int
    what: str
    remedy: str
    required: bool = False

    def header(self) -> dict:
        """The JSON keys that name the format: {"format": name, "version": version}."""
        return {"format": self.name, "version": self.version}

    def npz_header(self) -> dict:
        """The ``.npz`` arrays that name the format (``np.savez(..., **npz_header(), ...)``)."""
        return {"format": np.asarray(self.name), "format_version": np.asarray(self.version, np.int32)}

    def check(self, name, version, where: str, error: type[Exception] = FormatError) -> int:
        """The version of a file that says it is format ``name`` (None: unnamed), ``version``
        (None: not given), read at ``where`` (words for the message); ``error`` (a ValueError
        type) otherwise."""
        if name is None and version is None and not self.required:
            return 1
        if name is None:
            raise error(f"{where}: not a {self.what} file (no format name; expected {self.name!r}): {self.remedy}")
        if name != self.name:
            raise error(f"{where}: a {name!r} file, not a {self.what} file ({self.name!r}): {self.remedy}")
        if version is None:
            raise error(f"{where}: {self.name!r} without a version: {self.remedy}")
        return check_version_number(version, self.version, where, error)

    def check_json(self, data: Mapping, where: str, error: type[Exception] = FormatError) -> int:
        """``check`` of a JSON object's "format" and "version" keys (a "version" alone: an
        unnamed file of that version, as written before formats had names)."""
        name, version = data.get("format"), data.get("version")
        if name is None and version is not None and not self.required:
            name = self.name
        if name is not None and not isinstance(name, str):
            raise error(f"{where}: format must be a string such as {self.name!r}, got {name!r}")
        return self.check(name, version, where, error)

    def check_npz(self, arrays: Mapping, where: str, error: type[Exception] = FormatError) -> int:
        """``check`` of an ``.npz``'s ``format`` / ``format_version`` arrays."""
        name, version = arrays.get("format"), arrays.get("format_version")
        if name is not None:
            name = np.asarray(name)
            if name.shape != () or name.dtype.kind != "U":
                raise error(f"{where}: 'format' must be one string such as {self.name!r}")
            name = str(name)
        if version is not None:
            version = np.asarray(version)
            version = version.item() if version.shape == () and version.dtype.kind in "iu" else repr(version)
        return self.check(name, version, where, error)


PARAMS = FileFormat("shert-body-params", 1, "SHERT body parameters",
                    "give a file written by `python -m shert_addon fit` or Save Body Parameters, "
                    "or SMPL-X keys (README: Load Body Parameters)")
LANDMARKS = FileFormat("shert-landmarks", 1, "SHERT landmarks",
                       "give {bone name: [x, y, z]} or an OUT_landmarks.json written by `python -m shert_addon fit`")
CAMERAS = FileFormat("shert-cameras", 1, "SHERT cameras",
                     "give {\"cameras\": [...]} as the README's Textures section describes")
SDF_GRID = FileFormat("shert-sdf-grid", 1, "SHERT SDF grid",
                      "give 'values' with 'bounds' or 'origin' and 'voxel_size' as the README describes "
                      "(`register --sdf`), or let `register --sdf-mesh MESH` make the grid")
ANNY_BODY = FileFormat("shert-anny-body", 1, "embedded anny body",
                       "rebuild it with `python tools/export_anny_asset.py` (or reinstall the add-on)", required=True)
