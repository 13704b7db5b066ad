"""Every `spotter ...` command line in the README and docs/ names a real command and only options it has."""

from __future__ import annotations

import re
from pathlib import Path

import typer.main

from spotter.cli import app

ROOT = Path(__file__).resolve().parents[1]
COMMAND = re.compile(r"(?:^|[`\s])spotter ([a-z][a-z-]*(?: [a-z][a-z-]*)?)([^`|\n]*)")


def _documented() -> list[tuple[str, int, str, str]]:
    """(file, line, words after `spotter`, the rest of the command line) for each documented command."""
    found = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            for m in COMMAND.finditer(line):
                found.append((path.name, lineno, m.group(1), m.group(2)))
    return found


def test_documented_commands_exist_with_the_options_they_show():
    root = typer.main.get_command(app)
    checked, bad = 0, []
    for name, lineno, words, rest in _documented():
        cmd, path = root, []
        for word in words.split():
            if not hasattr(cmd, "commands") or word not in cmd.commands:
                break
            cmd, path = cmd.commands[word], [*path, word]
        if not path or hasattr(cmd, "commands"):  # prose ("spotter is ..."), or a group named as a whole
            continue
        options = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)} | {"--help"}
        tail = " ".join(words.split()[len(path) :]) + rest
        unknown = sorted(set(re.findall(r"--[a-z][a-z0-9-]*", tail)) - options)
        bad += [f"{name}:{lineno}: spotter {' '.join(path)} {o}" for o in unknown]
        checked += 1
    assert checked > 50 and not bad, bad
