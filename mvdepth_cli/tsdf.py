"""TSDF fusion of depth maps into a coloured triangle mesh: a dense voxel grid in torch (CPU or GPU,
vectorised over voxels) and scikit-image's marching cubes.

`TSDFVolume(lo_3, shape_3, voxel, trunc)` holds per voxel the truncated signed distance (in units
of `trunc`, +1 in front of the surface, -1 behind), its weight and the mean colour; voxel (i, j, k)
sits at `lo + (i, j, k) * voxel`. `integrate` takes one depth map (KinectFusion's projective update:
each voxel in the frame's view is projected to its pixel, sdf = depth - z, kept where sdf >= -trunc,
averaged with the previous observations by weight); `mesh` runs marching cubes at level 0 over the
cubes whose eight corners were all observed. Lengths are in the poses' units (metres for a
metric sequence). `fuse(frames, voxel, ...)` does both passes: the bounds of all frames' points,
then the integration.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch

from .errors import MvdepthError

MAX_VOXELS = 96_000_000  # 20 bytes a voxel: ~1.9 GB
_CHUNK = 1 << 21  # voxels per vectorised step of `integrate` (bounded temporaries)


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


class TSDFVolume:
    """A dense TSDF grid of `shape` voxels of size `voxel` from corner `lo` (see the module docstring)."""

    def __init__(self, lo: np.ndarray, shape: tuple[int, int, int], voxel: float, trunc: float,
                 device: str | torch.device = "cpu") -> None:
        if voxel <= 0 or trunc <= 0:
            raise MvdepthError(f"voxel ({voxel}) and truncation ({trunc}) must be positive")
        self.lo = np.asarray(lo, np.float64)
        self.shape, self.voxel, self.trunc = tuple(int(n) for n in shape), float(voxel), float(trunc)
        self.device = torch.device(device)
        self.tsdf = torch.ones(self.shape, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros(self.shape, dtype=torch.float32, device=self.device)
        self.color = torch.zeros((*self.shape, 3), dtype=torch.float32, device=self.device)

    def _block(self, frame: DepthFrame, max_depth: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Index range [a, b) of the voxels the frame can update: its points and camera, +- trunc."""
        pts = frame_points(frame, max_depth, stride=2)
        if len(pts) == 0:
            return None
        pts = np.vstack([pts, frame.world_T_cam[:3, 3]])
        a = np.floor((pts.min(0) - self.trunc - self.lo) / self.voxel).astype(int)
        b = np.ceil((pts.max(0) + self.trunc - self.lo) / self.voxel).astype(int) + 1
        a, b = np.maximum(a, 0), np.minimum(b, self.shape)
        return None if np.any(b <= a) else (a, b)

    @torch.no_grad()
    def integrate(self, frame: DepthFrame, max_depth: float = np.inf) -> None:
        """Fuse one depth map (depths over `max_depth` ignored)."""
        block = self._block(frame, max_depth)
        if block is None:
            return
        (a0, a1, a2), (b0, b1, b2) = block
        dev, f32 = self.device, torch.float32
        h, w = frame.depth.shape
        depth = torch.from_numpy(np.nan_to_num(frame.depth, nan=0.0).astype(np.float32)).to(dev).reshape(-1)
        depth = torch.where(depth <= max_depth, depth, torch.zeros((), device=dev))
        inv_depth = torch.where(depth > 0, 1.0 / depth.clamp(min=1e-12), torch.zeros((), device=dev)).reshape(h, w)
        rgb = None if frame.rgb is None else torch.from_numpy(frame.rgb.reshape(-1, 3)).to(dev, f32)
        wpix = None if frame.weight is None else torch.from_numpy(frame.weight.astype(np.float32)).to(dev).reshape(-1)
        cam_T_world = np.linalg.inv(frame.world_T_cam)
        R = torch.from_numpy(cam_T_world[:3, :3]).to(dev, f32)
        t = torch.from_numpy(cam_T_world[:3, 3]).to(dev, f32)
        fx, fy, cx, cy = (float(v) for v in (frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]))
        ny, nz = b1 - a1, b2 - a2
        jk = torch.stack(torch.meshgrid(torch.arange(a1, b1, device=dev), torch.arange(a2, b2, device=dev),
                                        indexing="ij"), -1).reshape(-1, 2).to(f32)
        step = max(1, _CHUNK // (ny * nz))
        for i0 in range(a0, b0, step):
            i1 = min(b0, i0 + step)
            ii = torch.arange(i0, i1, device=dev, dtype=f32)
            idx = torch.cat([ii.repeat_interleave(len(jk))[:, None], jk.repeat(i1 - i0, 1)], 1)
            world = idx * self.voxel + torch.from_numpy(self.lo).to(dev, f32)
            cam = world @ R.T + t
            z = cam[:, 2]
            zs = z.clamp(min=1e-6)
            d, inside = _sample_depth(inv_depth, cam[:, 0] / zs * fx + cx, cam[:, 1] / zs * fy + cy, w, h)
            inside &= z > 1e-6
            pix = _nearest_pixel(cam[:, 0] / zs * fx + cx, cam[:, 1] / zs * fy + cy, w, h)
            sdf = d - z
            upd = inside & (d > 0) & (sdf >= -self.trunc)
            obs_w = upd.to(f32) if wpix is None else torch.where(upd, wpix[pix], torch.zeros((), device=dev))
            upd = upd & (obs_w > 0)
            if not bool(upd.any()):
                continue
            sl = (slice(i0, i1), slice(a1, b1), slice(a2, b2))
            tsdf, weight = self.tsdf[sl].reshape(-1), self.weight[sl].reshape(-1)
            new_w = weight + obs_w
            safe_w = torch.where(upd, new_w, torch.ones((), device=dev))
            obs = (sdf / self.trunc).clamp(max=1.0)
            self.tsdf[sl] = torch.where(upd, (tsdf * weight + obs * obs_w) / safe_w, tsdf).reshape(i1 - i0, ny, nz)
            if rgb is not None:
                color = self.color[sl].reshape(-1, 3)
                mixed = (color * weight[:, None] + rgb[pix] * obs_w[:, None]) / safe_w[:, None]
                self.color[sl] = torch.where(upd[:, None], mixed, color).reshape(i1 - i0, ny, nz, 3)
            self.weight[sl] = torch.where(upd, new_w, weight).reshape(i1 - i0, ny, nz)

    def mesh(self, min_weight: float = 0.0) -> Mesh:
        """Marching cubes at level 0 over the cubes whose 8 corners have weight > `min_weight` ->
        Mesh (vertices in world units, colours of the nearest voxel)."""
        try:
            from skimage.measure import marching_cubes
        except ImportError:
            raise MvdepthError("the mesh needs scikit-image (marching cubes): pip install -e \".[fusion]\"") from None

        tsdf = self.tsdf.cpu().numpy()
        seen = self.weight.cpu().numpy() > min_weight
        cube = seen.copy()  # skimage's mask is read at each cube's first corner: require all eight
        for axis in range(3):
            shifted = np.zeros_like(cube)
            src = [slice(None)] * 3
            dst = [slice(None)] * 3
            src[axis], dst[axis] = slice(1, None), slice(None, -1)
            shifted[tuple(dst)] = cube[tuple(src)]
            cube &= shifted
        if not cube.any() or tsdf[cube].min() > 0 or tsdf[cube].max() < 0:
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))
        verts, faces, _normals, _values = marching_cubes(tsdf, level=0.0, mask=cube, allow_degenerate=False,
                                                         gradient_direction="ascent")
        # skimage reads the mask at one corner of each cube, not all eight: keep only the triangles whose
        # vertices lie on edges between two observed voxels (none interpolated towards an unseen +1)
        shape = np.array(self.shape) - 1
        ends = [np.clip(np.floor(verts).astype(np.int64), 0, shape), np.clip(np.ceil(verts).astype(np.int64), 0, shape)]
        good = seen[tuple(ends[0].T)] & seen[tuple(ends[1].T)]
        faces = faces[good[faces].all(1)]
        used = np.zeros(len(verts), bool)
        used[faces.reshape(-1)] = True
        renumber = np.cumsum(used) - 1
        verts, faces = verts[used], renumber[faces]
        nearest = np.clip(np.round(verts).astype(np.int64), 0, shape)
        colors = self.color.cpu().numpy()[tuple(nearest.T)]
        vertices = (verts * self.voxel + self.lo).astype(np.float32)
        return Mesh(vertices, faces.astype(np.int32), np.clip(np.round(colors), 0, 255).astype(np.uint8))


