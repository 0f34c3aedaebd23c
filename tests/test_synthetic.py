"""Tests of the procedural scene generator: determinism, ranges, and multi-view consistency."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from mvdepth_cli import geometry
from mvdepth_cli.synthetic import SceneGenerator, SyntheticSample, generator
from mvdepth_cli.synthetic.cameras import look_at, rotation_angle_deg
from mvdepth_cli.synthetic.render import FACES, cast, make_rays, rays_through
from mvdepth_cli.synthetic.scenes import KIND_ROOM, KIND_SPHERE, Scene, rot_z
from mvdepth_cli.synthetic.textures import TEX_SIZE, TextureBank

H, W = 48, 64


@pytest.fixture(scope="module")
def gen() -> SceneGenerator:
    return SceneGenerator(height=H, width=W, n_meas=(1, 3), meas_depth=True)


@pytest.fixture(scope="module")
def samples(gen: SceneGenerator) -> list[SyntheticSample]:
    return [gen.sample(seed) for seed in range(24)]


def test_deterministic_in_seed(gen: SceneGenerator) -> None:
    a, b, c = gen.sample(7), gen.sample(7), gen.sample(8)
    np.testing.assert_array_equal(a.ref_rgb, b.ref_rgb)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.K, b.K)
    for x, y in zip(a.meas_rgbs, b.meas_rgbs):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.world_T_meas, b.world_T_meas):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.ref_rgb, c.ref_rgb)
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_shapes_and_dtypes(samples: list[SyntheticSample]) -> None:
    counts = set()
    for s in samples:
        assert s.ref_rgb.shape == (H, W, 3) and s.ref_rgb.dtype == np.uint8
        assert 1 <= len(s.meas_rgbs) <= 3 and len(s.world_T_meas) == len(s.meas_rgbs) == len(s.meas_depth_m)
        counts.add(len(s.meas_rgbs))
        for m in s.meas_rgbs:
            assert m.shape == (H, W, 3) and m.dtype == np.uint8
        assert s.depth_m.shape == (H, W) and s.depth_m.dtype == np.float32
        assert s.K.shape == (3, 3) and s.K.dtype == np.float64
        for T in [s.world_T_ref, *s.world_T_meas]:
            assert T.shape == (4, 4) and geometry.is_rotation(T[:3, :3]) and np.allclose(T[3], [0, 0, 0, 1])
    assert counts == {1, 2, 3}


def test_depth_range_and_valid_share(samples: list[SyntheticSample]) -> None:
    shares = []
    for s in samples:
        valid = s.depth_m > 0
        assert np.all(s.depth_m[valid] >= 0.5) and np.all(s.depth_m[valid] <= 50.0)
        shares.append(valid.mean())
    assert np.mean(shares) > 0.9
    medians = [np.median(s.depth_m[s.depth_m > 0]) for s in samples]
    assert np.mean([(1.0 <= m <= 4.5) for m in medians]) > 0.6  # skewed to handheld indoor depths


@pytest.mark.parametrize("seed", [263, 411, 2094])  # a room, two open scenes with a building over the origin
def test_a_reference_view_always_has_ground_truth(seed: int) -> None:
    # these seeds' first 24 reference poses all failed, and the old fallback looked into a surface
    # closer than 0.5 m (no valid depth at all); further draws now find a view
    s = SceneGenerator(height=H, width=W).sample(seed)
    assert (s.depth_m > 0).mean() >= 0.3


def test_supersampling_keeps_depth_at_pixel_centres_and_colours_close() -> None:
    one = SceneGenerator(height=24, width=32, n_meas=(1, 1), supersample=1).sample(5)
    two = SceneGenerator(height=24, width=32, n_meas=(1, 1), supersample=2).sample(5)
    np.testing.assert_array_equal(one.depth_m, two.depth_m)
    np.testing.assert_array_equal(one.K, two.K)
    diff = np.abs(one.ref_rgb.astype(int) - two.ref_rgb.astype(int))
    assert np.median(diff) <= 3  # same scene and exposure; only edges and texture detail differ


def test_open_scenes_cover_far_depths_and_sky() -> None:
    g = SceneGenerator(height=24, width=32, n_meas=(1, 1), supersample=1)
    far = [g.sample(seed).depth_m for seed in range(60)]
    assert max(d.max() for d in far) > 20.0
    assert any((d == 0).mean() > 0.05 for d in far)


def test_intrinsics_and_camera_motion(samples: list[SyntheticSample]) -> None:
    baselines, angles = [], []
    for s in samples:
        hfov = 2 * np.degrees(np.arctan((W / 2) / s.K[0, 0]))
        assert 45.0 <= hfov <= 90.0
        assert abs(s.K[1, 1] / s.K[0, 0] - 1) <= 0.02
        assert abs(s.K[0, 2] - (W - 1) / 2) <= 0.03 * W + 1e-9 and abs(s.K[1, 2] - (H - 1) / 2) <= 0.03 * H + 1e-9
        for T in s.world_T_meas:
            baselines.append(geometry.baseline_m(s.world_T_ref, T))
            angles.append(rotation_angle_deg(s.world_T_ref[:3, :3], T[:3, :3]))
    baselines, angles = np.array(baselines), np.array(angles)
    assert baselines.min() >= 0.02 - 1e-9 and baselines.max() <= 0.5 + 1e-9
    assert np.mean((baselines >= 0.05) & (baselines <= 0.3)) > 0.6
    assert angles.max() <= 20.0 + 1e-6 and np.median(angles) > 1.0


def _reproject(s: SyntheticSample, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference pixels' coordinates (H, W, 2) and depths z (H, W) in measurement frame i."""
    pts_ref = geometry.backproject(s.depth_m.astype(np.float64), s.K)
    meas_T_ref = geometry.relative_pose(s.world_T_ref, s.world_T_meas[i])
    uv, z = geometry.project(geometry.transform_points(meas_T_ref, pts_ref), s.K)
    inside = (s.depth_m > 0) & (z > 0) & (uv[..., 0] > 0) & (uv[..., 0] < W - 1) & (uv[..., 1] > 0) & (uv[..., 1] < H - 1)
    return uv, z, inside


