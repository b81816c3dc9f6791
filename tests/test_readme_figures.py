"""The README's figures that drift: every default its command synopses state (``[--flag
VALUE]``) is the one the code uses, and the body model's sizes are the embedded model's.
(The extension zip's size: ``tests/test_extension.py``.)"""
from __future__ import annotations

import argparse
import inspect
import re
from pathlib import Path

import pytest

from shert_addon import cli
from shert_addon.services import settings as schema
from shert_addon.services.batch.manifest import DEFAULTS as BATCH_ROW_DEFAULTS
from shert_addon.services.options import IMPLIED
from shert_addon.services.register_command import REFIT_ROUNDS

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
OPTION = re.compile(r"\[(--[a-z0-9-]+) ([^\]\s|]+)\]")


def synopses() -> list[tuple[str, str]]:
    """(command, its synopsis text) of every ``python -m shert_addon ...`` line in the README's
    code blocks, continuation lines included; train and learned-bench keep their stage."""
    found, current = [], None
    for block in re.findall(r"```bash\n(.*?)```", README, re.S):
        for line in block.splitlines():
            m = re.match(r"python -m shert_addon ([a-z-]+)(?: (completion|refinement))?", line)
            if m:
                stage = m.group(2) or ("refinement" if "--stage refinement" in line else "completion")
                current = [f"{m.group(1)} {stage}" if m.group(1) in ("train", "learned-bench") else m.group(1), line]
                found.append(current)
            elif current is not None and line.startswith("    "):
                current[1] += " " + line
            else:
                current = None
    return [(c, text) for c, text in found]


def true_defaults() -> dict[str, dict[str, object]]:
    """The defaults the code uses where the parser leaves an option None, per command."""
    def settings_of(surface):
        return {s.flag: schema.default(s) for s in schema.on(surface) if schema.default(s) is not None}

    train_refinement = inspect.signature(__import__("shert_addon.devkit.learned_train", fromlist=["x"])
                                         .train_refinement).parameters
    return {
        "register": {**settings_of("register"), "--refit": REFIT_ROUNDS,
                     **{f"--{k.replace('_', '-')}": v for k, v in IMPLIED["register"].items()}},
        "fit": settings_of("fit"),
        "texture": {f"--{k.replace('_', '-')}": v for k, v in IMPLIED["texture"].items()},
        "batch": {**settings_of("batch"), "--format": BATCH_ROW_DEFAULTS["format"],
                  **{f"--{k.replace('_', '-')}": v for k, v in IMPLIED["batch"].items()}},
        "train completion": {"--steps": cli.TRAIN_COMPLETION_DEFAULTS["steps"],
                             "--batch": cli.TRAIN_COMPLETION_DEFAULTS["batch"],
                             "--subjects": cli.TRAIN_COMPLETION_DEFAULTS["n_subjects"]},
        "train refinement": {"--steps": train_refinement["steps"].default, "--batch": train_refinement["batch"].default,
                             "--subjects": train_refinement["n_subjects"].default},
        "learned-bench completion": {"--subjects": cli.BENCH_SUBJECTS["completion"]},
        "learned-bench refinement": {"--subjects": cli.BENCH_SUBJECTS["refinement"]},
    }


def parser_defaults(command: str) -> dict[str, object]:
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {flag: action.default for action in sub.choices[command.split()[0]]._actions
            for flag in action.option_strings}


def same(documented: str, value) -> bool:
    try:
        number = float(documented)
    except ValueError:
        return documented == str(value)
    digits = len(documented.split(".")[1]) if "." in documented else 0
    return value is not None and not isinstance(value, bool) and round(float(value), digits) == number


SYNOPSES = synopses()


def test_the_readme_has_the_synopses():
    commands = {c for c, _ in SYNOPSES}
    assert {"register", "fit", "demo", "batch", "texture", "export", "train completion", "train refinement",
            "learned-bench completion", "learned-bench refinement"} <= commands, commands


@pytest.mark.parametrize("command,text", SYNOPSES, ids=[f"{c}-{i}" for i, (c, _) in enumerate(SYNOPSES)])
def test_every_default_in_a_synopsis_is_the_codes(command, text):
    parsed, implied = parser_defaults(command), true_defaults().get(command, {})
    wrong = []
    for flag, documented in OPTION.findall(text):
        if flag not in parsed:
            wrong.append(f"{flag}: no such option of {command}")
            continue
        value = parsed[flag] if parsed[flag] is not None else implied.get(flag)
        numeric = re.fullmatch(r"-?[0-9.]+", documented) is not None
        placeholder = documented == "..." or documented.isupper()
        if placeholder or (not numeric and not (isinstance(value, str) and value)):
            continue  # a placeholder (FILE, landmarks.json): no default to compare
        if not same(documented, value):
            wrong.append(f"{flag} {documented}: the code's default is {value!r}")
    assert not wrong, f"README synopsis of {command}: " + "; ".join(wrong)


def test_the_body_model_figures_are_the_embedded_models(anny_body, anny_subtemplate):
    base = f"{anny_body.n_vertices:,} vertices"
    sub = f"{anny_subtemplate.n_vertices:,} vertices / {len(anny_subtemplate.faces):,} faces"
    assert base in README and f"{anny_body.n_bones} bones" in README and sub in README


def test_the_settings_table_is_the_schemas():
    """The README's settings table is what tools/settings_table.py prints from the schema."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from settings_table import table

    found = re.search(r"<!-- settings-table:.*?-->\n(.*?)\n<!-- /settings-table -->", README, re.S)
    assert found, "the README lost its settings table markers"
    assert found.group(1).strip() == table().strip(), "regenerate it: python tools/settings_table.py"
