"""Training pieces against closed forms: loss, augmentation geometry, pair mining."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mvdepth_cli.cost_volume import cost_volume_fast, normalize_image
from mvdepth_cli.geometry import (flip_intrinsics_horizontal, inverse_depth_planes, plane_homographies, pose_from_tq,
                                  relative_pose)
from mvdepth_cli.training.augment import flip, scale_depth_range, zoom
from mvdepth_cli.training.data import PosedSample, SampleConfig, make_training_tensors
from mvdepth_cli.training.loss import downsample_inv_depth, multiscale_l1
from mvdepth_cli.training.real import pair_quality

from conftest import plane_scene, textured_image


def test_loss_hand_computed_with_invalid_pixels():
    gt = torch.zeros(1, 1, 4, 4)
    gt[0, 0, :2, :2] = torch.tensor([[1.0, 0.5], [0.0, 0.25]])  # one invalid pixel in the top-left block
    gt[0, 0, 2:, 2:] = 0.5
    preds = [torch.full((1, 1, 4 // s, 4 // s), 0.5) for s in (1, 2, 4, 8)][:3]
    total, per_scale = multiscale_l1(preds, gt)
    # scale 1: valid pixels 1, .5, .25, and four .5 -> |.5-1| + 0 + .25 + 0 = .75 over 7
    assert per_scale[0].item() == pytest.approx(0.75 / 7)
    # scale 1/2: blocks (1+.5+.25)/3 = 7/12 and .5 -> |.5 - 7/12| over 2 valid blocks
    assert per_scale[1].item() == pytest.approx(abs(0.5 - 7 / 12) / 2)
    # scale 1/4: masked mean of all 7 valid values = (1.75 + 2) / 7
    assert per_scale[2].item() == pytest.approx(abs(0.5 - 3.75 / 7))
    assert total.item() == pytest.approx(sum(p.item() for p in per_scale))


def test_downsampling_never_mixes_invalid_pixels():
    gt = torch.tensor([[[[0.0, 0.0], [0.0, 0.8]]]])
    assert downsample_inv_depth(gt, 2).item() == pytest.approx(0.8)
    assert downsample_inv_depth(torch.zeros(1, 1, 2, 2), 2).item() == 0.0


def test_flip_is_geometry_consistent():
    """Flipped cost volume == cost volume of flipped images with the mirrored camera."""
    h, w = 64, 96
    inv_depths = inverse_depth_planes(16, 0.5, 50.0)
    ref, meas, K, world_T_ref, poses = plane_scene(1.5, height=h, width=w, baseline_m=0.1, n_meas=1)
    K = K.copy()
    K[0, 2] = 41.3  # an off-centre principal point, so cx -> W - 1 - cx matters
    meas_T_ref = pose_from_tq([0.08, 0.02, 0.01], [0.01, 0.02, 0.03, 1.0])
    homs = plane_homographies(K, K, meas_T_ref, inv_depths)
    cost = cost_volume_fast(normalize_image(ref), [normalize_image(meas[0])], [homs])
    S = np.diag([-1.0, 1.0, 1.0, 1.0])
    meas_T_ref_m = S @ meas_T_ref @ S  # R -> S R S, t -> S t
    K_m = flip_intrinsics_horizontal(K, w)
    homs_m = plane_homographies(K_m, K_m, meas_T_ref_m, inv_depths)
    cost_m = cost_volume_fast(normalize_image(ref[:, ::-1]), [normalize_image(meas[0][:, ::-1])], [homs_m])
    flipped, _, _ = flip(torch.from_numpy(cost), torch.zeros(3, h, w), torch.zeros(1, h, w), True, False)
    np.testing.assert_allclose(flipped.numpy()[:, 8:-8, 12:-12], cost_m[:, 8:-8, 12:-12], atol=1e-4)


def test_depth_range_augmentation_moves_the_winning_plane():
    inv_depths = inverse_depth_planes(64, 0.5, 50.0)
    d0 = 1.0 / inv_depths[20]
    factor = inv_depths[20] / inv_depths[12]  # scales d0 onto plane 12
    ref, meas, K, world_T_ref, poses = plane_scene(d0, baseline_m=0.15, n_meas=1)
    depth = np.full(ref.shape[:2], d0, np.float32)
    depth_s, scaled = scale_depth_range(depth, [world_T_ref, *poses], factor)
    np.testing.assert_allclose(depth_s, d0 * factor, rtol=1e-6)
    for (T_ref, T_meas), plane in [((world_T_ref, poses[0]), 20), ((scaled[0], scaled[1]), 12)]:
        homs = plane_homographies(K, K, relative_pose(T_ref, T_meas), inv_depths)
        win = cost_volume_fast(normalize_image(ref), [normalize_image(meas[0])], [homs]).argmin(0)[8:-8, 24:-24]
        assert (win == plane).mean() > 0.9


def test_zoom_keeps_size_and_nearest_ground_truth():
    gt = torch.zeros(1, 32, 32)
    gt[0, 10:20, 10:20] = 0.5
    cost, ref, g = zoom(torch.rand(4, 32, 32), torch.rand(3, 32, 32), gt, 1.2, (0.5, 0.5))
    assert cost.shape == (4, 32, 32) and ref.shape == (3, 32, 32) and g.shape == (1, 32, 32)
    assert set(np.unique(g.numpy())) <= {0.0, 0.5}  # nearest: no mixed invalid values


def test_training_tensors_without_augmentation():
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96, baseline_m=0.1, n_meas=1)
    s = PosedSample(ref, meas, K, [K], world_T_ref, poses, np.full((64, 96), 2.0, np.float32))
    t = make_training_tensors(s, SampleConfig(width=64, height=32, n_planes=64), rng=None)
    assert t["ref"].shape == (3, 32, 64) and t["cost"].shape == (64, 32, 64) and t["cost"].dtype == torch.float16
    np.testing.assert_allclose(t["gt_inv"].numpy(), 0.5)


def test_pair_mining_keeps_overlap_and_rejects_none():
    h, w = 48, 64
    ref = textured_image(h, w, 1)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    depth = np.full((h, w), 2.0, np.float32)
    T = np.eye(4)
    overlap, err = pair_quality(ref, ref, depth, K, K, T, T)
    assert overlap == pytest.approx(1.0) and err == pytest.approx(0.0, abs=1e-3)
    away = pose_from_tq([0, 0, 0], [0, 1, 0, 0])  # turned around: sees nothing of the reference's view
    overlap, err = pair_quality(ref, ref, depth, K, K, T, away)
    assert overlap == 0.0 and not np.isfinite(err)
    assert overlap < 0.7  # rejected by the paper's rule


def test_vertical_stretch_keeps_geometry():
    """After the stretch the plane must still win its plane in the cost volume built with the new K."""
    from mvdepth_cli.training.sources import stretch_vertically

    inv_depths = inverse_depth_planes(64, 0.5, 50.0)
    ref, meas, K, world_T_ref, poses = plane_scene(1.0 / inv_depths[20], height=96, width=128, baseline_m=0.15, n_meas=1)
    s = stretch_vertically(PosedSample(ref, meas, K, [K], world_T_ref, poses, np.ones((96, 128), np.float32)), 1.2)
    assert s.ref_rgb.shape == (96, 128, 3) and s.K_ref[1, 1] == pytest.approx(K[1, 1] * 96 / 80)
    homs = plane_homographies(s.K_ref, s.K_meas[0], relative_pose(world_T_ref, poses[0]), inv_depths)
    win = cost_volume_fast(normalize_image(s.ref_rgb), [normalize_image(s.meas_rgbs[0])], [homs]).argmin(0)
    assert (win[8:-8, 24:-24] == 20).mean() > 0.9


def test_sampler_resumes_the_same_stream_and_groups_repeats():
    from mvdepth_cli.training.data import ResumableSampler

    def take(sampler, n):
        it = iter(sampler)
        return [next(it) for _ in range(n)]

    full = take(ResumableSampler(10, seed=4, repeats=2, group=2, interleave=2), 50)
    assert take(ResumableSampler(10, seed=4, start=17, repeats=2, group=2, interleave=2), 33) == full[17:]
    first_epoch = [i for e, i in full[:20]]
    assert sorted(first_epoch) == list(range(20))  # every scene, each repeat once
    # a block of group * interleave = 4 scenes comes twice in a row: repeats stay with their worker
    assert [i // 2 for i in first_epoch[:4]] == [i // 2 for i in first_epoch[4:8]]
    ranks = [take(ResumableSampler(10, seed=4, rank=r, world_size=2), 5) for r in (0, 1)]
    assert not {i for _, i in ranks[0]} & {i for _, i in ranks[1]}


@pytest.mark.parametrize("sampling, color_order, mean, std, cost_images",
                         [("pixel", "rgb", 81.0, 35.0, "raw"), ("authors", "bgr", 90.0, 40.0, "raw"),
                          ("pixel", "rgb", 81.0, 35.0, "contrast")])
def test_training_cost_volume_equals_the_predictors(tmp_path, sampling, color_order, mean, std, cost_images):
    # one preparation for both (`views.prepare_views`): a model is trained on the volumes it is run on,
    # whatever the checkpoint's sampling convention and normalisation
    from conftest import plane_scene

    from mvdepth_cli.checkpoint import ModelSettings, save_model
    from mvdepth_cli.model import MVDepthNet
    from mvdepth_cli.predictor import Predictor
    from mvdepth_cli.training.data import PosedSample, SampleConfig, make_training_tensors

    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96)
    settings = ModelSettings(width=0.0625, net_width_px=96, net_height_px=64, sampling=sampling,
                             color_order=color_order, mean=mean, std=std, cost_images=cost_images)
    weights = save_model(tmp_path / "w.safetensors", MVDepthNet(64, 0.0625), settings)
    predictor = Predictor(weights=weights, method="network", threads=1)
    ref_n, cost_dhw = predictor.cost_volume(ref, meas, K, world_T_ref, poses)
    sample = PosedSample(ref, meas, K, [K] * len(meas), world_T_ref, poses, np.full((64, 96), 2.0, np.float32))
    cfg = SampleConfig(width=96, height=64, color_order=color_order, mean=mean, std=std, sampling=sampling,
                       cost_images=cost_images)
    tensors = make_training_tensors(sample, cfg, rng=None)
    np.testing.assert_allclose(tensors["ref"].numpy(), ref_n.transpose(2, 0, 1), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(tensors["cost"].float().numpy(), np.ascontiguousarray(cost_dhw), rtol=1e-3, atol=1e-3)


def test_a_contrast_cost_volume_differences_the_images_local_contrast():
    # the network's cost over contrast: the volume of `contrast.local_contrast` of the normalised
    # images (sigma scaled from 320 px to the network's width); the reference beside it as it is
    from conftest import plane_scene

    from mvdepth_cli.checkpoint import ModelSettings
    from mvdepth_cli.contrast import CONTRAST_SIGMA_PX, local_contrast
    from mvdepth_cli.cost_volume import cost_volume_fast
    from mvdepth_cli.views import network_cost_images, prepare_views

    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96)
    raw = ModelSettings(net_width_px=96, net_height_px=64)
    imgs, homs = prepare_views(raw, [ref, *meas], [K] * 3, [world_T_ref, *poses])
    assert network_cost_images(raw, imgs) is imgs
    contrast = network_cost_images(ModelSettings(net_width_px=96, net_height_px=64, cost_images="contrast"), imgs)
    for img, c in zip(imgs, contrast):
        np.testing.assert_array_equal(c, local_contrast(img, CONTRAST_SIGMA_PX * 96 / 320))
    cost = cost_volume_fast(contrast[0], contrast[1:], homs)
    raw_cost = cost_volume_fast(imgs[0], imgs[1:], homs)
    # the plane at 2 m still wins where the images have texture, over either images
    inv = 1.0 / 2.0
    from mvdepth_cli.geometry import inverse_depth_planes

    planes = inverse_depth_planes(64, 0.5, 50.0)
    k = int(np.argmin(np.abs(planes - inv)))
    for c in (cost, raw_cost):
        won = np.abs(np.argmin(c[:, 8:-8, 8:-8], axis=0) - k) <= 1
        assert won.mean() > 0.9
    assert ModelSettings(cost_images="edges").problem() is not None


def test_pose_noise_has_the_sigmas_it_is_given_and_draws_nothing_when_off():
    from mvdepth_cli.geometry import is_rigid
    from mvdepth_cli.training.augment import noisy_poses, perturb_pose

    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(perturb_pose(T, rng, 0.0, 0.0), T)
    draws = [perturb_pose(T, rng, 0.5, 0.01) for _ in range(4000)]
    assert all(is_rigid(D) for D in draws[:50])
    # a Gaussian of sigma s per axis: E|t|^2 = 3 s^2, and for small angles E|angle|^2 = 3 s^2
    t_err = np.array([np.sum((D[:3, 3] - T[:3, 3]) ** 2) for D in draws])
    angle = np.array([np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) for D in draws])
    assert abs(t_err.mean() / (3 * 0.01 ** 2) - 1) < 0.06
    assert abs((angle ** 2).mean() / (3 * 0.5 ** 2) - 1) < 0.06
    poses = noisy_poses([T, T], np.random.default_rng(1), (0.6, 0.015))
    assert len(poses) == 2 and not np.allclose(poses[0], T)


def test_pose_noise_changes_the_training_volume_only_when_asked():
    from conftest import plane_scene

    from mvdepth_cli.training.augment import AugmentConfig
    from mvdepth_cli.training.data import PosedSample, SampleConfig, make_training_tensors

    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96)
    sample = PosedSample(ref, meas, K, [K] * len(meas), world_T_ref, poses, np.full((64, 96), 2.0, np.float32))
    quiet = AugmentConfig(photometric=False, depth_range=False, flips=False, zoom=False)
    off = make_training_tensors(sample, SampleConfig(width=96, height=64, augment=quiet), np.random.default_rng(3))
    rng = np.random.default_rng(3)
    again = make_training_tensors(sample, SampleConfig(width=96, height=64, augment=quiet), rng)
    assert rng.bit_generator.state == np.random.default_rng(3).bit_generator.state  # nothing drawn: runs resume alike
    torch.testing.assert_close(off["cost"], again["cost"])
    noisy = AugmentConfig(photometric=False, depth_range=False, flips=False, zoom=False, pose_noise=1.0,
                          pose_noise_max=(2.0, 0.05))
    on = make_training_tensors(sample, SampleConfig(width=96, height=64, augment=noisy), np.random.default_rng(3))
    assert (on["cost"].float() - off["cost"].float()).abs().mean() > 0.01
    torch.testing.assert_close(on["gt_inv"], off["gt_inv"])  # the depth is the true one
