"""Batch manifests: a CSV (header row) or JSONL file (one JSON object per line), one scan
per row. Every row is checked before any work; a wrong row stops the batch with one line
that names the file, the line and the column.

Columns (only ``scan`` is required; an empty cell takes the command line's default): ``id``
(the scan's output folder name; default: the scan file's stem), ``scan`` and ``params``
(paths, relative to the manifest's folder), ``format`` (result file type) and every setting
of ``register`` meant for batches (``services.settings``: body, smplx_model, units, up, fit,
facing, keypoints, exclude_attribute, the sampling, culling and completion settings, the
rounds, the refinement, texture; ``no_replace`` as the older spelling of ``replace=none``)."""
from __future__ import annotations

import csv
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .. import settings as schema
from ..errors import UsageError

FORMATS = ("glb", "blend", "obj", "fbx", "gltf")
PATHS = ("scan", "params")
SETTING_PATHS = tuple(s.name for s in schema.on(schema.BATCH) if s.kind == "path")
COLUMNS = ("id", *PATHS, "format", *(s.name for s in schema.on(schema.BATCH)))
ALIASES = {"body_params": "params", "scan_path": "scan", "path": "scan"}
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
DEFAULTS = {"format": "glb", **{s.name: schema.default(s) for s in schema.on(schema.BATCH)}}
FITTING_ONLY = ("facing", "keypoints")  # settings that mean nothing when the row gives params


@dataclass
class BatchItem:
    """One manifest row, resolved: absolute paths (str), the result format, and ``options``:
    every setting the row or the command line gives, by name (plain types, so that it
    pickles and hashes the same everywhere; the others keep their defaults); ``line``: where
    it is in the manifest."""

    id: str
    scan: str
    params: str | None = None
    format: str = "glb"
    options: dict = field(default_factory=dict)
    line: int = 0

    @property
    def body(self) -> str:
        return self.options.get("body") or "anny"

    @property
    def smplx_model(self) -> str | None:
        return self.options.get("smplx_model")

    def to_dict(self) -> dict:
        return asdict(self)


MANIFEST_FORMAT, MANIFEST_VERSION = "shert-manifest", 1


def check_header(first: dict | str, name: str) -> bool:
    """Whether the first line is the optional format header (JSONL ``{"format": "shert-manifest",
    "version": 1}``, CSV ``# shert-manifest 1``); UsageError for another format or a future
    version."""
    if isinstance(first, str):
        words = first.lstrip("#").split()
        if not first.startswith("#"):
            return False
        fmt, version = (words + ["", ""])[:2]
    else:
        if "format" not in first:
            return False
        fmt, version = first.get("format"), first.get("version")
        extra = sorted(set(first) - {"format", "version"})
        if extra:
            raise UsageError(f"manifest {name}: the header line holds {extra[0]!r} besides format and version")
    if fmt != MANIFEST_FORMAT:
        raise UsageError(f"manifest {name}: format {fmt!r} is not a SHERT manifest ({MANIFEST_FORMAT!r})")
    try:
        version = int(version)
    except (TypeError, ValueError):
        raise UsageError(f"manifest {name}: header version {version!r}: expected an integer") from None
    if version > MANIFEST_VERSION:
        raise UsageError(f"manifest {name}: version {version} is newer than this SHERT reads ({MANIFEST_VERSION}): "
                         "update SHERT")
    return True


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
            if not rows and check_header(row, path.name):
                continue
            rows.append((n, row))
        return rows
    if path.suffix.lower() not in (".csv", ".tsv", ".txt"):
        raise UsageError(f"manifest {path.name}: use a .csv or .jsonl file")
    lines = text.splitlines()
    skipped = 1 if lines and check_header(lines[0], path.name) else 0
    reader = csv.DictReader(lines[skipped:], delimiter="\t" if path.suffix.lower() == ".tsv" else ",")
    rows = []
    for row in reader:
        if None in row:
            raise UsageError(f"manifest {path.name} line {reader.line_num + skipped}: more cells than header columns")
        if any((v or "").strip() for v in row.values()):
            rows.append((reader.line_num + skipped, row))
    return rows


