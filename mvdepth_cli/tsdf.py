"""TSDF fusion of depth maps into a coloured triangle mesh: a sparse grid of voxel blocks in torch
(CPU or GPU, vectorised over voxels) and scikit-image's marching cubes.

Voxel (i, j, k) (integers) sits at (i, j, k) * voxel; voxels are kept in blocks of 8^3, and only the
blocks within the truncation distance of some frame's surface points exist (as Open3D's
VoxelBlockGrid): memory and time grow with the surface, not with the scene's bounding box.
`TSDFVolume(voxel, trunc)`: `allocate(frame)` adds the blocks near a frame's points;
`integrate(frame)` is KinectFusion's projective update of the frame's blocks (each voxel projected
to its pixel, sdf = depth - z, kept where sdf >= -trunc, stored over trunc, clamped to 1 in front,
averaged with earlier observations by weight, colours likewise); `mesh()` runs marching cubes at
level 0 and keeps the triangles whose vertices lie between two observed voxels. Lengths are in the
poses' units (metres for a metric sequence). `fuse(frames, voxel, ...)` does both passes.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch

from .errors import MvdepthError

MAX_VOXELS = 64_000_000  # 20 bytes a voxel stored (1.3 GB), 5 a voxel of the bounding box while meshing
BLOCK = 8  # voxels along a block's edge
_CHUNK = 1 << 20  # voxels per vectorised step of `integrate` (bounded temporaries)
_OFF, _BITS = 1 << 20, 21  # block coordinates packed into one int64 key: 21 bits an axis, offset to be positive
_LOCAL = torch.stack(torch.meshgrid(*[torch.arange(BLOCK)] * 3, indexing="ij"), -1).reshape(-1, 3)  # (512, 3)


@dataclass
class Mesh:
    """A triangle mesh: vertices (N, 3) float32, faces (M, 3) int32 indices into them, colours
    (N, 3) uint8 RGB or None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.faces)


@dataclass
class DepthFrame:
    """One view to fuse: depth (H, W) float32 in the poses' units (0 / NaN = invalid), K (3, 3) at
    that size, world_T_cam (4, 4) camera-to-world (OpenCV axes), rgb (H, W, 3) uint8 or None, and
    weight (H, W) float32 per-pixel weight (a confidence; None = 1)."""

    depth: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray
    rgb: np.ndarray | None = None
    weight: np.ndarray | None = None


def frame_points(frame: DepthFrame, max_depth: float, stride: int = 4) -> np.ndarray:
    """World points (N, 3) of every `stride`-th pixel with a valid depth up to `max_depth`."""
    depth = np.nan_to_num(frame.depth[::stride, ::stride], nan=0.0)
    v, u = np.nonzero((depth > 0) & (depth <= max_depth))
    z = depth[v, u].astype(np.float64)
    K = frame.K
    x = ((u * stride) - K[0, 2]) / K[0, 0] * z
    y = ((v * stride) - K[1, 2]) / K[1, 1] * z
    T = frame.world_T_cam
    return np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]


def _nearest_pixel(u: torch.Tensor, v: torch.Tensor, w: int, h: int) -> torch.Tensor:
    """Flat index of the pixel nearest to (u, v) (clamped into the image)."""
    return (torch.round(v).clamp(0, h - 1) * w + torch.round(u).clamp(0, w - 1)).long()


