"""`sequence`'s options for what users do with the depth next: a fused mesh (`--mesh`, `--voxel`)
and a live view (`--rerun`), with the pieces the command calls (`live_sink`, `write_mesh`)."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import click

from ..errors import MvdepthError


def after_options(command: Callable) -> Callable:
    """Add --mesh, --voxel and --rerun (passed as mesh, voxel, rerun)."""
    command = click.option("--rerun", "rerun", is_flag=False, flag_value="", default=None, metavar="[FILE.rrd]",
                           help="Log each frame as it is done (camera, image, depth, points) through rerun-sdk: to "
                                "FILE.rrd (open it with `rerun FILE.rrd`), or with no file to a running viewer. "
                                "Needs pip install -e \".[rerun]\".")(command)
    command = click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.02, show_default=True,
                           help="--mesh: voxel edge (m).")(command)
    return click.option("--mesh", "mesh", type=click.Path(dir_okay=False, path_type=Path), default=None,
                        help="Also fuse the depth maps into a coloured triangle mesh (PLY) at the end, as "
                             "`mvdepth fuse OUT --mesh FILE` does.")(command)


def check_after_options(n_folders: int, mesh: Path | None, rerun: str | None) -> None:
    """Before any work: one sequence for --mesh / --rerun, and rerun-sdk importable."""
    if n_folders != 1 and (mesh is not None or rerun is not None):
        raise MvdepthError("--mesh and --rerun take one sequence FOLDER (fuse each output folder with mvdepth fuse)")
    if rerun is not None:
        from ..live_view import _rerun

        _rerun()


def live_sink(rerun: str | None) -> Callable | None:
    """run_sequence's `wrap_sink` for --rerun (None without it): the view opens when the frames start."""
    if rerun is None:
        return None
    from ..live_view import RerunView, ViewSink

    return lambda recorder, seq: ViewSink(recorder, RerunView(Path(rerun) if rerun else None), seq)


def write_mesh(out_dir: Path, mesh: Path, voxel: float, min_confidence: float | None, folder: Path,
               open_args: dict) -> str:
    """--mesh: the run's output folder fused (colours from the sequence's own images) -> a line to print."""
    from ..datasets import open_sequence
    from ..fusion import fuse_folder, write_mesh_ply

    seq = open_sequence(folder, **open_args)
    fused = fuse_folder(out_dir, voxel_m=voxel, min_confidence=min_confidence or None, images=seq)
    if len(fused) == 0:
        raise MvdepthError(f"{out_dir}: the fused depth maps hold no surface (try a larger --voxel)")
    write_mesh_ply(mesh, fused)
    return f"mesh: {len(fused.vertices):,} vertices, {len(fused):,} triangles -> {mesh}"