def _value(name: str, raw, where: str):
    """A cell's value checked and converted (None when empty)."""
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        return None
    text = raw.strip() if isinstance(raw, str) else raw
    if name == "format":
        if str(text) not in FORMATS:
            raise UsageError(f"{where}: format: expected one of {', '.join(FORMATS)}, got {text!r}")
        return str(text)
    if name in schema.BY_NAME:
        try:
            value = schema.BY_NAME[name].parse(text)
        except schema.SettingError as exc:
            raise UsageError(f"{where}: {name}: {exc}") from None
        return list(value) if isinstance(value, tuple) else value
    return str(text)


def _aliased(row: dict, where: str) -> dict:
    """The row with the settings' older column names (``no_replace``) read as what they mean."""
    for s in schema.on(schema.BATCH):
        if s.alias is None or s.alias[0] not in row:
            continue
        alias, meaning = s.alias
        raw = row.pop(alias)
        try:
            on = raw not in (None, "") and schema.parse_bool(raw)
        except schema.SettingError as exc:
            raise UsageError(f"{where}: {alias}: {exc}") from None
        if on and row.get(s.name) not in (None, ""):
            raise UsageError(f"{where}: give {alias} or {s.name}, not both")
        if on:
            row[s.name] = list(meaning) if isinstance(meaning, tuple) else meaning
    return row


def _resolve_paths(values: dict, base: Path, defaults: dict) -> None:
    """Relative paths of the row made absolute against the manifest's folder (the command
    line's defaults against the current folder)."""
    for name in (*PATHS, *SETTING_PATHS):
        if values.get(name) is not None:
            values[name] = str((base / Path(values[name]).expanduser()).resolve())
        elif defaults.get(name):
            values[name] = str(Path(defaults[name]).expanduser().resolve())


def _item(values: dict, line: int, where: str) -> BatchItem:
    name = values["id"] or re.sub(r"[^A-Za-z0-9._-]+", "_", Path(values["scan"]).stem).lstrip("._-") or "scan"
    if not ID_PATTERN.fullmatch(name):
        raise UsageError(f"{where}: id {name!r}: use letters, digits, '.', '_' or '-' (a folder name)")
    options = {s.name: values[s.name] for s in schema.on(schema.BATCH)
               if values.get(s.name) is not None and values[s.name] != _plain(schema.default(s))}
    return BatchItem(id=name, scan=values["scan"], params=values["params"], format=values["format"] or "glb",
                     options=options, line=line)


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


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
    defaults = {k: _plain(v) for k, v in (defaults or {}).items() if v is not None}
    items, seen, rows_seen = [], {}, {}
    for line, row in rows:
        where = f"manifest {path.name} line {line}"
        row = _aliased({ALIASES.get(str(k).strip(), str(k).strip()): v for k, v in row.items()}, where)
        unknown = sorted(set(row) - set(COLUMNS))
        if unknown:
            raise UsageError(f"{where}: unknown column {unknown[0]!r} (columns: {', '.join(COLUMNS)})")
        values = {name: _value(name, row.get(name), where) for name in COLUMNS}
        if values["scan"] is None:
            raise UsageError(f"{where}: no scan path (the 'scan' column)")
        fitting_only = [k for k in FITTING_ONLY if values[k] is not None]
        if values["params"] is not None and fitting_only:
            raise UsageError(f"{where}: {fitting_only[0]} is a fitting option, but the row gives params (the body "
                             "is not fitted): leave it empty")
        _resolve_paths(values, base, defaults)
        for name, value in defaults.items():
            if values.get(name) is None:
                values[name] = value
        item = _item(values, line, where)
        same = json.dumps({k: v for k, v in item.to_dict().items() if k not in ("id", "line")}, sort_keys=True)
        if same in rows_seen and not values["id"]:
            raise UsageError(f"{where}: repeats line {rows_seen[same]} (the same scan with the same options): remove "
                             "it, or give it an id of its own to register it again")
        rows_seen.setdefault(same, line)
        if item.id in seen:
            if values["id"]:
                raise UsageError(f"{where}: id {item.id!r} is used on line {seen[item.id]} too")
            item.id = f"{item.id}-{line}"
        seen[item.id] = line
        items.append(item)
    return items
