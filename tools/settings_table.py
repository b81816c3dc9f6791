"""Print the README's settings table from the schema (services/settings.py), developers only:

    python tools/settings_table.py      # paste between the README's settings-table markers

tests/test_readme_figures.py checks that the README holds exactly this table."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shert_addon.services import settings as schema  # noqa: E402

SURFACES = (("register", "register"), ("fit", "fit"), ("batch", "batch"), ("panel", "panel"), ("record", "report"))


def table() -> str:
    """The markdown table: one row per setting (name, what it is, default, range, surfaces)."""
    rows = ["| setting | what it is | default | range | " + " | ".join(t for _, t in SURFACES) + " |",
            "|---|---|---|---|" + "---|" * len(SURFACES)]
    for s in schema.SETTINGS:
        default = schema.default(s)
        shown = ",".join(default) if isinstance(default, tuple) else ("-" if default in (None, "") else default)
        if s.name == "refit":
            shown = "2 fitted, 0 given"
        form = s.describe().replace("|", "/")
        help_text = s.help + (f" ({s.unit})" if s.unit else "")
        marks = " | ".join("x" if key in s.surfaces else "" for key, _ in SURFACES)
        rows.append(f"| `{s.name}` | {help_text} | {shown} | {form} | {marks} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table())
