"""Batch manifests: a CSV (header row) or JSONL file (one JSON object per line), one scan
per row. Every row is checked before any work; a wrong row stops the batch with one line
that names the file, the line and the column.

Columns (only ``scan`` is required; an empty cell takes the command line's default):
``id`` (the scan's output folder name; default: the scan file's stem), ``scan`` and
``params`` (paths, relative to the manifest's folder), ``body``, ``smplx_model``, ``units``,
``up``, ``fit``, ``facing``, ``keypoints``, ``format`` (result file type), ``texture``
(texels per side) and the registration settings ``query_range``, ``t_angle``, ``t_area``,
``t_edge``, ``t_connect``, ``dilate``, ``no_replace``, ``garment`` (as ``register``'s
options)."""
from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import UsageError

CHOICES = {
    "body": ("anny", "smplx"), "units": ("auto", "m", "cm", "mm"), "up": ("auto", "Y", "Z"),
    "fit": ("auto", "none"), "format": ("glb", "blend", "obj", "fbx", "gltf"),
    "garment": ("template", "follow"), "keypoints": ("auto", "mediapipe", "none"),
}
# name -> (integer?, low, high, low exclusive?)
NUMBERS = {
    "query_range": (False, 0.0, 1.0, True), "t_angle": (False, 0.0, math.pi, True),
    "t_area": (False, 1.0, None, False), "t_edge": (False, 1.0, None, False),
    "t_connect": (True, 0, None, False), "dilate": (True, 0, 50, False), "texture": (True, 64, 8192, False),
}
SETTINGS = ("query_range", "t_angle", "t_area", "t_edge", "t_connect", "dilate", "no_replace", "garment")
PATHS = ("scan", "params", "smplx_model")
COLUMNS = ("id", *PATHS, "body", "units", "up", "fit", "facing", "keypoints", "format", "texture", *SETTINGS)
ALIASES = {"body_params": "params", "scan_path": "scan", "path": "scan"}
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
DEFAULTS = {"body": "anny", "units": "auto", "up": "auto", "fit": "auto", "facing": "auto", "keypoints": "auto",
            "format": "glb", "texture": 1024, "garment": "template", "no_replace": False}


@dataclass
class BatchItem:
    """One manifest row, resolved: absolute paths (str), every option set (plain types, so
    that it pickles and hashes the same everywhere). ``settings``: the registration settings
    given (the others keep ``register``'s defaults); ``line``: where it is in the manifest."""

    id: str
    scan: str
    params: str | None = None
    body: str = "anny"
    smplx_model: str | None = None
    units: str = "auto"
    up: str = "auto"
    fit: str = "auto"
    facing: str = "auto"
    keypoints: str = "auto"
    format: str = "glb"
    texture: int = 1024
    settings: dict = field(default_factory=dict)
    line: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _rows(path: Path) -> list[tuple[int, dict]]:
    """(line number, {column: raw value}) of every row of a CSV or JSONL manifest."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise UsageError(f"cannot read manifest {path}: {exc.strerror or type(exc).__name__}") from None
    except UnicodeDecodeError:
        raise UsageError(f"manifest {path.name}: not a text file (expected CSV or JSONL)") from None
    if path.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        rows = []
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError as exc:
                raise UsageError(f"manifest {path.name} line {n}: not valid JSON ({exc})") from None
            if not isinstance(row, dict):
                raise UsageError(f"manifest {path.name} line {n}: expected a JSON object {{\"scan\": ...}}")
            rows.append((n, row))
        return rows
    if path.suffix.lower() not in (".csv", ".tsv", ".txt"):
        raise UsageError(f"manifest {path.name}: use a .csv or .jsonl file")
    reader = csv.DictReader(text.splitlines(), delimiter="\t" if path.suffix.lower() == ".tsv" else ",")
    rows = []
    for row in reader:
        if None in row:
            raise UsageError(f"manifest {path.name} line {reader.line_num}: more cells than header columns")
        if any((v or "").strip() for v in row.values()):
            rows.append((reader.line_num, row))
    return rows


def _value(name: str, raw, where: str):
    """A cell's value checked and converted (None when empty)."""
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        return None
    text = raw.strip() if isinstance(raw, str) else raw
    if name in CHOICES:
        if str(text) not in CHOICES[name]:
            raise UsageError(f"{where}: {name}: expected one of {', '.join(CHOICES[name])}, got {text!r}")
        return str(text)
    if name in NUMBERS:
        integer, low, high, exclusive = NUMBERS[name]
        kind = "an integer" if integer else "a number"
        try:
            if isinstance(text, bool):
                raise ValueError
            value = int(text) if integer else float(text)
            if integer and isinstance(text, float) and not text.is_integer():
                raise ValueError
        except (TypeError, ValueError):
            raise UsageError(f"{where}: {name}: expected {kind}, got {text!r}") from None
        bad = not math.isfinite(value) or (value <= low if exclusive else value < low) or (
            high is not None and value > high)
        if bad:
            rng = f"{'>' if exclusive else '>='} {low:g}" + ("" if high is None else f" and <= {high:g}")
            raise UsageError(f"{where}: {name}: expected {kind} {rng}, got {text!r}")
        return value
    if name == "facing":
        from ..options import facing_value

        try:
            return facing_value(str(text))
        except ValueError as exc:
            raise UsageError(f"{where}: facing: {exc}") from None
    if name == "no_replace":
        if isinstance(text, bool):
            return text
        flag = str(text).lower()
        if flag not in ("true", "false", "yes", "no", "1", "0"):
            raise UsageError(f"{where}: no_replace: expected true or false, got {text!r}")
        return flag in ("true", "yes", "1")
    return str(text)


