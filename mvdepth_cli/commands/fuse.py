"""`mvdepth fuse`: a thin wrapper over `mvdepth_cli.fusion.fuse_folder`."""
from __future__ import annotations

import time
from pathlib import Path

import click


@click.command("fuse")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--mesh", "mesh_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The fused mesh (binary PLY with vertex colours).")
@click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.02, show_default=True,
              help="Voxel edge (m).")
@click.option("--trunc", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Truncation distance of the signed distance (m) [default: 4 voxels].")
@click.option("--max-depth", type=click.FloatRange(min=0, min_open=True), default=4.0, show_default=True,
              help="Depths beyond it are left out (m).")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=None,
              help="Leave out pixels whose confidence (S.confidence.png) is below it (0-1).")
@click.option("--min-views", type=click.IntRange(min=1), default=2, show_default=True,
              help="Mesh only voxels observed by at least this many frames (1: every depth map's surface).")
@click.option("--images", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder of the frames' colour images, named by stem (S.png, S.jpg) [default: a grey mesh].")
@click.option("--device", default="cpu", show_default=True, help="Where the voxel grid lives: cpu, cuda or auto.")
def command(out_dir: Path, mesh_path: Path, voxel: float, trunc: float | None, max_depth: float,
            min_confidence: float | None, min_views: int, images: Path | None, device: str) -> None:
    """Fuse the depth maps of an output folder of `mvdepth sequence` (its cameras.json and
    S.invdepth.exr) into one coloured triangle mesh by TSDF fusion and marching cubes.

    Example: mvdepth fuse out/holo --voxel 0.02 --images examples/hololens-000-20/images --mesh holo.ply
    """
    from ..errors import MvdepthError
    from ..fusion import fuse_folder, write_mesh_ply
    from ..predictor import resolve_device

    t0 = time.perf_counter()
    mesh = fuse_folder(out_dir, voxel_m=voxel, trunc_m=trunc, max_depth_m=max_depth, min_confidence=min_confidence,
                       images=images, device=str(resolve_device(device)), min_views=min_views)
    if len(mesh) == 0:
        raise MvdepthError(f"{out_dir}: the fused depth maps hold no surface seen by {min_views} frames (try "
                           "--min-views 1, e.g. for predict's single frame, or a larger --voxel or --max-depth)")
    write_mesh_ply(mesh_path, mesh)
    click.echo(f"fused into {len(mesh.vertices):,} vertices, {len(mesh):,} triangles in "
               f"{time.perf_counter() - t0:.1f} s -> {mesh_path}")
