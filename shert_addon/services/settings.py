"""The settings of a registration, defined once: every front end derives its spelling from
this table (``SETTINGS``), so that no surface can drift from another.

Each ``Setting`` has a name (the batch column, the report key, the Blender property and,
with dashes, the command-line flag), a kind, a default, a range or choices, a unit, a help
line, a group and the surfaces that offer it:

- ``register`` / ``fit``: the command-line flags of those commands (``cli.py`` adds them with
  ``add_settings``; ``batch`` offers every batch setting as a default for its rows);
- ``batch``: a manifest column (``services/batch/manifest.py``);
- ``panel``: a Blender property and a row of the N-panel (``ui/props.py``, ``ui/panel.py``);
- ``record``: the settings block of report.json and of the result's custom properties.

``to_registration(values)`` turns {name: value} into ``RegistrationSettings`` (the method's
own defaults live there, in core); ``record(settings)`` is its inverse for the recorded
settings. ``parse`` and ``check`` convert and validate one value with a message that names
the setting the way its surface spells it."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

from ..core.registration.completion import CompletionSettings
from ..core.registration.pipeline import RegistrationSettings
from ..core.registration.sns import SNSSettings
from .errors import UsageError

PARTS = ("face", "hands", "feet", "auto")  # auto: hands, feet, face and head by the scan's evidence
FACINGS = ("auto", "-Y", "+X", "+Y", "-X")


@dataclass(frozen=True)
class Setting:
    """One setting (see the module docstring). ``target``: its attribute on
    ``RegistrationSettings`` ("sns.t_angle"), None for a setting of the run (units, fit...);
    ``low`` / ``high``: the range (``open_low``: low itself excluded); ``panel_high``: a
    narrower slider range in the panel; ``choices``: for "choice" and "parts"."""

    name: str
    kind: str  # "float", "int", "bool", "choice", "parts", "path", "text", "facing"
    help: str
    group: str
    surfaces: frozenset
    default: Any = None
    target: str | None = None
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    choices: tuple = ()
    unit: str = ""
    label: str = ""
    panel_low: float | None = None
    panel_high: float | None = None
    panel_default: Any = None  # the panel's default where the setting's is decided by the run (None: the same)
    alias: tuple[str, Any] | None = None  # (name, value): an older flag / column meaning this value

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def describe(self) -> str:
        """The expected form, for messages: "a number > 0 and <= 3.14159"."""
        if self.kind in ("choice",):
            return "one of " + ", ".join(map(str, self.choices))
        if self.kind == "parts":
            return "none or a comma-separated list of " + ", ".join(self.choices)
        if self.kind == "bool":
            return "true or false"
        if self.kind == "facing":
            return f"one of {', '.join(FACINGS)} or an angle in degrees"
        if self.kind in ("path", "text"):
            return "a path" if self.kind == "path" else "text"
        kind = "an integer" if self.kind == "int" else "a number"
        show = lambda x: str(int(x)) if float(x).is_integer() else f"{x:.6g}"  # noqa: E731
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.open_low else '>='} {show(self.low)}")
        if self.high is not None:
            parts.append(f"<= {show(self.high)}")
        return kind + (" " + " and ".join(parts) if parts else "")

    def parse(self, text: Any) -> Any:
        """A value of this setting from a command-line or manifest cell (``text``: str, or an
        already typed JSON value); SettingError "expected ..., got ..." (the caller says where)."""
        try:
            value = _PARSERS[self.kind](self, text)
        except (TypeError, ValueError, KeyError):
            raise SettingError(f"expected {self.describe()}, got {text!r}") from None
        return self.check(value, shown=text)

    def check(self, value: Any, shown: Any = None) -> Any:
        """``value`` when it is within this setting's range / choices, else SettingError."""
        if value is None:
            return None
        bad = False
        if self.kind in ("float", "int"):
            number = float(value)
            bad = (not math.isfinite(number) or (self.low is not None and (number <= self.low if self.open_low
                                                                              else number < self.low))
                   or (self.high is not None and number > self.high))
        elif self.kind == "choice":
            bad = value not in self.choices
        elif self.kind == "parts":
            bad = any(p not in self.choices for p in value)
        if bad:
            raise SettingError(f"expected {self.describe()}, got {value if shown is None else shown!r}")
        return value


