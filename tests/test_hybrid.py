"""The hybrid method through `Predictor` (network prior refined at the output resolution by SGM within
a window around it): deterministic, equal to SGM where the window spans every plane and to the
network where the images carry no information, better than an untrained network on a plane scene.
The closed forms of its parts are in test_refine.py."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import plane_scene
from mvdepth_cli import classical, geometry, occlusion, refine
from mvdepth_cli.methods import HYBRID_RULE
from mvdepth_cli.predictor import METHODS, Predictor

PLANES = geometry.inverse_depth_planes(64, 0.5, 50.0)


def test_hybrid_spread_is_the_median_spread_over_a_quarter_of_the_pixels() -> None:
    cost = np.random.default_rng(9).uniform(0.0, 1.0, (9, 6, 8)).astype(np.float32)
    sub = cost[:, ::2, ::2].reshape(9, -1)
    expected = np.median(np.median(sub, axis=0) - sub.min(axis=0))
    assert classical.hybrid_spread(cost) == pytest.approx(expected, rel=1e-6)


def test_hybrid_is_a_predictor_method_and_deterministic(tiny_weights) -> None:
    assert "hybrid" in METHODS
    scene = plane_scene(2.0, height=64, width=96)
    p = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1)
    first = p.predict(*scene)
    np.testing.assert_array_equal(first, p.predict(*scene))
    assert first.shape == (64, 96) and np.isfinite(first).all()
    inv, timings = p.estimate(*scene)
    np.testing.assert_array_equal(inv, first)
    assert timings["refine_ms"] > 0 and set(timings) == {"cost_volume_ms", "network_ms", "refine_ms", "total_ms"}
    # the refinement runs at hybrid_size, whatever the image's: its map is resized to the image
    big = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(192, 128), threads=1)
    assert big.estimate(*scene)[0].shape == (128, 192) and big.predict(*scene).shape == (64, 96)


def test_hybrid_spanning_every_plane_equals_sgm_with_its_penalties(tiny_weights) -> None:
    scene = plane_scene(2.0, height=64, width=96)
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
              hybrid_window=63, hybrid_band=None, hybrid_cost="ad", hybrid_far_band=0)
    hybrid = Predictor(hybrid_p2=32.0, hybrid_fill=False, **kw)
    ref_norm, cost = hybrid.cost_volume(*scene)
    s = classical.hybrid_spread(np.ascontiguousarray(cost))
    sgm = Predictor(method="sgm", net_size=(96, 64), threads=1)
    _, full = sgm.cost_volume(*scene)
    expected = classical.winner_take_all(classical.sgm_aggregate(full, 2.0 * s, 32.0 * s, threads=1), PLANES)
    np.testing.assert_allclose(hybrid.predict(*scene), expected, rtol=1e-5, atol=1e-6)
    # with the rule's fill: SGM's result, its pixels no measurement frame sees filled from the background
    ref, meas, K, world_T_ref, poses = scene
    _, homs = hybrid.views([ref, *meas], [K] * 3, [world_T_ref, *poses], 96, 64, "pixel")
    tier = HYBRID_RULE[0]
    filled = occlusion.fill_unseen(expected, PLANES, homs, [(64, 96)] * len(homs), tier.fill_tol, tier.fill_rank)
    assert not np.array_equal(filled, expected)  # the plane scene's borders leave the measurement images
    np.testing.assert_allclose(Predictor(hybrid_p2=32.0, **kw).predict(*scene), filled, rtol=1e-5, atol=1e-6)
    # a P1 given (or a tier's) is the one the refinement uses
    low = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
               hybrid_window=63, hybrid_p2=4.0, hybrid_band=None, sgm_p1=0.5, hybrid_cost="ad", hybrid_fill=False)
    expected = classical.winner_take_all(classical.sgm_aggregate(full, 0.5 * s, 4.0 * s, threads=1), PLANES)
    np.testing.assert_allclose(Predictor(hybrid_far_band=0, **low).predict(*scene), expected, rtol=1e-5, atol=1e-6)
    # and with the rule's far guard: that, with the network's estimate where it is 10 x farther
    prior = cv2.resize(np.asarray(hybrid.infer(ref_norm, cost), np.float32), (96, 64), interpolation=cv2.INTER_LINEAR)
    guarded = refine.far_guarded(expected, prior, tier.far_band)
    assert tier.far_band == 0.9 and not np.array_equal(guarded, expected)  # SGM puts some pixels at 50 m
    np.testing.assert_allclose(Predictor(**low).predict(*scene), guarded, rtol=1e-5, atol=1e-6)


def test_hybrid_over_contrast_spanning_every_plane_is_sgm_over_the_contrast_images(tiny_weights) -> None:
    # the "contrast" cost: the same volume over locally contrast-normalised images, penalties x 1
    from mvdepth_cli.contrast import local_contrast
    from mvdepth_cli.cost_volume import cost_volume_fast

    ref, meas, K, world_T_ref, poses = scene = plane_scene(2.0, height=64, width=96)
    hybrid = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
                       hybrid_window=63, hybrid_p2=16.0, hybrid_band=None, sgm_p1=1.0, hybrid_cost="contrast",
                       hybrid_fill=False)
    imgs, homs = hybrid.views([ref, *meas], [K] * 3, [world_T_ref, *poses], 96, 64, "pixel")
    normed = [local_contrast(img) for img in imgs]
    full = cost_volume_fast(normed[0], normed[1:], homs, threads=1)
    expected = classical.winner_take_all(classical.sgm_aggregate(full, 1.0, 16.0, threads=1), PLANES)
    np.testing.assert_allclose(hybrid.predict(*scene), expected, rtol=1e-5, atol=1e-6)
    assert hybrid.hybrid_info()["hybrid_cost"] == "contrast"
    # and it is not SGM over the images as they are
    assert not np.allclose(expected, classical.winner_take_all(
        classical.sgm_aggregate(cost_volume_fast(imgs[0], imgs[1:], homs, threads=1), 1.0, 16.0, threads=1), PLANES))


def test_hybrid_coarse_window_is_checked_recorded_and_runs(tiny_weights) -> None:
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import HYBRID_RULE, Hybrid

    with pytest.raises(MvdepthError, match="coarse"):
        Hybrid(coarse=-1)
    assert Hybrid(coarse=9).tier(0.0).coarse == 9 and Hybrid().tier(0.0).coarse == HYBRID_RULE[0].coarse
    assert [t["coarse"] for t in Hybrid().info()["hybrid_rule"]["tiers"]] == [t.coarse for t in HYBRID_RULE]
    scene = plane_scene(2.0, height=64, width=96)
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
              hybrid_window=3, hybrid_band=None, hybrid_cost="contrast")
    two = Predictor(hybrid_coarse=9, **kw)
    out = two.predict(*scene)
    np.testing.assert_array_equal(out, two.predict(*scene))
    assert out.shape == (64, 96) and np.isfinite(out).all()
    assert two.hybrid_info()["hybrid_coarse"] == 9
    assert not np.array_equal(out, Predictor(hybrid_coarse=0, **kw).predict(*scene))


def test_hybrid_sub_plane_step_is_checked_recorded_and_switchable() -> None:
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import HYBRID_RULE, Hybrid

    for bad in (-1.0, float("nan"), "2"):
        with pytest.raises(MvdepthError, match="sub-plane"):
            Hybrid(sub_px=bad)
    assert Hybrid().tier(0.0).sub_px == HYBRID_RULE[0].sub_px
    assert Hybrid(sub_px=1).tier(0.0).sub_px == 1.0 and Hybrid(sub_px=0).tier(0.0).sub_px is None
    assert [t["sub_px"] for t in Hybrid().info()["hybrid_rule"]["tiers"]] == [t.sub_px for t in HYBRID_RULE]
    assert Hybrid().info()["hybrid_sub_px"] == "auto" and Hybrid(sub_px=1.5).info()["hybrid_sub_px"] == 1.5


def test_hybrid_adds_labels_between_planes_only_where_they_are_far_apart(tiny_weights) -> None:
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(128, 64), hybrid_size=(128, 64), threads=1,
              hybrid_window=3, hybrid_band=None, hybrid_coarse=0)
    near = plane_scene(2.0, height=64, width=128, baseline_m=0.1)  # ~0.5 px between planes
    wide = plane_scene(2.9, height=64, width=128, baseline_m=1.0, n_meas=1)  # ~3.2 px
    for scene, differs in ((near, False), (wide, True)):
        out = {s: Predictor(hybrid_sub_px=s, **kw).predict(*scene) for s in (0, 2.0)}
        assert np.array_equal(out[0], out[2.0]) != differs
    assert Predictor(hybrid_sub_px=1.5, **kw).hybrid_info()["hybrid_sub_px"] == 1.5


def test_hybrid_cost_is_checked_and_recorded() -> None:
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import HYBRID_COSTS, HYBRID_RULE, Hybrid

    assert all(t.cost in HYBRID_COSTS for t in HYBRID_RULE)
    with pytest.raises(MvdepthError, match="hybrid cost"):
        Hybrid(cost="census")
    with pytest.raises(MvdepthError, match="hybrid cost"):
        Predictor(method="hybrid", hybrid_cost="sad")
    assert Hybrid(cost="ad").tier(0.0).cost == "ad" and Hybrid().tier(0.0).cost == HYBRID_RULE[0].cost
    info = Hybrid().info()
    assert info["hybrid_cost"] == "auto" and [t["cost"] for t in info["hybrid_rule"]["tiers"]] == \
        [t.cost for t in HYBRID_RULE]


def test_hybrid_without_information_in_the_images_is_the_network(tiny_weights) -> None:
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96)
    flat = [np.full_like(ref, 120)] * 3  # one grey everywhere, and views that cover the reference
    poses = [world_T_ref.copy() for _ in meas]
    for T in poses:
        T[:3, 3] += 1e-3  # a baseline, but nothing to match
    scene = (flat[0], flat[1:], K, world_T_ref, poses)
    kw = dict(weights=tiny_weights, net_size=(96, 64), threads=1)
    network = Predictor(method="network", **kw).predict(*scene)
    hybrid = Predictor(method="hybrid", hybrid_size=(96, 64), **kw).predict(*scene)
    inner = (slice(4, -4), slice(4, -4))  # the border sees the zero padding of the warps
    np.testing.assert_array_equal(hybrid[inner], network[inner])


def test_hybrid_recovers_a_plane_the_untrained_network_misses(tiny_weights) -> None:
    # a random network knows nothing; SGM over a textured plane's cost volume does, within the window
    # wherever the prior lies near enough, and the prior itself elsewhere: never worse than the prior
    scene = plane_scene(2.0, height=64, width=96)
    net = Predictor(weights=tiny_weights, net_size=(96, 64), threads=1).predict(*scene)
    full = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
                     hybrid_window=63, hybrid_band=None)
    inner = (slice(8, -8), slice(8, -8))
    err_net = np.abs(1.0 / net[inner] - 2.0) / 2.0
    err_full = np.abs(1.0 / full.predict(*scene)[inner] - 2.0) / 2.0
    assert np.mean(err_full < 0.05) > 0.95 > np.mean(err_net < 0.05)


def test_the_rule_takes_the_first_tier_whose_residual_bound_the_image_is_under() -> None:
    from mvdepth_cli.methods import HYBRID_RULE, Hybrid

    bounds = [t.below for t in HYBRID_RULE]
    assert bounds == sorted(bounds) and bounds[-1] == float("inf")
    # each tier at most as bold as the one before: a narrower window, or the same with higher penalties
    boldness = [(max(t.window, t.coarse), -t.p2, -t.p1) for t in HYBRID_RULE]
    assert boldness == sorted(boldness, reverse=True)
    auto = Hybrid()
    for i, tier in enumerate(HYBRID_RULE):
        low = 0.0 if i == 0 else HYBRID_RULE[i - 1].below
        assert auto.tier(low) == tier  # a bound belongs to the next tier
        if np.isfinite(tier.below):
            assert auto.tier(np.nextafter(tier.below, 0.0)) == tier
        assert auto.choice(low) == (tier.window, tier.p2)
    # what is given wins over the rule; band None is no band, "auto" the tier's
    fixed = Hybrid(window=3, p2=4.0, band=None, p1=0.5).tier(0.0)
    assert (fixed.window, fixed.p1, fixed.p2, fixed.band) == (3, 0.5, 4.0, None)
    assert auto.tier(0.0).p1 == HYBRID_RULE[0].p1 and auto.info()["sgm_p1"] == "auto"
    with pytest.raises(Exception, match="P1"):
        Hybrid(p1=-1.0)
    assert Hybrid(band=0.2).tier(0.0).band == 0.2 and Hybrid(band="auto").tier(0.0).band == HYBRID_RULE[0].band
    info = auto.info()["hybrid_rule"]
    assert [t["window"] for t in info["tiers"]] == [t.window for t in HYBRID_RULE]
    assert [t["p1"] for t in info["tiers"]] == [t.p1 for t in HYBRID_RULE]
    assert info["tiers"][-1]["below_residual"] is None
    with pytest.raises(Exception, match="band"):
        Hybrid(band="wide")


def test_sgm_over_contrast_is_sgm_over_the_volume_of_contrast_normalised_images() -> None:
    from mvdepth_cli.contrast import local_contrast
    from mvdepth_cli.cost_volume import cost_volume_fast
    from mvdepth_cli.errors import MvdepthError

    ref, meas, K, world_T_ref, poses = scene = plane_scene(2.0, height=64, width=96)
    sgm = Predictor(method="sgm", net_size=(96, 64), threads=1, sgm_cost="contrast")
    imgs, homs = sgm.views([ref, *meas], [K] * 3, [world_T_ref, *poses], 96, 64, sgm.settings.sampling)
    full = cost_volume_fast(local_contrast(imgs[0]), [local_contrast(m) for m in imgs[1:]], homs, threads=1)
    np.testing.assert_allclose(sgm.predict(*scene), classical.sgm_inverse_depth(full, PLANES, threads=1),
                               rtol=1e-5, atol=1e-6)
    assert sgm.depth_method.info()["sgm_cost"] == "contrast"
    assert Predictor(method="sgm", net_size=(96, 64)).depth_method.info()["sgm_cost"] == "ad"
    with pytest.raises(MvdepthError, match="sgm cost"):
        Predictor(method="sgm", sgm_cost="census")


def test_hybrid_fill_is_checked_recorded_and_switchable(tiny_weights) -> None:
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import Hybrid

    for bad in (-0.1, float("nan"), "x", True):
        with pytest.raises(MvdepthError, match="fill"):
            Hybrid(fill=bad)
    rule = HYBRID_RULE[0]
    assert Hybrid().tier(0.0).fill_tol == rule.fill_tol and Hybrid().tier(0.0).fill_rank == rule.fill_rank
    assert Hybrid(fill=0.1).tier(0.0).fill_tol == 0.1 and Hybrid(fill=False).tier(0.0).fill_tol is None
    tiers = Hybrid().info()["hybrid_rule"]["tiers"]
    assert [(t["fill_tol"], t["fill_rank"]) for t in tiers] == [(t.fill_tol, t.fill_rank) for t in HYBRID_RULE]
    assert Hybrid().info()["hybrid_fill"] == "auto" and Hybrid(fill=False).info()["hybrid_fill"] == "off"
    scene = plane_scene(2.0, height=64, width=96)
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1)
    on, off = Predictor(**kw).predict(*scene), Predictor(hybrid_fill=False, **kw).predict(*scene)
    assert not np.array_equal(on, off) and np.array_equal(on, Predictor(**kw).predict(*scene))
    assert Predictor(hybrid_fill=0.05, **kw).hybrid_info()["hybrid_fill"] == 0.05


def test_hybrid_left_right_check_runs_for_one_measurement_frame_only(tiny_weights) -> None:
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import Hybrid

    for bad in (-1.0, float("inf"), "x", True):
        with pytest.raises(MvdepthError, match="left-right"):
            Hybrid(lr_px=bad)
    assert Hybrid(lr_px=2).tier(0.0).lr_px == 2.0 and Hybrid(lr_px=0).tier(0.0).lr_px is None
    assert Hybrid().tier(0.0).lr_px == HYBRID_RULE[0].lr_px and Hybrid(lr_px=1.5).info()["hybrid_lr_px"] == 1.5
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=64, width=96)
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1)
    one = (ref, meas[:1], K, world_T_ref, poses[:1])
    with_check, without = Predictor(hybrid_lr_px=0.5, **kw), Predictor(hybrid_lr_px=0, **kw)
    out = with_check.predict(*one)
    np.testing.assert_array_equal(out, with_check.predict(*one))
    assert not np.array_equal(out, without.predict(*one))
    two = (ref, meas, K, world_T_ref, poses)  # two measurement frames: no check
    np.testing.assert_array_equal(with_check.predict(*two), without.predict(*two))


def _square_before_wall(height: int = 64, width: int = 96, baseline_m: float = 0.15):
    """A textured square at 1 m in front of a textured wall at 3 m, seen by a reference camera and
    one camera baseline_m to its right (ray-cast, so the wall behind the square is hidden there)
    -> (ref_rgb, [meas_rgb], K, world_T_ref, [world_T_meas], true inverse depth of the reference)."""

    from conftest import textured_image

    K = geometry.make_K(0.8 * width, 0.8 * width, width / 2 - 0.5, height / 2 - 0.5)
    tex = {z: textured_image(256, 256, seed).astype(np.float32) for z, seed in ((1.0, 1), (3.0, 2))}
    square_x, square_y = (-0.1, 0.15), (-0.2, 0.2)  # metres, on the plane z = 1 m
    us, vs = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    rays_x, rays_y = (us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1]

    def render(cx: float) -> tuple[np.ndarray, np.ndarray]:
        on_square = ((rays_x + cx > square_x[0]) & (rays_x + cx < square_x[1])
                     & (rays_y > square_y[0]) & (rays_y < square_y[1]))
        img = np.zeros((height, width, 3), np.float32)
        for z in (3.0, 1.0):
            px = ((rays_x * z + cx) * 400.0 + 128.0).astype(np.float32)  # 400 texture px a metre
            py = (rays_y * z * 400.0 + 128.0).astype(np.float32)
            look = cv2.remap(tex[z], px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            img = np.where((on_square if z == 1.0 else ~on_square)[..., None], look, img)
        return np.clip(img, 0, 255).astype(np.uint8), np.where(on_square, 1.0, 1.0 / 3.0).astype(np.float32)

    ref, inv_true = render(0.0)
    meas, _ = render(baseline_m)
    world_T_meas = np.eye(4)
    world_T_meas[0, 3] = baseline_m
    return ref, [meas], K, np.eye(4), [world_T_meas], inv_true


def test_hybrid_fills_the_wall_hidden_behind_a_square_from_the_wall(tiny_weights) -> None:
    """One measurement frame, a square in front of a wall: where the measurement camera sees the
    square instead of the wall behind it, matching has nothing to go on; the fill (and the
    left-right check) give those pixels the wall's depth. The window (+-31 planes, 63 of the 64)
    holds both surfaces' planes wherever the (random) network puts its centre."""
    ref, meas, K, world_T_ref, poses, inv_true = _square_before_wall()
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1,
              hybrid_window=31, hybrid_coarse=0, hybrid_band=None)
    scene = (ref, meas, K, world_T_ref, poses)
    _, homs = Predictor(**kw).views([ref, *meas], [K] * 2, [world_T_ref, *poses], 96, 64, "pixel")
    hidden = occlusion.unseen(inv_true, PLANES, homs, [(64, 96)], 0.01) & (inv_true < 0.5)
    hidden[:, :6] = False  # the wall left of the image in the measurement camera: not the square's doing
    assert 200 < hidden.sum() < 600  # a strip ~7.7 px wide beside the square
    seen_wall = (inv_true < 0.5) & ~hidden
    seen_wall[:, :6] = False
    within = {}  # the share of pixels within 10 % of the true inverse depth: the hidden strip, the seen wall
    for name, extra in (("off", dict(hybrid_fill=False)), ("fill", dict(hybrid_lr_px=0)), ("auto", {})):
        rel = np.abs(Predictor(**kw, **extra).predict(*scene) - inv_true) / inv_true
        within[name] = (float((rel[hidden] < 0.1).mean()), float((rel[seen_wall] < 0.1).mean()))
    assert within["off"][0] < 0.8 and within["fill"][0] > within["off"][0] + 0.05, within
    assert within["auto"][0] > 0.95, within  # the left-right check finds the fattened square too
    assert all(seen > 0.9 for _, seen in within.values()), within


