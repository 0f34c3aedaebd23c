"""`mvdepth export`: a thin wrapper over `mvdepth_cli.export.export_onnx`."""
from __future__ import annotations

from pathlib import Path

import click


@click.command("export")
@click.option("--onnx", "onnx_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The ONNX model to write.")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint (default: the weights shipped for --method network, which the exported graph is).")
def command(onnx_path: Path, weights: Path | None) -> None:
    """Export the network (without the cost volume, which the library builds) to ONNX: inputs
    `reference` (1, 3, H, W) and `cost_volume` (1, D, H, W), output `inverse_depth` (1, 1, H, W), 1/m.

    Example: mvdepth export --onnx mvdepth.onnx
    """
    from ..export import export_onnx

    info = export_onnx(onnx_path, weights)
    s = info.settings
    over = ", its cost volume over local contrast (views.network_cost_images)" if s.cost_images == "contrast" else ""
    click.echo(f"exported the network ({s.n_planes} planes, {s.color_order.upper()} input{over}, traced at "
               f"{info.size[0]}x{info.size[1]}) -> {onnx_path}")
