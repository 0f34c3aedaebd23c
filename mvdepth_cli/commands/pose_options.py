"""The options that say how a pose file holds its poses, shared by `predict` and `sequence`."""
from __future__ import annotations

from collections.abc import Callable

import click

from ..geometry import POSE_CONVENTIONS, POSE_DIRECTIONS


def pose_options(command: Callable) -> Callable:
    """Add --pose-convention and --pose-direction (passed as pose_convention, pose_direction)."""
    command = click.option("--pose-direction", type=click.Choice(POSE_DIRECTIONS), default="c2w", show_default=True,
                           help="c2w: the poses are camera-to-world (TUM, 7-Scenes, ScanNet); w2c: world-to-camera "
                                "(COLMAP's images.txt), inverted first.")(command)
    return click.option("--pose-convention", type=click.Choice(POSE_CONVENTIONS), default="opencv",
                        show_default=True,
                        help="Camera axes of the poses: opencv (x right, y down, z forward) or opengl (x right, "
                             "y up, z backward: Nerfstudio, Blender, ARKit), turned into OpenCV's first.")(command)