def test_reprojected_depth_matches_measurement_depth(samples: list[SyntheticSample]) -> None:
    agree_shares = []
    for s in samples:
        for i, d_meas in enumerate(s.meas_depth_m):
            uv, z, inside = _reproject(s, i)
            if inside.sum() < 200:
                continue
            ui, vi = np.rint(uv[inside]).astype(int).T
            rel = np.abs(d_meas[vi, ui] - z[inside]) / z[inside]
            agree_shares.append(np.mean(rel < 0.03))
    # the rest are occlusions and depth edges within half a pixel
    assert len(agree_shares) > 10 and np.median(agree_shares) > 0.9


def test_reference_depth_lies_on_the_surfaces_seen_from_measurement_views(gen: SceneGenerator) -> None:
    """Exact check of the conventions: cast a ray from each measurement camera through the (sub-pixel)
    projection of every reference point; the nearest hit can never lie behind that point (it is on a
    surface), and for the visible ones it is the point itself."""
    visible_shares = []
    for seed in range(8):
        s, scene = gen.sample_and_scene(seed)
        for i, world_T_meas in enumerate(s.world_T_meas):
            uv, z, inside = _reproject(s, i)
            rays = rays_through(s.K, uv[inside])
            t, _ = cast(scene, rays, world_T_meas, cull=False)
            t, z_in = t[0].numpy().astype(np.float64), z[inside]
            assert np.all(t <= z_in * (1 + 1e-4) + 1e-4)
            visible_shares.append(np.mean(np.abs(t - z_in) <= 1e-4 * z_in + 1e-4))
    assert np.median(visible_shares) > 0.9


def test_culling_changes_nothing(gen: SceneGenerator) -> None:
    s, scene = gen.sample_and_scene(3)
    rays = make_rays(s.K, H, W, "cpu")
    for pose in [s.world_T_ref, *s.world_T_meas]:
        t_cull, key_cull = cast(scene, rays, pose)
        t_all, key_all = cast(scene, rays, pose, cull=False)
        torch.testing.assert_close(t_cull, t_all, atol=0, rtol=0)
        assert torch.equal(key_cull, key_all)