class SettingError(UsageError):
    """A setting's value is wrong: "expected <form>, got <value>" (the caller prefixes where)."""


def _number(setting: Setting, text):
    if isinstance(text, bool):
        raise ValueError("a boolean is not a number")
    if setting.kind == "int":
        if isinstance(text, float) and not text.is_integer():
            raise ValueError("not an integer")
        return int(text) if not isinstance(text, str) else int(text.strip())
    return float(text)


def _bool(setting: Setting, text):
    if isinstance(text, bool):
        return text
    words = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}
    return words[str(text).strip().lower()]


def _choice(setting: Setting, text):
    text = str(text).strip()
    hit = [c for c in setting.choices if str(c).lower() == text.lower()]
    if not hit:
        raise ValueError(text)
    return hit[0]


def _parts(setting: Setting, text):
    if isinstance(text, (list, tuple)):
        items = [str(t).strip() for t in text]
    else:
        items = [t.strip() for t in str(text).split(",") if t.strip()]
    if items in (["none"], []):
        return ()
    if any(i not in setting.choices for i in items):
        raise ValueError(text)
    return tuple(p for p in setting.choices if p in items)  # canonical order


def _facing(setting: Setting, text):
    text = str(text).strip()
    hit = [f for f in FACINGS if f.upper() == text.upper()]
    if hit:
        return hit[0]
    angle = float(text)
    if not math.isfinite(angle):
        raise ValueError(text)
    return text


def parse_bool(text) -> bool:
    """A boolean cell or flag value (true / false, yes / no, 1 / 0); SettingError otherwise."""
    try:
        return _bool(None, text)
    except KeyError:
        raise SettingError(f"expected true or false, got {text!r}") from None


_PARSERS: dict[str, Callable] = {"float": _number, "int": _number, "bool": _bool, "choice": _choice,
                                 "parts": _parts, "path": lambda s, t: str(t), "text": lambda s, t: str(t),
                                 "facing": _facing}

CLI_REGISTER, CLI_FIT, BATCH, PANEL, RECORD = "register", "fit", "batch", "panel", "record"
_ALL = frozenset({CLI_REGISTER, BATCH, PANEL, RECORD})
_RUN = frozenset({CLI_REGISTER, CLI_FIT, BATCH})


def _s(name, kind, help, group, surfaces, **kw) -> Setting:
    return Setting(name, kind, help, group, frozenset(surfaces), **kw)


