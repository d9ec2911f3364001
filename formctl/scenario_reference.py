"""The scenario key reference of docs/scenario.md, rendered from the config dataclasses.

Documentation is a different reason to change than parsing, so it lives apart from
`formctl.scenario`; a test keeps docs/scenario.md equal to `key_reference()`.
"""

from __future__ import annotations

from dataclasses import MISSING, fields
from typing import Any

from formctl.scenario import (
    CHECKS,
    LIMITS,
    FormationSpec,
    ObstacleSpec,
    RobotsSection,
    SafetySection,
    ScenarioSection,
)

__all__ = ["KEY_SECTIONS", "key_reference"]

#: Sections of the TOML file, in order: (table name, dataclass, how often it appears).
KEY_SECTIONS = (
    ("scenario", ScenarioSection, "once"),
    ("robots", RobotsSection, "once"),
    ("safety", SafetySection, "once"),
    ("formations", FormationSpec, f"1-{LIMITS['formations']} entries"),
    ("obstacles", ObstacleSpec, f"0-{LIMITS['obstacles']} entries"),
)


def key_reference() -> str:
    """The Markdown reference of every scenario TOML key, rendered from the dataclasses.

    One table per section of `KEY_SECTIONS`: key, default (``required`` when there is none),
    unit, allowed values (from the `CHECKS` checker of the key) and meaning (the field's
    ``metadata``). docs/scenario.md holds the output; a test keeps them equal.
    """

    def default(f: Any) -> str:
        if f.default is MISSING:
            return "required"
        if f.default is None:
            return "(none)"
        v = f.default
        return "`" + (f'"{v}"' if isinstance(v, str) else str(list(v) if isinstance(v, tuple) else v)) + "`"

    out = []
    for section, cls, count in KEY_SECTIONS:
        header = f"[[{section}]]" if section in ("formations", "obstacles") else f"[{section}]"
        out += [f"### `{header}` ({count})", "", "| key | default | unit | allowed | meaning |", "|---|---|---|---|---|"]
        for f in fields(cls):
            check = CHECKS[section].get(f.name)
            allowed = getattr(check, "describe", "")
            out.append(f"| `{f.name}` | {default(f)} | {f.metadata.get('unit') or '-'} | {allowed or '-'} | "
                       f"{f.metadata.get('doc', '')} |")
        out.append("")
    return "\n".join(out)
