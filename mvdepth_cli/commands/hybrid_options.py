"""Options of the hybrid's later steps shared by `predict` and `sequence`."""
from __future__ import annotations

import click

from ..methods import FAR_GUARDS

far_guard_option = click.option(
    "--far-guard", type=click.Choice(["auto", *FAR_GUARDS]), default="auto", show_default=True,
    help="Whether the hybrid keeps the network's estimate where its refinement lands more than 10 times farther "
         "(matches of reflections behind glossy surfaces): auto keeps it; off: the refinement as it is.")