#: every setting, in the panel's order (groups as they are drawn)
SETTINGS: tuple[Setting, ...] = (
    # the run: the body and how the scan is read and fitted
    _s("body", "choice", "the body model: the embedded anny, or SMPL-X from your own files", "Body",
       {CLI_REGISTER, CLI_FIT, BATCH}, default="anny", choices=("anny", "smplx")),
    _s("smplx_model", "path", "your SMPLX_NEUTRAL.npz (or its folder); never bundled", "Body",
       {CLI_REGISTER, CLI_FIT, BATCH}),
    _s("units", "choice", "the scan's units (auto: detected from its height)", "Scan", _RUN,
       default="auto", choices=("auto", "m", "cm", "mm")),
    _s("up", "choice", "the scan's up axis (auto: detected)", "Scan", _RUN, default="auto", choices=("auto", "Y", "Z")),
    _s("exclude_attribute", "text", "leave out scan faces whose vertices this attribute marks (> 0.5): hair, "
       "props (PLY vertex property, glTF _NAME attribute, colour channel NAME.r)", "Scan", _RUN),
    _s("fit", "choice", "fit the body to the scan when no body parameters are given (none: refuse instead)",
       "Fit", {CLI_REGISTER, BATCH}, default="auto", choices=("auto", "none")),
    _s("facing", "facing", "fitting: the direction the person faces (auto, -Y, +X, +Y, -X or degrees about up)",
       "Fit", _RUN, default="auto"),
    _s("keypoints", "choice", "fitting: detect body keypoints on renders of the scan (auto: when MediaPipe "
       "Pose's model files are found)", "Fit", _RUN, default="auto", choices=("auto", "mediapipe", "none")),
    # the method (RegistrationSettings)
    _s("query_range", "float", "SNS query range: how far a ray looks for the scan", "Sampling", _ALL,
       target="sns.query_range_rel", low=0.0, high=1.0, open_low=True, panel_low=0.005, panel_high=0.5,
       unit="fraction of body height", label="Query range"),
    _s("t_angle", "float", "culling: the largest angle between a sampled face's normal and the template's",
       "Culling", _ALL, target="sns.t_angle", low=0.0, high=math.pi, open_low=True, panel_low=0.05, unit="radians",
       label="Max normal angle"),
    _s("t_area", "float", "culling: the largest area ratio of a sampled face to the template's", "Culling",
       _ALL, target="sns.t_area", low=1.0, panel_high=100.0, label="Max area ratio"),
    _s("t_edge", "float", "culling: the largest edge ratio of a sampled face to the template's", "Culling",
       _ALL, target="sns.t_edge", low=1.0, panel_high=100.0, label="Max edge ratio"),
    _s("t_connect", "int", "culling: the smallest sampled piece kept", "Culling", _ALL,
       target="sns.t_connect", low=0, unit="template faces", label="Min component faces"),
    _s("completion", "choice", "hole completion: the classical biharmonic (default) or harmonic fill, or the "
       "learned UV U-Net (PyTorch runs it where installed, numpy otherwise)", "Completion", _ALL,
       target="completion.method", choices=("biharmonic", "harmonic", "learned"), label="Completion"),
    _s("completion_weights", "path", "the learned completion's weights (default: the shipped "
       "assets/completion_unet.pt)", "Completion", _ALL, target="completion.weights", label="Weights"),
    _s("dilate", "int", "grow the holes by this many vertex rings before filling", "Completion", _ALL,
       target="completion.dilate_rings", low=0, high=50, panel_high=20, unit="vertex rings", label="Dilate holes"),
    _s("replace", "parts", "the parts taken from the template, not the scan (auto: each of hands, feet, face and "
       "head where the scan misses it or is noise there; none: keep the scan's everywhere)",
       "Completion", _ALL, target="completion.replace", choices=PARTS, label="Template parts",
       alias=("no_replace", ())),
    _s("garment", "choice", "a detected skirt or dress: the legs under it from the body model and the skirt kept "
       "as a garment mesh on the rig (garment), the legs alone (template), or sample the garment (follow)",
       "Completion", _ALL, target="garment", choices=("garment", "template", "follow"),
       label="Skirt / dress"),
    _s("follow", "bool", "a final step that moves the result onto the scan where it lies within 3 cm (folds, hems, "
       "completed bands), without folding a face (--no-follow: off)", "Completion", _ALL, target="follow.enabled",
       label="Follow the scan", alias=("no_follow", False)),
    _s("follow_closest", "bool", "the follow step's second phase: the vertices its normal casts leave off the scan "
       "(armpits, hems, folds) moved in 3-D to the scan's closest point within 3 cm, same fold control "
       "(--no-follow-closest: off)", "Completion", _ALL, target="follow.closest",
       label="Follow to the closest point", alias=("no_follow_closest", False)),
    _s("refit", "int", "fit <-> SNS rounds: refit the body to the sampled pairs and sample again (default: 2 "
       "when the body is fitted here, 0 with given body parameters)", "Fit-SNS rounds", _ALL,
       target="refit_rounds", low=0, high=5, panel_default=2, label="Fit-SNS rounds"),
    _s("refit_always", "bool", "run the rounds even when the first sampling covers 90% of the body or more and "
       "a refit moves the body less than 0.2 cm (by default they stop at that refit, unsampled: the fit already "
       "matches the scan)", "Fit-SNS rounds", _ALL,
       target="refit_skip_coverage", default=False, label="Rounds on covered scans"),
    _s("refine", "int", "learned refinement passes after completion (paper stage 4; 0: off)", "Refinement", _ALL,
       target="refine_iterations", low=0, high=10, panel_high=5, label="Refinement passes"),
    _s("refine_weights", "path", "the refinement network's weights (default: the shipped "
       "assets/refinement_unet.pt)", "Refinement", _ALL, target="refine_weights", label="Weights"),
    _s("texture", "int", "texture size (texels per side)", "Texture", {CLI_REGISTER, BATCH, PANEL},
       default=1024, low=64, high=8192, label="Texture"),
    _s("metrics", "choice", "report.json's distances to the scan: fast (10,000 exact samples each way), full "
       "(50,000) or none (sizes, holes and mesh quality only)", "Report", {CLI_REGISTER, BATCH},
       default="fast", choices=("fast", "full", "none")),
)
BY_NAME = {s.name: s for s in SETTINGS}
# settings whose value on RegistrationSettings is not the setting's own
_TO_TARGET = {"refit_always": lambda on: None if on else RegistrationSettings().refit_skip_coverage}
_FROM_TARGET = {"refit_always": lambda coverage: coverage is None}