def test_hybrid_far_guard_is_the_last_step(tiny_weights) -> None:
    """hybrid_far_band b: the method's output is its unguarded output with the network's (bilinearly
    upsampled) estimate wherever that output is below (1 - b) x it; 0: none, None: the rule's."""
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import Hybrid

    for bad in (-0.5, 1.0, float("inf"), "x", True):
        with pytest.raises(MvdepthError, match="far band"):
            Hybrid(far_band=bad)
    assert Hybrid(far_band=0.5).tier(0.0).far_band == 0.5 and Hybrid(far_band=0).tier(0.0).far_band is None
    assert Hybrid().tier(0.0).far_band == HYBRID_RULE[0].far_band
    assert Hybrid(far_band=0.5).info()["hybrid_far_band"] == 0.5 and Hybrid().info()["hybrid_far_band"] == "auto"
    assert [t["far_band"] for t in Hybrid().info()["hybrid_rule"]["tiers"]] == [t.far_band for t in HYBRID_RULE]
    scene = plane_scene(2.0, height=64, width=96)
    kw = dict(weights=tiny_weights, method="hybrid", net_size=(96, 64), hybrid_size=(96, 64), threads=1)
    plain, guarded = Predictor(hybrid_far_band=0, **kw), Predictor(hybrid_far_band=0.3, **kw)
    ref_norm, cost = plain.cost_volume(*scene)
    prior = cv2.resize(np.asarray(plain.infer(ref_norm, cost), np.float32), (96, 64), interpolation=cv2.INTER_LINEAR)
    out = plain.predict(*scene)
    expected = refine.far_guarded(out, prior, 0.3)
    assert 0 < np.mean(expected != out) < 0.1  # the random network is near; the plane at 2 m lies behind it
    np.testing.assert_allclose(guarded.predict(*scene), expected, rtol=1e-6)
    assert np.all(guarded.predict(*scene) >= 0.7 * prior * (1 - 1e-6))