def test_reprojected_colours_agree(samples: list[SyntheticSample]) -> None:
    """Colours at reprojected pixels match far better than at a shifted position (up to exposure changes)."""
    ratios = []
    for s in samples:
        for i, (rgb, d_meas) in enumerate(zip(s.meas_rgbs, s.meas_depth_m)):
            uv, z, inside = _reproject(s, i)
            ui, vi = np.rint(uv[..., 0]).clip(0, W - 1).astype(int), np.rint(uv[..., 1]).clip(0, H - 1).astype(int)
            visible = inside & (np.abs(d_meas[vi, ui] - z) < 0.01 * z)
            if visible.sum() < 300:
                continue
            map_xy = uv.astype(np.float32)
            warped = cv2.remap(rgb.astype(np.float32), map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR)
            shifted = cv2.remap(rgb.astype(np.float32), map_xy[..., 0] + 5, map_xy[..., 1] + 3, cv2.INTER_LINEAR)
            ref = s.ref_rgb.astype(np.float32)[visible]
            gain = np.median(ref, 0) / np.maximum(np.median(warped[visible], 0), 1.0)
            err = np.median(np.abs(ref - warped[visible] * gain))
            err_shift = np.median(np.abs(ref - shifted[visible] * gain))
            ratios.append(err / max(err_shift, 1e-6))
    assert len(ratios) > 10 and np.median(ratios) < 0.5


def _room(L: np.ndarray, with_sphere_at: np.ndarray | None = None) -> Scene:
    mat = (0, 1.0, 0.0, np.zeros(2), np.ones(3))
    scene = Scene(room_lo_3=np.zeros(3), room_hi_3=L)
    for _ in range(6):
        scene.add(KIND_ROOM, np.eye(3), L / 2, L / 2, mat)
    scene.n_env = 6
    if with_sphere_at is not None:
        scene.add(KIND_SPHERE, rot_z(0.3), with_sphere_at, [0.5, 0.5, 0.5], mat)
    scene.finish()
    return scene


def test_cast_room_and_sphere_closed_form() -> None:
    """From the middle of an empty 4 x 6 x 3 m room looking along +x, the wall is at depth 2 m for every
    pixel (a fronto-parallel plane); a sphere of radius 0.5 centred 1.5 m ahead is hit at 1.0 m."""
    L, eye = np.array([4.0, 6.0, 3.0]), np.array([2.0, 3.0, 1.5])
    K = geometry.make_K(10.0, 10.0, 2.0, 2.0)
    pose = look_at(eye, eye + np.array([1.0, 0.0, 0.0]))
    rays = make_rays(K, 5, 5, torch.device("cpu"))
    t, key = cast(_room(L), rays, pose)
    torch.testing.assert_close(t, torch.full((5, 5), 2.0), atol=1e-5, rtol=0)
    assert torch.all(key == FACES * 1 + 1)  # surface 1 (the +x wall), its +x face
    t, key = cast(_room(L, eye + np.array([1.5, 0.0, 0.0])), rays, pose)
    assert t[2, 2].item() == pytest.approx(1.0, rel=1e-5) and key[2, 2].item() == FACES * 6
    # corner ray d = (-0.2, -0.2, 1): |d|^2 t^2 - 2 (1.5) t + 1.5^2 - 0.5^2 = 0 -> t = (1.5 - 0.3) / 1.08
    assert t[0, 0].item() == pytest.approx(1.2 / 1.08, rel=1e-5)


