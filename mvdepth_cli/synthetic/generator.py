"""SceneGenerator: seeded posed RGB-D training samples (reference + measurement frames)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mvdepth_cli.synthetic.cameras import MAX_DEPTH_M, MIN_DEPTH_M, measurement_poses, random_intrinsics, reference_pose
from mvdepth_cli.synthetic.render import cast, make_rays
from mvdepth_cli.synthetic.shading import SceneTensors, shade
from mvdepth_cli.synthetic.scenes import Scene, add_gloss, open_scene, room_scene
from mvdepth_cli.synthetic.textures import TextureBank

OPEN_SCENE_SHARE = 0.15
PROBE_W, PROBE_H = 32, 24
GLOSS_STREAM = 0x61055  # the second key of the gloss draws' generator (seed, GLOSS_STREAM)
MOTION_STREAM = 0x5E4C  # and of the motion blur and compression draws' (seed, MOTION_STREAM)
# handheld capture (`motion_px`, `jpeg`): streaks of up to this many pixels per 320 pixels of image
# width and JPEG of a quality in this range; a plausible range for a camera carried at walking
# pace, not fitted to any data set
HANDHELD_MOTION_PX = 4.0
HANDHELD_JPEG = (70, 95)


@dataclass
class SyntheticSample:
    """One training sample; all images H x W share K; poses camera-to-world (m)."""

    ref_rgb: np.ndarray  # uint8 (H, W, 3) RGB
    meas_rgbs: list[np.ndarray]  # uint8 (H, W, 3) each
    K: np.ndarray  # (3, 3) float64
    world_T_ref: np.ndarray  # (4, 4)
    world_T_meas: list[np.ndarray]
    depth_m: np.ndarray  # float32 (H, W), along the reference optical axis; 0 = invalid
    meas_depth_m: list[np.ndarray] = field(default_factory=list)  # same for each measurement frame, when asked for


@dataclass
class _Photometric:
    """Per-frame camera response: gain (3,) = exposure x white balance, blur sigma (px), noise (0..1 units)."""

    gain_3: np.ndarray
    blur_px: float
    read_noise: float
    shot_noise: float
    target_mean: float  # mean image level the auto exposure aims for (sample-level)
    motion_k: np.ndarray | None = None  # (k, k) float32 streak kernel of the motion during the exposure, sum 1
    jpeg_quality: int | None = None  # the frame stored as JPEG of this quality (and read back)


class SceneGenerator:
    """Procedural rooms / open scenes, ray-cast in torch, with handheld-like camera paths.

    `n_meas` = (min, max) measurement frames per sample. `supersample` = rays per pixel side (colour
    is the box average; depth is always cast at the pixel centre); 1 by default because textures
    are mip-mapped by footprint already and 2 costs about 4x (see benchmarks/synthetic_speed.py).
    `meas_depth` also returns the measurement frames' depth maps. `clean` renders the same scenes
    and cameras (same seeds) without sensor noise, blur, vignetting or exposure change between frames:
    the photometry classical matching is at its best on. `sensor` in (0, 1) scales those effects
    (noise sigmas, blur sigma, vignetting, the between-frame gain ratios in log) for photometry
    between the two; 1 = ordinary, and `clean` wins over it. `baseline_scale` multiplies the
    measurement frames' baselines (3: a wide-baseline rig, several pixels of image motion between
    neighbouring planes, as in stereo benchmarks). `gloss` in [0, 1] makes about that share of the
    surfaces glossy (`scenes.add_gloss`: view-dependent reflections of the lights and of bright
    environment lobes), drawn from a second generator of the seed, so that everything else stays the
    seed's sample; 0 (the default) renders matte surfaces only, as before. `motion_px` > 0 gives every
    frame a straight motion streak of length uniform in [0, motion_px] pixels (at this image size) in
    a direction of its own, as a handheld camera's frames have (each frame differently blurred), and
    `jpeg` = (lowest, highest) quality stores every frame as JPEG of a quality drawn in that range;
    both are drawn from a third generator of the seed, are applied by `sensor` as it is (not scaled)
    and not at all by `clean`. The texture bank is built once from
    `texture_seed`; a sample depends only on (seed, settings, device).
    """

    def __init__(
        self, height: int = 256, width: int = 320, n_meas: tuple[int, int] = (1, 2), device: str = "cpu",
        supersample: int = 1, texture_seed: int = 0, meas_depth: bool = False, clean: bool = False,
        sensor: float = 1.0, baseline_scale: float = 1.0, gloss: float = 0.0, motion_px: float = 0.0,
        jpeg: tuple[int, int] | None = None,
    ) -> None:
        if not (1 <= n_meas[0] <= n_meas[1]):
            raise ValueError(f"n_meas must be (min, max) with 1 <= min <= max, got {n_meas}")
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        if not 0.0 <= sensor <= 1.0:
            raise ValueError(f"sensor must be in [0, 1], got {sensor}")
        if not (np.isfinite(baseline_scale) and baseline_scale > 0):
            raise ValueError(f"baseline_scale must be finite and > 0, got {baseline_scale}")
        if not 0.0 <= gloss <= 1.0:
            raise ValueError(f"gloss must be in [0, 1], got {gloss}")
        if not (np.isfinite(motion_px) and 0.0 <= motion_px <= 64.0):
            raise ValueError(f"motion_px must be in [0, 64] pixels, got {motion_px}")
        if jpeg is not None and not (1 <= jpeg[0] <= jpeg[1] <= 100):
            raise ValueError(f"jpeg must be (lowest, highest) quality with 1 <= lowest <= highest <= 100, got {jpeg}")
        self.gloss = float(gloss)
        self.motion_px, self.jpeg = float(motion_px), jpeg
        self.height, self.width, self.n_meas = height, width, n_meas
        self.device = torch.device(device)
        self.supersample = supersample
        self.meas_depth = meas_depth
        self.clean = clean
        self.sensor = sensor
        self.baseline_scale = float(baseline_scale)
        self.bank = TextureBank(seed=texture_seed, device=self.device)
        yy = (torch.arange(height, dtype=torch.float32, device=self.device) - (height - 1) / 2) / (height / 2)
        xx = (torch.arange(width, dtype=torch.float32, device=self.device) - (width - 1) / 2) / (width / 2)
        self._r2_hw = (yy[:, None] ** 2 + xx[None, :] ** 2) / 2.0  # squared radius, 1 at the corners

    def scene(self, rng: np.random.Generator) -> Scene:
        """A random room, or (OPEN_SCENE_SHARE of the time) an open scene."""
        return open_scene(rng, self.bank) if rng.random() < OPEN_SCENE_SHARE else room_scene(rng, self.bank)

    def sample(self, seed: int) -> SyntheticSample:
        """Deterministic in `seed` (for a given device)."""
        return self.sample_and_scene(seed)[0]

    def sample_and_scene(self, seed: int) -> tuple[SyntheticSample, Scene]:
        """The sample of `seed` and the scene it shows."""
        rng = np.random.default_rng(seed)
        scene = self.scene(rng)
        H, W, s = self.height, self.width, self.supersample
        K = random_intrinsics(rng, H, W)
        K_probe = _scaled_K(K, PROBE_W / W, PROBE_H / H)
        rays_probe = make_rays(K_probe, PROBE_H, PROBE_W, self.device)

        def probe(world_T_cam: np.ndarray) -> np.ndarray:
            t, key = cast(scene, rays_probe, world_T_cam)
            return _valid_depth(t, key).cpu().numpy()

        world_T_ref, med = reference_pose(rng, scene, probe)
        n = int(rng.integers(self.n_meas[0], self.n_meas[1] + 1))
        world_T_meas = measurement_poses(rng, scene, world_T_ref, med, n, self.baseline_scale)
        photo = _camera_response(rng, n + 1)
        vignette = float(rng.uniform(0.0, 0.45))
        if self.clean:  # drawn all the same, so that the scene and cameras stay those of the seed
            photo = [replace(p, gain_3=photo[0].gain_3, blur_px=0.0, read_noise=0.0, shot_noise=0.0) for p in photo]
            vignette = 0.0
        elif self.sensor < 1.0:
            photo = [_weakened(p, photo[0].gain_3, self.sensor) for p in photo]
            vignette *= self.sensor
        if not self.clean and (self.motion_px > 0 or self.jpeg is not None):
            photo = _handheld(photo, np.random.default_rng([int(seed), MOTION_STREAM]), self.motion_px, self.jpeg)

        if self.gloss > 0:
            add_gloss(scene, np.random.default_rng([int(seed), GLOSS_STREAM]), self.gloss)
        st = SceneTensors.from_scene(scene, self.device)
        K_ss = _supersampled_K(K, s)
        rays_ss = make_rays(K_ss, H * s, W * s, self.device)
        rays_px = rays_ss if s == 1 else make_rays(K, H, W, self.device)
        gen = torch.Generator(device=self.device).manual_seed(int(seed) & 0xFFFF_FFFF_FFFF)
        rgbs, depths = [], []
        auto_exposure = 1.0
        for i, pose in enumerate([world_T_ref] + world_T_meas):
            t, key = cast(scene, rays_ss, pose)
            radiance = shade(scene, st, self.bank, rays_ss, pose, t, key)
            if s > 1:
                radiance = F.avg_pool2d(radiance[None], s)[0]
            if i == 0:  # the camera meters on the reference view; later frames keep it (plus drift)
                auto_exposure = photo[0].target_mean / max(float(radiance.mean()), 1e-3)
            rgbs.append(_expose(radiance, auto_exposure, photo[i], 1.0 - vignette * self._r2_hw, gen))
            if i == 0 or self.meas_depth:
                if s > 1:
                    t, key = cast(scene, rays_px, pose)
                depths.append(_valid_depth(t, key).cpu().numpy())
        sample = SyntheticSample(
            ref_rgb=rgbs[0], meas_rgbs=rgbs[1:], K=K, world_T_ref=world_T_ref, world_T_meas=world_T_meas,
            depth_m=depths[0], meas_depth_m=depths[1:],
        )
        return sample, scene


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera sampled on a coarser grid, pixel centres aligned."""
    K2 = K.copy()
    K2[0, 0], K2[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 1], K2[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return K2


def _supersampled_K(K: np.ndarray, s: int) -> np.ndarray:
    """K on an s-times finer grid whose s x s blocks average to the pixels of K."""
    return _scaled_K(K, float(s), float(s))


def _valid_depth(t_hw: torch.Tensor, key_hw: torch.Tensor) -> torch.Tensor:
    """float32 depth with 0 where there is no hit or it is outside [MIN_DEPTH_M, MAX_DEPTH_M]."""
    ok = (key_hw >= 0) & (t_hw >= MIN_DEPTH_M) & (t_hw <= MAX_DEPTH_M)
    return torch.where(ok, t_hw, torch.zeros_like(t_hw)).to(torch.float32)


def _camera_response(rng: np.random.Generator, n_frames: int) -> list[_Photometric]:
    """Sample-level exposure / white balance with per-frame changes, blur and noise levels."""
    target = float(rng.uniform(0.25, 0.55))
    wb0 = np.exp(rng.normal(0.0, 0.08, 3))
    read0 = rng.uniform(0.5, 3.0) / 255.0
    out = []
    for _ in range(n_frames):
        gain = np.exp(rng.normal(0.0, 0.15)) * wb0 * np.exp(rng.normal(0.0, 0.02, 3))
        blur = float(rng.uniform(0.0, 0.9)) if rng.random() < 0.7 else 0.0
        out.append(_Photometric(gain, blur, read0 * rng.uniform(0.8, 1.25), float(rng.uniform(0.0, 0.02)), target))
    return out


def motion_kernel(length_px: float, angle_rad: float) -> np.ndarray | None:
    """(k, k) float32 kernel, sum 1, of a straight streak `length_px` long through the centre at
    `angle_rad` (image x to the right, y down): the average of points spaced at most 1/4 px along
    it, each splatted bilinearly. None below half a pixel (no visible blur)."""
    if length_px < 0.5:
        return None
    half = int(np.ceil(length_px / 2)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float64)
    t = np.linspace(-length_px / 2, length_px / 2, max(9, int(np.ceil(4 * length_px)) + 1))
    x, y = half + t * np.cos(angle_rad), half + t * np.sin(angle_rad)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w)
    return (k / k.sum()).astype(np.float32)