def fuse(frames: Callable[[], Iterator[DepthFrame]], voxel: float, trunc: float | None = None,
         max_depth: float = 4.0, device: str = "cpu", max_voxels: int = MAX_VOXELS) -> Mesh:
    """TSDF fusion of the views `frames()` yields (called twice: the bounds of their points, then the
    integration) -> Mesh. trunc: the truncation distance (None: 4 voxels); lengths in the poses' units."""
    trunc = 4.0 * voxel if trunc is None else trunc
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for frame in frames():
        pts = frame_points(frame, max_depth)
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    if not np.all(np.isfinite(lo)):
        raise MvdepthError(f"no valid depth up to {max_depth:g} to fuse")
    lo, hi = lo - 2 * trunc, hi + 2 * trunc
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel).astype(int) + 1)
    if (n_voxels := int(np.prod(shape, dtype=np.int64))) > max_voxels:
        size = " x ".join(f"{s:.2f}" for s in hi - lo)
        raise MvdepthError(f"the scene ({size} at voxel {voxel:g}) needs {n_voxels:,} voxels, more than "
                           f"{max_voxels:,}: use a larger voxel or a smaller maximum depth")
    volume = TSDFVolume(lo, shape, voxel, trunc, device)
    for frame in frames():
        volume.integrate(frame, max_depth)
    return volume.mesh()
