"""Triangle meshes as binary little-endian PLY (MeshLab, Open3D, Blender): float32 x y z, uint8 red
green blue per vertex, a uchar-counted int32 list of vertex indices per face. `read_mesh_ply` reads
back this layout (what `write_mesh_ply` writes), with errors naming the file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import write_bytes
from ..errors import file_error
from .files import read_file_bytes
from .ply import ply_vertices

_FACE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def mesh_ply_bytes(vertices_n3: np.ndarray, faces_m3: np.ndarray, colors_n3_u8: np.ndarray | None = None) -> bytes:
    """The PLY file of a mesh: vertices (N, 3), faces (M, 3) indices, colours (N, 3) uint8 or None."""
    vertices = np.asarray(vertices_n3, np.float32).reshape(-1, 3)
    faces = np.asarray(faces_m3, np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices outside the {len(vertices)} vertices")
    colored = colors_n3_u8 is not None
    props = "property float x\nproperty float y\nproperty float z\n"
    if colored:
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n{props}"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    records = np.empty(len(faces), _FACE)
    records["n"], records["v"] = 3, faces
    return header + ply_vertices(vertices, colors_n3_u8) + records.tobytes()


def write_mesh_ply(path: str | Path, vertices_n3: np.ndarray, faces_m3: np.ndarray,
                   colors_n3_u8: np.ndarray | None = None) -> Path:
    """Write a mesh as binary PLY, atomically (see `mesh_ply_bytes`)."""
    write_bytes(path, lambda: mesh_ply_bytes(vertices_n3, faces_m3, colors_n3_u8))
    return Path(path)


def read_mesh_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A mesh PLY as `write_mesh_ply` writes it -> (vertices (N, 3) float32, faces (M, 3) int32,
    colours (N, 3) uint8 or None)."""
    path = Path(path)
    data = read_file_bytes(path)
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise file_error(path, "not a PLY file (no 'ply' ... 'end_header' header)")
    lines = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise file_error(path, "not a binary little-endian PLY")
    counts = {parts[1]: int(parts[2]) for parts in (line.split() for line in lines)
              if len(parts) == 3 and parts[0] == "element" and parts[2].isdigit()}
    colored = "property uchar red" in lines
    n, m = counts.get("vertex", 0), counts.get("face", 0)
    vdtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("r", "u1"), ("g", "u1"), ("b", "u1")]
                                                                      if colored else []))
    body = data[end + len(b"end_header\n"):]
    if len(body) != n * vdtype.itemsize + m * _FACE.itemsize:
        raise file_error(path, f"holds {len(body)} bytes of data, not the {n} vertices and {m} triangles its header says")
    verts = np.frombuffer(body, vdtype, n)
    faces = np.frombuffer(body, _FACE, m, offset=n * vdtype.itemsize)
    if m and (np.any(faces["n"] != 3) or faces["v"].min() < 0 or faces["v"].max() >= n):
        raise file_error(path, "has faces that are not triangles of its vertices")
    xyz = np.stack([verts["x"], verts["y"], verts["z"]], 1)
    colors = np.stack([verts["r"], verts["g"], verts["b"]], 1) if colored else None
    return xyz, faces["v"].astype(np.int32), colors
