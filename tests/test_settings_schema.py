"""The settings schema (services/settings.py): every surface offers every setting meant for
it, with the schema's spelling, default and range; values round-trip through the method's
settings and the records."""
from __future__ import annotations

import argparse
import json
import re

import pytest

from shert_addon import cli
from shert_addon.core.registration.pipeline import RegistrationSettings
from shert_addon.services import settings as schema
from shert_addon.services.batch import manifest


def _flags(command: str) -> dict[str, argparse.Action]:
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {flag: action for action in sub.choices[command]._actions for flag in action.option_strings}


@pytest.mark.parametrize("command", ["register", "fit", "batch"])
def test_every_cli_setting_is_a_flag_of_its_command(command):
    flags = _flags(command)
    for s in schema.on(command):
        assert s.flag in flags, f"{command} lacks {s.flag}"
        assert flags[s.flag].default is None  # the option checks see what was given; the schema fills the rest


def test_every_batch_setting_is_a_manifest_column():
    assert {s.name for s in schema.on(schema.BATCH)} <= set(manifest.COLUMNS)
    for s in schema.on(schema.BATCH):
        if s.alias:
            assert s.alias[0] not in manifest.COLUMNS  # read as what it means, not a column of its own


def test_every_panel_setting_is_a_blender_property(addon):
    import bpy

    props = bpy.context.scene.shert
    for s in schema.on(schema.PANEL):
        assert hasattr(props, s.name), s.name
        rna = props.bl_rna.properties[s.name]
        default = schema.default(s) if s.panel_default is None else s.panel_default
        if s.kind in ("float", "int"):
            assert rna.default == pytest.approx(default), s.name
            if s.low is not None and s.panel_low is None:
                assert rna.hard_min == pytest.approx(s.low)
        elif s.kind == "choice":
            assert rna.default == default and {i.identifier for i in rna.enum_items} == set(s.choices)
        elif s.kind == "parts":
            assert set(rna.default_flag) == set(default)
    # the panel's settings are the method's defaults, but for the rounds the run decides
    got, want = schema.record(props.registration_settings()), {**schema.record(RegistrationSettings()), "refit": 2}
    assert set(got) == set(want)
    for k in want:  # Blender keeps floats as float32
        assert got[k] == (pytest.approx(want[k], rel=1e-6) if isinstance(want[k], float) else want[k]), k


def test_every_recorded_setting_is_in_the_report_and_the_result(tmp_path):
    s = schema.to_registration({"t_angle": 1.25, "replace": ("face",), "refit_always": True, "refine": 1,
                                "completion": "harmonic", "dilate": 4})
    record = schema.record(s)
    assert {x.name for x in schema.on(schema.RECORD)} == set(record)
    assert record["t_angle"] == 1.25 and record["replace"] == ["face"] and record["refit_always"] is True
    assert s.refit_skip_coverage is None and s.refine_iterations == 1 and s.completion.method == "harmonic"
    back = schema.from_record(json.loads(json.dumps(record)))
    assert schema.record(back) == record


@pytest.mark.parametrize("name,text,words", [
    ("t_angle", "4", "expected a number > 0 and <= 3.14159, got '4'"),
    ("t_connect", "1.5", "expected an integer >= 0"),
    ("replace", "arms", "a comma-separated list of face, hands, feet"),
    ("facing", "sideways", "one of auto, -Y, +X, +Y, -X or an angle"),
    ("refit_always", "maybe", "true or false"),
    ("completion", "neural", "one of biharmonic, harmonic, learned"),
])
def test_one_message_per_bad_value_on_every_surface(name, text, words, tmp_path):
    """The same words on the command line, in a manifest and from the schema itself."""
    s = schema.BY_NAME[name]
    with pytest.raises(schema.SettingError, match=re.escape(words)):
        s.parse(text)
    if "register" in s.surfaces and s.kind != "bool":  # a flag without a value has no wrong value
        with pytest.raises(cli.OptionError, match=f"argument {re.escape(s.flag)}: .*{re.escape(words)}"):
            cli.build_parser().parse_args(["register", "x.obj", "--out", "r.glb", f"{s.flag}={text}"])
    (tmp_path / "m.csv").write_text(f"scan,{name}\nx.obj,{text}\n")
    with pytest.raises(ValueError, match=f"line 2: {name}: .*{re.escape(words)}"):
        manifest.read_manifest(tmp_path / "m.csv")


def test_the_parsed_values_reach_the_method():
    args = cli.build_parser().parse_args(["register", "x.obj", "--out", "r.glb", "--t-area", "4", "--no-replace",
                                          "--completion", "harmonic", "--refit-always", "--refine", "2"])
    from shert_addon.services.register_command import RegisterRequest

    request = RegisterRequest(args.out, args.scan, options=cli._options(args, "register"))
    s = request.registration_settings()
    assert s.sns.t_area == 4.0 and s.completion.replace == () and s.completion.method == "harmonic"
    assert s.refit_skip_coverage is None and s.refine_iterations == 2 and s.refit_rounds == 2  # fitted here: 2
    assert RegisterRequest("r.glb", "x.obj", body_params="p.json").registration_settings().refit_rounds == 0
