"""`mvdepth average`: a thin wrapper over `mvdepth_cli.checkpoint.average_models`."""
from __future__ import annotations

from pathlib import Path

import click


@click.command("average")
@click.argument("checkpoints", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The averaged model (safetensors).")
def command(checkpoints: tuple[Path, ...], out: Path) -> None:
    """Average the weights of checkpoints of one training run (e.g. its last few) into one model.

    Example: mvdepth average runs/a/checkpoints/iter-002[0-4]*.safetensors --out runs/a/averaged.safetensors
    """
    from ..checkpoint import average_models, save_model
    from ..errors import file_error

    if any(out.resolve() == c.resolve() for c in checkpoints):
        raise file_error(out, "is one of the checkpoints to average: --out would overwrite it; name another file")
    model, settings = average_models(list(checkpoints))
    save_model(out, model, settings)
    click.echo(f"averaged {len(checkpoints)} checkpoints -> {out}")
