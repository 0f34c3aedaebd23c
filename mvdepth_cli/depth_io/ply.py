"""PLY point clouds (binary little-endian: MeshLab, Open3D): float32 x y z in metres, with uint8
red green blue when coloured. One layout for a cloud written at once (`write_ply`) and one built
frame by frame with bounded memory (`PlyStream`)."""
from __future__ import annotations

from pathlib import Path
from types import TracebackType

import numpy as np

from ..atomic import StagedFile, atomic_file, write_bytes

_XYZ = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
_RGB = [("red", "u1"), ("green", "u1"), ("blue", "u1")]


def ply_header(n_points: int, colored: bool = True) -> bytes:
    """The header of a binary PLY of `n_points` vertices (x y z float, then red green blue uchar if colored)."""
    props = "".join(f"property {'float' if kind == '<f4' else 'uchar'} {name}\n"
                    for name, kind in _XYZ + (_RGB if colored else []))
    return f"ply\nformat binary_little_endian 1.0\nelement vertex {n_points}\n{props}end_header\n".encode("ascii")


def ply_vertices(points_n3: np.ndarray, colors_n3_u8: np.ndarray | None = None) -> bytes:
    """The vertex records of points (N, 3) m (and colours (N, 3) uint8) as `ply_header` lays them out."""
    points = np.asarray(points_n3, dtype=np.float32).reshape(-1, 3)
    vertices = np.empty(len(points), dtype=_XYZ + (_RGB if colors_n3_u8 is not None else []))
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors_n3_u8 is not None:
        colors = np.asarray(colors_n3_u8, dtype=np.uint8).reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"{len(points)} points but {len(colors)} colours")
        vertices["red"], vertices["green"], vertices["blue"] = colors.T
    return vertices.tobytes()


def write_ply(path: str | Path, points_n3: np.ndarray, colors_n3_u8: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of float32 x y z (and uint8 red green blue), atomically."""
    body = ply_vertices(points_n3, colors_n3_u8)
    write_bytes(path, ply_header(len(np.asarray(points_n3).reshape(-1, 3)), colors_n3_u8 is not None) + body)


class PlyStream:
    """A coloured PLY built frame by frame with bounded memory: the vertices go to a hidden temporary
    file beside `path` (`.NAME.XXXX.tmp`) and `close()` writes header + vertices to `path`
    atomically. Leaving a `with` block by an exception discards everything."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.n_points = 0
        self._vertices = StagedFile(self.path)  # a scratch file: never renamed, removed by close / discard

    def add(self, points_n3: np.ndarray, colors_n3: np.ndarray) -> None:
        """Append points (N, 3) float32 m with colours (N, 3) uint8."""
        data = ply_vertices(points_n3, colors_n3)
        self._vertices.write(data)
        self.n_points += len(data) // 15  # 3 float32 + 3 uint8 a vertex

    def close(self) -> Path:
        """Write the final file (atomically) and remove the temporary vertex file."""
        try:
            self._vertices.file.close()
            with atomic_file(self.path) as out, open(self._vertices.tmp, "rb") as data:
                out.write(ply_header(self.n_points))
                while chunk := data.read(1 << 20):
                    out.write(chunk)
        finally:
            self.discard()
        return self.path

    def discard(self) -> None:
        """Drop what was added; `path` is left as it was."""
        self._vertices.discard()

    def __enter__(self) -> PlyStream:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()
