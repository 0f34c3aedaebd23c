"""Subcommands, one module each; each is a thin wrapper over a library function."""
from __future__ import annotations

import click

COMMANDS: list[click.Command] = []

for _name in ("predict", "sequence", "eval", "train", "average"):
    try:
        _mod = __import__(f"{__name__}.{_name}", fromlist=["command"])
    except ModuleNotFoundError as _e:  # a subcommand not written yet
        if _e.name != f"{__name__}.{_name}":
            raise
        continue
    COMMANDS.append(_mod.command)