def _sample_depth(inv_hw: torch.Tensor, u: torch.Tensor, v: torch.Tensor, w: int, h: int,
                  edge: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth at sub-pixel (u, v) -> (depth, inside the image). Inverse depth is interpolated
    bilinearly (exact on a plane: no steps at grazing angles) where the four pixels are valid and
    within `edge` of each other; at depth edges and beside invalid pixels, the nearest pixel's."""
    inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    flat = inv_hw.reshape(-1)
    nearest = flat[_nearest_pixel(u, v, w, h)]
    x0 = torch.floor(u).clamp(0, max(w - 2, 0))
    y0 = torch.floor(v).clamp(0, max(h - 2, 0))
    fx, fy = (u - x0).clamp(0, 1), (v - y0).clamp(0, 1)
    i00 = (y0 * w + x0).long()
    c = torch.stack([flat[i00], flat[(i00 + 1).clamp(max=flat.numel() - 1)], flat[(i00 + w).clamp(max=flat.numel() - 1)],
                     flat[(i00 + w + 1).clamp(max=flat.numel() - 1)]])
    lo, hi = c.min(0).values, c.max(0).values
    smooth = (lo > 0) & (hi <= lo * (1 + edge))
    bilinear = (c[0] * (1 - fx) + c[1] * fx) * (1 - fy) + (c[2] * (1 - fx) + c[3] * fx) * fy
    inv = torch.where(smooth, bilinear, nearest)
    depth = torch.where(inv > 0, 1.0 / inv.clamp(min=1e-12), torch.zeros((), device=inv.device))
    return depth, inside


def _keys(blocks_n3: torch.Tensor) -> torch.Tensor:
    """int64 keys of integer block coordinates (N, 3) (sortable, unique per block)."""
    b = blocks_n3.long() + _OFF
    return (b[:, 0] << (2 * _BITS)) | (b[:, 1] << _BITS) | b[:, 2]


def _unkey(keys: torch.Tensor) -> torch.Tensor:
    mask = (1 << _BITS) - 1
    return torch.stack([keys >> (2 * _BITS), (keys >> _BITS) & mask, keys & mask], 1) - _OFF


class TSDFVolume:
    """A sparse TSDF of voxel blocks (see the module docstring). Per stored voxel: tsdf (in units of
    trunc), weight, mean colour (float RGB)."""

    def __init__(self, voxel: float, trunc: float, device: str | torch.device = "cpu",
                 max_voxels: int = MAX_VOXELS) -> None:
        if not (voxel > 0 and trunc > 0):
            raise MvdepthError(f"voxel ({voxel}) and truncation ({trunc}) must be positive")
        self.voxel, self.trunc, self.max_voxels = float(voxel), float(trunc), int(max_voxels)
        self.device = torch.device(device)
        self.keys = torch.zeros(0, dtype=torch.long, device=self.device)  # sorted block keys
        self.tsdf = torch.ones((0, BLOCK ** 3), dtype=torch.float32, device=self.device)
        self.weight = torch.zeros((0, BLOCK ** 3), dtype=torch.float32, device=self.device)
        self.color = torch.zeros((0, BLOCK ** 3, 3), dtype=torch.float32, device=self.device)

    def frame_blocks(self, frame: DepthFrame, max_depth: float) -> torch.Tensor:
        """Sorted keys of the blocks that hold voxels within trunc (per axis) of the frame's points
        (every 4th pixel's: at 2 m and 500 px focal length, 16 mm apart): those of the cube of half-size trunc around each point, found by samples
        of that cube no farther apart than a block."""
        pts = torch.from_numpy(frame_points(frame, max_depth, stride=4)).to(self.device, torch.float32)
        if len(pts) == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        size = self.voxel * BLOCK
        steps = torch.linspace(-self.trunc, self.trunc, int(np.ceil(2 * self.trunc / size)) + 1, device=self.device)
        offsets = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
        return torch.unique(_keys(torch.floor((pts[:, None] + offsets[None]) / size).reshape(-1, 3)))

    def allocate(self, keys: torch.Tensor) -> None:
        """Add the blocks of `keys` not stored yet (tsdf 1, weight 0)."""
        merged = torch.unique(torch.cat([self.keys, keys]))
        if (n_voxels := len(merged) * BLOCK ** 3) > self.max_voxels:
            raise MvdepthError(f"the surfaces need {n_voxels:,} voxels of {self.voxel:g}, more than {self.max_voxels:,}: "
                               "use a larger voxel or a smaller maximum depth")
        if len(merged) == len(self.keys):
            return
        slot = torch.searchsorted(merged, self.keys)
        n, dev = len(merged), self.device
        tsdf, weight = torch.ones((n, BLOCK ** 3), device=dev), torch.zeros((n, BLOCK ** 3), device=dev)
        color = torch.zeros((n, BLOCK ** 3, 3), device=dev)
        tsdf[slot], weight[slot], color[slot] = self.tsdf, self.weight, self.color
        self.keys, self.tsdf, self.weight, self.color = merged, tsdf, weight, color

    @torch.no_grad()
    def integrate(self, frame: DepthFrame, max_depth: float = np.inf, keys: torch.Tensor | None = None) -> None:
        """Fuse one depth map (depths over `max_depth` ignored) into its blocks (allocated if needed)."""
        keys = self.frame_blocks(frame, max_depth) if keys is None else keys
        if len(keys) == 0:
            return
        self.allocate(keys)
        dev, f32 = self.device, torch.float32
        h, w = frame.depth.shape
        depth = torch.from_numpy(np.nan_to_num(frame.depth, nan=0.0).astype(np.float32)).to(dev)
        depth = torch.where(depth <= max_depth, depth, torch.zeros((), device=dev))
        inv_depth = torch.where(depth > 0, 1.0 / depth.clamp(min=1e-12), torch.zeros((), device=dev))
        rgb = None if frame.rgb is None else torch.from_numpy(frame.rgb.reshape(-1, 3)).to(dev, f32)
        wpix = None if frame.weight is None else torch.from_numpy(frame.weight.astype(np.float32)).to(dev).reshape(-1)
        cam_T_world = np.linalg.inv(frame.world_T_cam)
        R = torch.from_numpy(cam_T_world[:3, :3]).to(dev, f32)
        t = torch.from_numpy(cam_T_world[:3, 3]).to(dev, f32)
        fx, fy, cx, cy = (float(v) for v in (frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]))
        slots = torch.searchsorted(self.keys, keys)
        local = _LOCAL.to(dev)
        per_chunk = max(1, _CHUNK // BLOCK ** 3)
        for s0 in range(0, len(slots), per_chunk):
            slot = slots[s0:s0 + per_chunk]
            ijk = (_unkey(self.keys[slot])[:, None] * BLOCK + local[None]).reshape(-1, 3)
            cam = (ijk.to(f32) * self.voxel) @ R.T + t
            z = cam[:, 2]
            zs = z.clamp(min=1e-6)
            u, v = cam[:, 0] / zs * fx + cx, cam[:, 1] / zs * fy + cy
            d, inside = _sample_depth(inv_depth, u, v, w, h)
            sdf = d - z
            upd = inside & (z > 1e-6) & (d > 0) & (sdf >= -self.trunc)
            obs_w = upd.to(f32) if wpix is None else torch.where(upd, wpix[_nearest_pixel(u, v, w, h)],
                                                                  torch.zeros((), device=dev))
            upd &= obs_w > 0
            if not bool(upd.any()):
                continue
            shape = (len(slot), BLOCK ** 3)
            tsdf, weight = self.tsdf[slot].reshape(-1), self.weight[slot].reshape(-1)
            new_w = weight + obs_w
            safe_w = torch.where(upd, new_w, torch.ones((), device=dev))
            obs = (sdf / self.trunc).clamp(max=1.0)
            self.tsdf[slot] = torch.where(upd, (tsdf * weight + obs * obs_w) / safe_w, tsdf).reshape(shape)
            if rgb is not None:
                color = self.color[slot].reshape(-1, 3)
                mixed = (color * weight[:, None] + rgb[_nearest_pixel(u, v, w, h)] * obs_w[:, None]) / safe_w[:, None]
                self.color[slot] = torch.where(upd[:, None], mixed, color).reshape(*shape, 3)
            self.weight[slot] = torch.where(upd, new_w, weight).reshape(shape)

    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        """The stored blocks' coordinates and their bounding box's first block; refuses a box too
        large to mesh (before any integration, from `fuse`)."""
        blocks = _unkey(self.keys).cpu().numpy()
        lo = blocks.min(0)
        dims = (blocks.max(0) - lo + 1) * BLOCK
        if (n_voxels := int(np.prod(dims, dtype=np.int64))) > 4 * self.max_voxels:
            raise MvdepthError(f"the surfaces' bounding box holds {n_voxels:,} voxels of {self.voxel:g}, more than "
                               f"{4 * self.max_voxels:,}: use a larger voxel or a smaller maximum depth")
        return blocks, lo

    def _dense(self, min_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stored blocks in their bounding box -> (tsdf, observed (weight > min_weight), first voxel's ijk)."""
        blocks, lo = self._box()
        dims = (blocks.max(0) - lo + 1) * BLOCK
        tsdf, seen = np.ones(dims, np.float32), np.zeros(dims, bool)
        at = (blocks - lo) * BLOCK
        local = _LOCAL.numpy()
        ijk = (at[:, None] + local[None]).reshape(-1, 3)
        tsdf[tuple(ijk.T)] = self.tsdf.cpu().numpy().reshape(-1)
        seen[tuple(ijk.T)] = self.weight.cpu().numpy().reshape(-1) > min_weight
        return tsdf, seen, lo * BLOCK

    def mesh(self, min_weight: float = 0.0) -> Mesh:
        """Marching cubes at level 0 -> Mesh (vertices in world units, colours of the nearest voxel),
        only triangles between voxels of weight over `min_weight` (observed by more frames than it)."""
        try:
            from skimage.measure import marching_cubes
        except ImportError:
            raise MvdepthError("the mesh needs scikit-image (marching cubes): pip install -e \".[fusion]\"") from None
        empty = Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))
        if len(self.keys) == 0:
            return empty
        tsdf, seen, origin = self._dense(min_weight)
        if not seen.any() or tsdf[seen].min() > 0 or tsdf[seen].max() < 0:
            return empty
        verts, faces, _normals, _values = marching_cubes(tsdf, level=0.0, mask=seen, allow_degenerate=False,
                                                         gradient_direction="ascent")
        # skimage reads the mask at one corner of each cube, not all eight: keep only the triangles whose
        # vertices lie on edges between two observed voxels (none interpolated towards an unseen +1)
        top = np.array(seen.shape) - 1
        ends = [np.clip(np.floor(verts).astype(np.int64), 0, top), np.clip(np.ceil(verts).astype(np.int64), 0, top)]
        good = seen[tuple(ends[0].T)] & seen[tuple(ends[1].T)]
        faces = faces[good[faces].all(1)]
        used = np.zeros(len(verts), bool)
        used[faces.reshape(-1)] = True
        verts, faces = verts[used], (np.cumsum(used) - 1)[faces]
        if len(faces) == 0:
            return empty
        nearest = torch.from_numpy(np.round(verts).astype(np.int64) + origin)
        slot = torch.searchsorted(self.keys.cpu(), _keys(torch.div(nearest, BLOCK, rounding_mode="floor")))
        slot = slot.clamp(max=len(self.keys) - 1)
        lijk = nearest % BLOCK
        colors = self.color.cpu()[slot, (lijk[:, 0] * BLOCK + lijk[:, 1]) * BLOCK + lijk[:, 2]].numpy()
        vertices = ((verts + origin) * self.voxel).astype(np.float32)
        return Mesh(vertices, faces.astype(np.int32), np.clip(np.round(colors), 0, 255).astype(np.uint8))


def fuse(frames: Callable[[], Iterator[DepthFrame]], voxel: float, trunc: float | None = None,
         max_depth: float = 4.0, device: str = "cpu", max_voxels: int = MAX_VOXELS, min_views: int = 2) -> Mesh:
    """TSDF fusion of the views `frames()` yields (called twice: the blocks near all frames' points
    are allocated first, then the frames integrated) -> Mesh. trunc: the truncation distance (None:
    4 voxels); lengths in the poses' units. min_views: a voxel is meshed where at least this many
    frames observed it (their total weight, with per-pixel weights): 2 drops most of what one
    frame's errors alone put there."""
    trunc = 4.0 * voxel if trunc is None else trunc
    volume = TSDFVolume(voxel, trunc, device, max_voxels)
    blocks = [volume.frame_blocks(frame, max_depth) for frame in frames()]
    volume.allocate(torch.cat(blocks))
    if len(volume.keys) == 0:
        raise MvdepthError(f"no valid depth up to {max_depth:g} to fuse")
    volume._box()  # a box too large to mesh is refused before the work
    for frame, keys in zip(frames(), blocks):
        volume.integrate(frame, max_depth, keys)
    return volume.mesh(min_weight=min_views - 1)
