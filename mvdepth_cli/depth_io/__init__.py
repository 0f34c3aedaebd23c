"""Files in and out: colour images, EXR, 16-bit depth PNG, .npy / PFM depth, previews, PLY point clouds.

One module per kind of file, all re-exported here (`mvdepth_cli.depth_io.read_exr` and the rest):
`images` (colour images), `exr` (OpenEXR), `depth` (depth PNG codes, .npy, PFM, prediction files,
inverse depth <-> depth), `preview` (colour maps, the palette-PNG preview), `ply` (point clouds),
`files` (reading a file whole with clear errors). Every write is atomic (`mvdepth_cli.atomic`: a
hidden temporary file renamed over the output once complete). Read and write errors are
`MvdepthError`s naming the file. Depth is in metres with 0 = invalid; inverse depth in 1/m. Images
are RGB uint8 H x W x 3.
"""
from __future__ import annotations

from .. import atomic as _atomic
from ..atomic import FILE_MODE, atomic_path, write_bytes, write_text
from . import images as _images
from .depth import (DEPTH_PNG_MAX, depth_to_uint16, inverse_to_depth, prediction_kind, read_depth, read_depth_png,
                    read_npy, read_pfm, read_prediction, resize_nearest, write_depth_png, write_npy)
from .exr import read_exr, write_exr
from .images import EXIF_ORIENTATIONS, ConversionWarning, read_rgb, write_png_rgb
from .ply import PlyStream, ply_header, ply_vertices, write_ply
from .preview import colorize, palette_png, preview_levels, robust_range, write_preview_png

__all__ = ["DEPTH_PNG_MAX", "EXIF_ORIENTATIONS", "FILE_MODE", "ConversionWarning", "PlyStream", "atomic_path",
           "colorize", "depth_to_uint16", "inverse_to_depth", "palette_png", "ply_header",
           "ply_vertices", "prediction_kind", "preview_levels", "read_depth", "read_depth_png", "read_exr",
           "read_npy", "read_pfm", "read_prediction", "read_rgb", "resize_nearest", "robust_range", "write_bytes",
           "write_depth_png", "write_exr", "write_npy", "write_ply", "write_png_rgb", "write_preview_png",
           "write_text"]

# The libraries the writers call, as attributes of this module: tests patch them through it
# (`depth_io.cv2.imencode`, `depth_io.tempfile.mkstemp`); a patch of the module reaches every writer.
cv2, tempfile = _images.cv2, _atomic.tempfile