def on(surface: str) -> list[Setting]:
    """The settings a surface offers, in table order."""
    return [s for s in SETTINGS if surface in s.surfaces]


def _get(obj, path: str):
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj, path: str, value) -> None:
    *head, last = path.split(".")
    for part in head:
        obj = getattr(obj, part)
    setattr(obj, last, value)


def default(setting: Setting | str):
    """A setting's default: the method's own (``RegistrationSettings``) for a method setting."""
    s = BY_NAME[setting] if isinstance(setting, str) else setting
    if s.target is None or s.name in _FROM_TARGET:
        return s.default
    if s.name == "refit":
        return None  # decided by the run: 2 when the body is fitted here, 0 with given parameters
    return _get(RegistrationSettings(), s.target)


def to_registration(values: dict, base: RegistrationSettings | None = None) -> RegistrationSettings:
    """``RegistrationSettings`` with the method settings of ``values`` ({name: value}; a None
    value, or a name left out, keeps ``base``'s / the default)."""
    out = dataclasses.replace(base) if base is not None else RegistrationSettings()
    out.sns, out.completion = dataclasses.replace(out.sns), dataclasses.replace(out.completion)
    out.follow = dataclasses.replace(out.follow)
    for name, value in values.items():
        s = BY_NAME[name]
        if s.target is None or value is None:
            continue
        if s.kind in ("float", "int") and value is not None:
            value = int(value) if s.kind == "int" else float(value)
        _set(out, s.target, _TO_TARGET[name](value) if name in _TO_TARGET else value)
    return out


def record(settings: RegistrationSettings) -> dict:
    """{name: value} of every recorded method setting (report.json's settings, the result's
    custom properties): plain JSON types."""
    out = {}
    for s in on(RECORD):
        value = _get(settings, s.target)
        value = _FROM_TARGET[s.name](value) if s.name in _FROM_TARGET else value
        out[s.name] = list(value) if isinstance(value, tuple) else value
    return out


def from_record(record: dict) -> RegistrationSettings:
    """The inverse of ``record`` (unknown keys ignored: an older record)."""
    values = {k: (tuple(v) if BY_NAME[k].kind == "parts" else v) for k, v in record.items()
              if k in BY_NAME and BY_NAME[k].target is not None}
    return to_registration(values)


__all__ = ["BY_NAME", "CompletionSettings", "FACINGS", "PARTS", "RegistrationSettings", "SETTINGS", "SNSSettings",
           "Setting", "default", "from_record", "on", "record", "to_registration"]