def test_texture_bank_lookup_at_texel_centres() -> None:
    bank = TextureBank(seed=3, n_per_kind=1)
    x = torch.tensor([0, 5, 255, 17], dtype=torch.float32)
    y = torch.tensor([0, 9, 3, 200], dtype=torch.float32)
    tex = torch.tensor([0, 2, 4, bank.n - 1])
    s, t = (x + 0.5) / TEX_SIZE, (y + 0.5) / TEX_SIZE
    level0 = bank.texels_3m[:, : bank.n * TEX_SIZE * TEX_SIZE].reshape(3, bank.n, TEX_SIZE, TEX_SIZE)
    out = bank.sample(tex, s, t, torch.zeros(4))
    torch.testing.assert_close(out, level0[:, tex, y.long(), x.long()], atol=1e-6, rtol=0)
    # mirrored repeat: one tile further along s mirrors the texture (column x -> S - 1 - x)
    out = bank.sample(tex, s + 1.0, t, torch.zeros(4))
    torch.testing.assert_close(out, level0[:, tex, y.long(), (TEX_SIZE - 1 - x).long()], atol=1e-6, rtol=0)
    # halfway between two texel centres: their mean
    out = bank.sample(tex[:1], s[1:2] + 0.5 / TEX_SIZE, t[1:2], torch.zeros(1))
    expected = (level0[:, 0, 9, 5] + level0[:, 0, 9, 6]) / 2
    torch.testing.assert_close(out[:, 0], expected, atol=1e-6, rtol=0)


def test_gloss_reflects_an_environment_lobe_by_the_mirror_law() -> None:
    """A camera 1 m above the floor looking straight down; only the floor is glossy (reflectance 0.5,
    sharpness 50) and the one light is an environment lobe straight up: each floor pixel gains
    0.5 x amplitude x exp(50 (cos(mirror ray, up) - 1)), where cos = 1 / |K^-1 [u, v, 1]|."""
    from mvdepth_cli.synthetic.shading import SceneTensors, shade

    L = np.array([4.0, 6.0, 3.0])
    scene = _room(L)
    scene.diffuse, scene.ambient, scene.lamp_power = 0.0, 0.5, 0.0
    K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
    rays = make_rays(K, H, W, "cpu")
    world_T_cam = np.eye(4)
    world_T_cam[:3, :3] = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # x right, y -y, z down
    world_T_cam[:3, 3] = [2.0, 3.0, 1.0]
    t, key = cast(scene, rays, world_T_cam)
    assert torch.all(key == 4 * (FACES + 1))  # the floor everywhere
    bank = TextureBank(seed=0)
    matte = shade(scene, SceneTensors.from_scene(scene, "cpu"), bank, rays, world_T_cam, t, key)
    scene.spec_s, scene.sharp_s = np.array([0, 0, 0, 0, 0.5, 0]), np.full(6, 50.0)
    scene.env_dir_j3, scene.env_amp_j = np.array([[0.0, 0.0, 1.0]]), np.array([2.0])
    st = SceneTensors.from_scene(scene, "cpu")
    glossy = shade(scene, st, bank, rays, world_T_cam, t, key)
    x, y = np.meshgrid((np.arange(W) - K[0, 2]) / K[0, 0], (np.arange(H) - K[1, 2]) / K[1, 1])
    cos = 1.0 / np.sqrt(x * x + y * y + 1.0)
    expected = 0.5 * 2.0 * np.exp(50.0 * (cos - 1.0))
    for c in range(3):
        np.testing.assert_allclose((glossy - matte)[c].numpy(), expected * scene.light_rgb_3[c], atol=1e-5)
    assert SceneTensors.from_scene(_room(L), "cpu").spec_k is None  # matte scenes skip it


def test_gloss_changes_colours_only() -> None:
    """gloss > 0 keeps the seed's scene, cameras and depth, and changes colours on some pixels only;
    gloss 0 is the matte generator; the gloss share is checked."""
    matte, glossy = SceneGenerator(height=H, width=W, clean=True), SceneGenerator(height=H, width=W, clean=True, gloss=1.0)
    changed = 0
    for seed in range(6):
        a, b = matte.sample(seed), glossy.sample(seed)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.K, b.K)
        for Ta, Tb in zip([a.world_T_ref, *a.world_T_meas], [b.world_T_ref, *b.world_T_meas]):
            np.testing.assert_array_equal(Ta, Tb)
        changed += int(np.any(a.ref_rgb != b.ref_rgb))
        np.testing.assert_array_equal(SceneGenerator(height=H, width=W, clean=True, gloss=0.0).sample(seed).ref_rgb,
                                      a.ref_rgb)
    assert changed >= 4
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="gloss"):
            SceneGenerator(gloss=bad)