def _handheld(photo: list[_Photometric], rng: np.random.Generator, motion_px: float,
              jpeg: tuple[int, int] | None) -> list[_Photometric]:
    """`photo` with each frame's motion streak (length uniform in [0, motion_px], any direction) and
    JPEG quality drawn from `rng` (per frame: the streak's length and direction, then the quality
    where `jpeg` is given)."""
    out = []
    for p in photo:
        length, angle = float(rng.uniform(0.0, motion_px)), float(rng.uniform(0.0, np.pi))
        quality = int(rng.integers(jpeg[0], jpeg[1] + 1)) if jpeg is not None else None
        out.append(replace(p, motion_k=motion_kernel(length, angle), jpeg_quality=quality))
    return out


def _jpeg_round_trip(rgb_hw3: np.ndarray, quality: int) -> np.ndarray:
    """uint8 RGB stored as JPEG of `quality` (OpenCV's default 4:2:0 chroma) and decoded again."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb_hw3, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _weakened(p: _Photometric, ref_gain_3: np.ndarray, strength: float) -> _Photometric:
    """`p` with its noise and blur sigmas and its gain ratio to the reference (in log) scaled by `strength`."""
    gain_3 = ref_gain_3 * (p.gain_3 / ref_gain_3) ** strength
    return replace(p, gain_3=gain_3, blur_px=p.blur_px * strength, read_noise=p.read_noise * strength,
                   shot_noise=p.shot_noise * strength)


def _expose(radiance_3hw: torch.Tensor, exposure: float, p: _Photometric, vignette_hw: torch.Tensor, gen: torch.Generator) -> np.ndarray:
    """Radiance -> uint8 (H, W, 3): exposure x white balance, vignetting, motion streak, blur, shot +
    read noise, quantisation, JPEG."""
    _, h, w = radiance_3hw.shape
    dev = radiance_3hw.device
    gain = torch.as_tensor(p.gain_3 * exposure, dtype=torch.float32, device=dev)[:, None, None]
    img = radiance_3hw * (vignette_hw * gain)
    if p.motion_k is not None:  # on the light, before the sensor clips it; replicated borders
        r = p.motion_k.shape[0] // 2
        k = torch.as_tensor(p.motion_k, device=dev)[None, None].expand(3, 1, -1, -1)
        img = F.conv2d(F.pad(img[None], (r, r, r, r), mode="replicate"), k, groups=3)[0]
    if p.blur_px > 0.2:  # separable 5-tap Gaussian, replicated borders
        k = np.exp(-0.5 * (np.arange(-2, 3) / p.blur_px) ** 2)
        k = (k / k.sum()).tolist()
        x = F.pad(img[None], (2, 2, 0, 0), mode="replicate")[0]
        img = sum(k[i] * x[:, :, i:i + w] for i in range(5))
        x = F.pad(img[None], (0, 0, 2, 2), mode="replicate")[0]
        img = sum(k[i] * x[:, i:i + h, :] for i in range(5))
    img = img.clamp(0.0, 1.0)
    sigma = torch.sqrt(p.read_noise**2 + p.shot_noise**2 * img)
    img = img + sigma * torch.randn(img.shape, generator=gen, device=dev)
    rgb = (img.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).permute(1, 2, 0).contiguous().cpu().numpy()
    return rgb if p.jpeg_quality is None else _jpeg_round_trip(rgb, p.jpeg_quality)