def read_manifest(path: str | Path, defaults: dict | None = None) -> list[BatchItem]:
    """The manifest's rows as BatchItems (``defaults``: the command line's values for the
    columns a row leaves empty). UsageError (one line) for a missing ``scan`` column, an
    unknown column, a bad value or a repeated ``id``; files are not opened here (a missing
    scan fails that scan only)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"manifest {path} does not exist")
    base = path.resolve().parent
    rows = _rows(path)
    if not rows:
        raise UsageError(f"manifest {path.name}: no rows (expected a 'scan' column and one scan per row)")
    defaults = {**DEFAULTS, **{k: v for k, v in (defaults or {}).items() if v is not None}}
    items, seen, rows_seen = [], {}, {}
    for line, row in rows:
        where = f"manifest {path.name} line {line}"
        row = {ALIASES.get(str(k).strip(), str(k).strip()): v for k, v in row.items()}
        unknown = sorted(set(row) - set(COLUMNS))
        if unknown:
            raise UsageError(f"{where}: unknown column {unknown[0]!r} (columns: {', '.join(COLUMNS)})")
        values = {name: _value(name, row.get(name), where) for name in COLUMNS}
        if values["scan"] is None:
            raise UsageError(f"{where}: no scan path (the 'scan' column)")
        fitting_only = [k for k in ("facing", "keypoints") if values[k] is not None]
        if values["params"] is not None and fitting_only:
            raise UsageError(f"{where}: {fitting_only[0]} is a fitting option, but the row gives params (the body "
                             "is not fitted): leave it empty")
        for name in PATHS:
            if values[name] is not None:
                values[name] = str((base / Path(values[name]).expanduser()).resolve())
        for name, value in defaults.items():
            if values.get(name) is None:
                values[name] = value
        if values["smplx_model"] is None and defaults.get("smplx_model"):
            values["smplx_model"] = str(Path(defaults["smplx_model"]).expanduser().resolve())
        name = values["id"] or re.sub(r"[^A-Za-z0-9._-]+", "_", Path(values["scan"]).stem).lstrip("._-") or "scan"
        if not ID_PATTERN.fullmatch(name):
            raise UsageError(f"{where}: id {name!r}: use letters, digits, '.', '_' or '-' (a folder name)")
        settings = {k: values[k] for k in SETTINGS if values[k] is not None and values[k] != DEFAULTS.get(k)}
        item = BatchItem(id=name, scan=values["scan"], params=values["params"], body=values["body"],
                         smplx_model=values["smplx_model"], units=values["units"], up=values["up"],
                         fit=values["fit"], facing=values["facing"], keypoints=values["keypoints"],
                         format=values["format"], texture=int(values["texture"]), settings=settings, line=line)
        same = json.dumps({k: v for k, v in item.to_dict().items() if k not in ("id", "line")}, sort_keys=True)
        if same in rows_seen and not values["id"]:
            raise UsageError(f"{where}: repeats line {rows_seen[same]} (the same scan with the same options): remove "
                             "it, or give it an id of its own to register it again")
        rows_seen.setdefault(same, line)
        if name in seen:
            if values["id"]:
                raise UsageError(f"{where}: id {name!r} is used on line {seen[name]} too")
            item.id = name = f"{name}-{line}"
        seen[name] = line
        items.append(item)
    return items