@pytest.mark.parametrize("length,angle", [(4.0, 0.0), (3.0, np.pi / 2), (6.5, 0.7)])
def test_motion_kernel_is_a_centred_streak_of_its_length(length: float, angle: float) -> None:
    """Sum 1, centred, along the streak the variance of N evenly spaced points over [-L/2, L/2]
    (L^2/12 (N+1)/(N-1)) plus at most the bilinear splat's 1/4 px^2; across it the splat's only."""
    k = generator.motion_kernel(length, angle).astype(np.float64)
    r = k.shape[0] // 2
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    along, across = xx * np.cos(angle) + yy * np.sin(angle), -xx * np.sin(angle) + yy * np.cos(angle)
    n = max(9, int(np.ceil(4 * length)) + 1)
    points_var = length**2 / 12 * (n + 1) / (n - 1)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    assert (k * xx).sum() == pytest.approx(0.0, abs=1e-6) and (k * yy).sum() == pytest.approx(0.0, abs=1e-6)
    assert points_var <= (k * along**2).sum() <= points_var + 0.25 + 1e-6
    assert (k * across**2).sum() <= 0.25 + 1e-6
    assert generator.motion_kernel(0.3, 0.0) is None


def test_motion_blur_smears_edges_along_the_streak_only() -> None:
    """A vertical step edge under a horizontal streak of 4 px ramps over about 4 px; under a
    vertical streak it stays a step (away from the borders)."""
    img = torch.zeros(3, 16, 32)
    img[:, :, 16:] = 1.0
    p = generator._Photometric(np.ones(3), 0.0, 0.0, 0.0, 0.5)
    vig = torch.ones(16, 32)
    gen_ = torch.Generator().manual_seed(0)
    across = generator._expose(img, 1.0, replace(p, motion_k=generator.motion_kernel(4.0, 0.0)), vig, gen_)
    along = generator._expose(img, 1.0, replace(p, motion_k=generator.motion_kernel(4.0, np.pi / 2)), vig, gen_)
    row = across[8, :, 0].astype(float) / 255
    ramp = np.flatnonzero((row > 0.02) & (row < 0.98))
    assert 3 <= len(ramp) <= 5 and 13 <= ramp.mean() <= 16.5
    np.testing.assert_array_equal(along[4:12, :, 0], (img[0, 4:12].numpy() * 255).astype(np.uint8))


def test_handheld_motion_and_jpeg_change_colours_only() -> None:
    """motion_px / jpeg keep the seed's scene, cameras and depth and change the images; clean wins
    over them; bad values are refused."""
    plain = SceneGenerator(height=H, width=W, n_meas=(2, 2))
    handheld = SceneGenerator(height=H, width=W, n_meas=(2, 2), motion_px=4.0, jpeg=(70, 95))
    for seed in range(3):
        a, b = plain.sample(seed), handheld.sample(seed)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        for Ta, Tb in zip([a.world_T_ref, *a.world_T_meas], [b.world_T_ref, *b.world_T_meas]):
            np.testing.assert_array_equal(Ta, Tb)
        assert np.abs(a.ref_rgb.astype(int) - b.ref_rgb).mean() > 0.5
        np.testing.assert_array_equal(handheld.sample(seed).ref_rgb, b.ref_rgb)
    clean = SceneGenerator(height=H, width=W, clean=True)
    clean_handheld = SceneGenerator(height=H, width=W, clean=True, motion_px=4.0, jpeg=(70, 95))
    np.testing.assert_array_equal(clean.sample(1).ref_rgb, clean_handheld.sample(1).ref_rgb)
    for kwargs in ({"motion_px": -1.0}, {"motion_px": float("nan")}, {"jpeg": (90, 80)}, {"jpeg": (0, 50)}):
        with pytest.raises(ValueError, match="motion_px|jpeg"):
            SceneGenerator(**kwargs)


def test_jpeg_round_trip_is_close_and_lossy() -> None:
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3)).astype(np.uint8), (0, 0), 3)
    out = generator._jpeg_round_trip(smooth, 80)
    assert out.shape == smooth.shape and out.dtype == np.uint8
    assert 0 < np.abs(out.astype(int) - smooth).mean() < 3
