"""A seeded bank of surface textures (procedural + scikit-image photographs) with mip levels.

Textures are albedo images in [0, 1], TEX_SIZE x TEX_SIZE, sampled with mirrored repeat (seamless
for any image) and bilinear filtering from the mip level that matches the pixel footprint, so
distant surfaces do not alias.
"""
from __future__ import annotations

import colorsys
import importlib

import cv2
import numpy as np
import torch

from mvdepth_cli.errors import MvdepthError

TEX_SIZE = 256
N_LEVELS = 6  # 256 .. 8 texels

# Photographs bundled in the scikit-image wheel (no download). The motorcycle stereo pair is an
# evaluation scene and is deliberately absent.
PHOTO_NAMES = (
    "astronaut", "brick", "camera", "chelsea", "coffee", "coins", "grass", "gravel", "moon",
    "page", "text", "rocket", "hubble_deep_field", "immunohistochemistry", "clock", "colorwheel",
)
CATEGORIES = ("flat", "lowtex", "noise", "stripes", "checkers", "gradient", "text", "photo")


def _value_noise(rng: np.random.Generator, base_cells: int, octaves: int, persistence: float) -> np.ndarray:
    """Fractal value noise (S, S) in [0, 1]: octaves of bicubically upsampled random grids."""
    out = np.zeros((TEX_SIZE, TEX_SIZE), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = min(base_cells * 2**o, TEX_SIZE)
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def _palette(rng: np.random.Generator, contrast: float) -> tuple[np.ndarray, np.ndarray]:
    """Two albedo colours (3,), mostly muted like indoor materials, whose brightness differs by about `contrast`."""
    hue = rng.uniform(0.0, 1.0)
    sat = rng.uniform(0.0, 0.45) if rng.random() < 0.8 else rng.uniform(0.45, 0.9)
    val = rng.uniform(0.2, 0.9)
    base = np.array(colorsys.hsv_to_rgb(hue, sat, val))
    val2 = np.clip(val + rng.choice([-1.0, 1.0]) * contrast, 0.03, 1.0)
    other = np.array(colorsys.hsv_to_rgb((hue + rng.normal(0, 0.05)) % 1.0, np.clip(sat + rng.normal(0, 0.1), 0, 1), val2))
    return np.clip(base, 0.02, 0.98).astype(np.float32), np.clip(other, 0.02, 0.98).astype(np.float32)


def _colourize(g_hw: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    return c0[None, None] + g_hw[..., None] * (c1 - c0)[None, None]


def _coords(rng: np.random.Generator) -> np.ndarray:
    """Pixel coordinate along a random direction (S, S), in texels."""
    y, x = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
    a = rng.uniform(0, np.pi)
    return x * np.cos(a) + y * np.sin(a)


def _procedural(rng: np.random.Generator, kind: str) -> np.ndarray:
    """One procedural texture of the given category, (S, S, 3) float32 in [0, 1]."""
    S = TEX_SIZE
    if kind == "flat":
        c0, c1 = _palette(rng, rng.uniform(0.01, 0.04))
        g = _value_noise(rng, int(rng.integers(2, 8)), 4, 0.6)
    elif kind == "lowtex":
        c0, c1 = _palette(rng, rng.uniform(0.04, 0.12))
        g = _value_noise(rng, int(rng.integers(4, 32)), 5, rng.uniform(0.4, 0.7))
    elif kind == "noise":
        c0, c1 = _palette(rng, rng.uniform(0.2, 0.7))
        g = _value_noise(rng, int(rng.integers(2, 48)), int(rng.integers(2, 6)), rng.uniform(0.35, 0.8))
    elif kind == "stripes":
        c0, c1 = _palette(rng, rng.uniform(0.1, 0.6))
        period = rng.uniform(6, 64)
        s = np.sin(2 * np.pi * _coords(rng) / period)
        g = 1.0 / (1.0 + np.exp(-s * rng.uniform(1.0, 12.0)))
        g = 0.85 * g + 0.15 * _value_noise(rng, 16, 3, 0.5)
    elif kind == "checkers":
        c0, c1 = _palette(rng, rng.uniform(0.15, 0.7))
        p = int(rng.choice([8, 16, 32, 64]))
        y, x = np.mgrid[0:S, 0:S]
        g = ((x // p + y // p) % 2).astype(np.float32)
        g = cv2.GaussianBlur(g, (0, 0), rng.uniform(0.3, 1.2))
    elif kind == "gradient":
        c0, c1 = _palette(rng, rng.uniform(0.1, 0.5))
        g = _coords(rng)
        g = (g - g.min()) / (g.max() - g.min())
        g = 0.9 * g + 0.1 * _value_noise(rng, 8, 3, 0.5)
    elif kind == "text":
        c1, c0 = _palette(rng, rng.uniform(0.3, 0.8))  # background c0 light or dark, marks c1
        g = np.zeros((S, S), np.float32)
        pitch = int(rng.integers(8, 24))
        for top in range(int(rng.integers(1, pitch)), S - pitch, pitch):
            x = int(rng.integers(0, 12))
            hgt = max(2, int(pitch * rng.uniform(0.4, 0.7)))
            while x < S - 4:
                w = int(rng.integers(3, 5 * pitch))
                if rng.random() < 0.85:
                    g[top:top + hgt, x:min(x + w, S)] = 1.0
                x += w + int(rng.integers(2, pitch))
        g = cv2.GaussianBlur(g, (0, 0), 0.7)
    else:
        raise ValueError(f"unknown procedural texture kind {kind}")
    return np.clip(_colourize(g.astype(np.float32), c0, c1), 0.0, 1.0)


def _photo(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """A random square crop of a photograph resized to (S, S, 3) float32; grey images get a tint."""
    img = image.astype(np.float32) / 255.0
    if img.ndim == 2:
        tint = rng.uniform(0.6, 1.0, 3).astype(np.float32)
        img = img[..., None] * tint[None, None]
    img = img[..., :3]
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.4, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = img[y0:y0 + side, x0:x0 + side]
    return cv2.resize(crop, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_AREA)


NEEDS_SKIMAGE = ('generated scenes (--synthetic) take their photographs from scikit-image, which is not '
                 'installed: pip install "mvdepth[train]" (or pip install scikit-image)')


def check_photos_available() -> None:
    """Raise `MvdepthError(NEEDS_SKIMAGE)` where scikit-image (the `train` extra) cannot be imported:
    called before a run starts, so that no data-loading worker ends in a traceback."""
    try:
        importlib.import_module("skimage.data")  # training-only dependency (the `train` extra)
    except ImportError:
        raise MvdepthError(NEEDS_SKIMAGE) from None


def _load_photos() -> list[np.ndarray]:
    check_photos_available()
    import skimage.data  # noqa: PLC0415

    return [np.asarray(getattr(skimage.data, name)()) for name in PHOTO_NAMES]


class TextureBank:
    """Textures with mip levels in one flat texel buffer (3, M) float32 in [0, 1] on `device`.

    `ids[category]` lists the texture indices of each category in CATEGORIES.
    """

    def __init__(self, seed: int = 0, device: str | torch.device = "cpu", n_per_kind: int = 6) -> None:
        rng = np.random.default_rng(seed)
        images: list[np.ndarray] = []
        self.ids: dict[str, list[int]] = {c: [] for c in CATEGORIES}
        for kind in CATEGORIES[:-1]:
            for _ in range(n_per_kind):
                self.ids[kind].append(len(images))
                images.append(_procedural(rng, kind))
        for photo in _load_photos():
            for _ in range(2):
                self.ids["photo"].append(len(images))
                images.append(_photo(rng, photo))
        self.n = len(images)
        levels, offsets, off = [], [], 0
        for lvl in range(N_LEVELS):
            size = TEX_SIZE >> lvl
            if lvl > 0:
                images = [cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in images]
            stack = np.stack(images).reshape(-1, 3)
            levels.append(np.clip(stack * 255.0 + 0.5, 0, 255).astype(np.uint8))
            offsets.append(off)
            off += stack.shape[0]
        self.device = torch.device(device)
        # float32 planes: gathering floats is cheaper than gathering bytes and converting them
        self.texels_3m = torch.from_numpy(np.ascontiguousarray(np.concatenate(levels).T)).to(self.device, torch.float32) / 255.0
        if off >= 2**24:
            raise ValueError(f"{off} texels do not fit float32 index arithmetic; use fewer textures")
        self.level_offset_l = torch.tensor(offsets, dtype=torch.float32, device=self.device)
        self.level_size_l = torch.tensor([TEX_SIZE >> lvl for lvl in range(N_LEVELS)], dtype=torch.float32, device=self.device)

    def sample(self, tex_n: torch.Tensor, s_n: torch.Tensor, t_n: torch.Tensor, lod_n: torch.Tensor) -> torch.Tensor:
        """Bilinear, mirrored-repeat lookup: texture ids (N,), coords (s, t) in tiles (N,), lod (N,) -> rgb (3, N) in [0, 1].

        One tile is one copy of the texture (s along its columns, t along its rows); lod is log2 of
        level-0 texels per sample.
        """
        # Texel indices are computed in float32 (exact below 2**24 texels) and gathered as int32.
        lvl_n = torch.clamp(torch.round(lod_n), 0, N_LEVELS - 1).to(torch.int64)
        size_f = self.level_size_l.index_select(0, lvl_n)
        base_f = torch.addcmul(self.level_offset_l.index_select(0, lvl_n), tex_n.to(s_n.dtype), size_f * size_f)
        top = size_f - 1.0
        taps, fracs = [], []
        for c in (s_n, t_n):
            # Mirrored repeat folds coordinates into [0, 1]; bilinear taps beyond the edge are
            # clamped, which is exactly the mirrored neighbour at the fold.
            m = torch.remainder(c, 2.0)
            m = torch.where(m > 1.0, 2.0 - m, m)
            x = m * size_f - 0.5
            x0 = torch.floor(x)
            fracs.append(x - x0)
            taps.append((torch.minimum(x0.clamp_min(0.0), top), torch.minimum((x0 + 1.0).clamp_min_(0.0), top)))
        (x0, x1), (y0, y1) = taps
        row0, row1 = torch.addcmul(base_f, y0, size_f), torch.addcmul(base_f, y1, size_f)
        idx = torch.stack([row0 + x0, row0 + x1, row1 + x0, row1 + x1]).view(-1).to(torch.int32)
        tex = torch.stack([plane.index_select(0, idx) for plane in self.texels_3m]).view(3, 4, -1)
        fx, fy = fracs
        upper = torch.lerp(tex[:, 0], tex[:, 1], fx)
        lower = torch.lerp(tex[:, 2], tex[:, 3], fx)
        return torch.lerp(upper, lower, fy)
