"""The documentation covers what users type: every ``loadlift`` command and sub-command is
in docs/commands.md and every mission key (as the parser allows it) in docs/missions.md; the
README is short and its links point at files that exist. The site itself is built strictly by
``make test`` (``mkdocs build --strict``: a broken link between pages fails)."""

from __future__ import annotations

import argparse
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from groundstation.cli import build_parser
from groundstation.mission import MissionError, parse_mission, resolve_mission_path

pytestmark = pytest.mark.untimed

ROOT = Path(__file__).resolve().parents[1]
COMMANDS_PAGE = ROOT / "docs" / "commands.md"
README_LIMIT_LINES = 200


def _commands(parser: argparse.ArgumentParser, prefix: str) -> list[str]:
    """``prefix SUB [SUBSUB]`` for every sub-command under ``parser``."""
    found: list[str] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found.append(f"{prefix} {name}")
                found += _commands(sub, f"{prefix} {name}")
    return found


def test_every_loadlift_command_is_documented() -> None:
    page = COMMANDS_PAGE.read_text()
    commands = _commands(build_parser(), "loadlift")
    assert len(commands) > 20, commands
    # A command is documented where the page names it in code: ``loadlift X`` or its
    # equivalent ``python -m groundstation X``.
    missing = [
        command
        for command in commands
        if f"`{command}" not in page
        and f"`python -m groundstation{command.removeprefix('loadlift')}" not in page
    ]
    assert not missing, f"not in {COMMANDS_PAGE.name}: {missing}"


def test_the_readme_is_short_and_its_links_resolve() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= README_LIMIT_LINES
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme)
    assert targets
    missing = [t for t in targets if not t.startswith("http") and not (ROOT / t).exists()]
    assert not missing, missing
    # The dissertation is cited by name; "seed" is only ever a random seed.
    assert not re.search(r"\bseed (chapter|section|figure|table|eq)", readme)


def _allowed_keys(mission: str, table: str) -> set[str]:
    """The keys ``parse_mission`` allows in ``table`` of a shipped mission, read from the error
    it gives for a key it does not know (so the check follows the parser, not a copy)."""
    data = tomllib.loads(resolve_mission_path(mission).read_text())
    target: Any = data
    for part in table.split(".") if table else []:
        value = target.setdefault(part, {})  # a table the mission leaves at its defaults
        target = value[0] if isinstance(value, list) else value
    target["not_a_key"] = 1
    with pytest.raises(MissionError, match="unknown key") as error:
        parse_mission(data, mission)
    listed = re.search(r"allowed: ([^)]*)\)", str(error.value))
    assert listed is not None, error.value
    return set(listed.group(1).split(", "))


@pytest.mark.parametrize(
    ("mission", "table"),
    [
        ("consensus", ""),
        ("consensus", "plant"),
        ("consensus", "trajectory"),
        ("consensus", "vehicles"),
        ("consensus", "limits"),
        ("consensus", "consensus"),
        ("consensus", "fleet"),
        ("maze", "obstacles"),
        ("maze", "navigation"),
    ],
)
def test_every_mission_key_is_documented(mission: str, table: str) -> None:
    page = (ROOT / "docs" / "missions.md").read_text()
    keys = _allowed_keys(mission, table)
    assert keys
    missing = sorted(key for key in keys if not re.search(rf"\b{key}\b", page))
    assert not missing, f"[{table or 'top level'}] keys not in docs/missions.md: {missing}"
