"""Subcommands, one module each; each is a thin wrapper over a library function."""
from __future__ import annotations

import click

from . import average, eval, export, fuse, predict, sequence, train

COMMANDS: list[click.Command] = [predict.command, sequence.command, eval.command, train.command, average.command,
                               fuse.command, export.command]
