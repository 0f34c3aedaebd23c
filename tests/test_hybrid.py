"""The hybrid method (network prior + SGM within a window around it): its limits against SGM and the
prior in closed form, the window's edge rule, and the method through `Predictor` on a plane scene.

Every test of the classical part runs on both backends (conftest's `backend` fixture)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import plane_scene
from mvdepth_cli import classical, geometry
from mvdepth_cli.predictor import METHODS, Predictor

PLANES = geometry.inverse_depth_planes(64, 0.5, 50.0)


@pytest.mark.usefixtures("backend")
def test_window_spanning_every_plane_equals_sgm() -> None:
    cost = np.random.default_rng(3).uniform(0.0, 3.0, (64, 17, 23)).astype(np.float32)
    prior = np.random.default_rng(4).uniform(PLANES[0], PLANES[-1], (17, 23)).astype(np.float32)
    hybrid = classical.hybrid_inverse_depth(cost, PLANES, prior, window=63, p1_factor=2.0, p2_factor=32.0, threads=1)
    s = classical.hybrid_spread(cost)
    sgm = classical.winner_take_all(classical.sgm_aggregate(cost, 2.0 * s, 32.0 * s, threads=1), PLANES)
    np.testing.assert_allclose(hybrid, sgm, rtol=1e-5, atol=1e-7)
    # the same from planes-last memory (the network's layout), read without a transposing copy
    planes_last = np.ascontiguousarray(cost.transpose(1, 2, 0)).transpose(2, 0, 1)
    np.testing.assert_array_equal(classical.hybrid_inverse_depth(planes_last, PLANES, prior, window=63, threads=1),
                                  hybrid)


def test_hybrid_spread_is_the_median_spread_over_a_quarter_of_the_pixels() -> None:
    cost = np.random.default_rng(9).uniform(0.0, 1.0, (9, 6, 8)).astype(np.float32)
    sub = cost[:, ::2, ::2].reshape(9, -1)
    expected = np.median(np.median(sub, axis=0) - sub.min(axis=0))
    assert classical.hybrid_spread(cost) == pytest.approx(expected, rel=1e-6)


@pytest.mark.usefixtures("backend")
def test_volume_without_information_returns_the_prior() -> None:
    cost = np.full((64, 12, 15), 0.7, np.float32)  # every plane alike: nothing to learn from the images
    prior = np.random.default_rng(5).uniform(PLANES[0], PLANES[-1], (12, 15)).astype(np.float32)
    np.testing.assert_array_equal(classical.hybrid_inverse_depth(cost, PLANES, prior, window=3), prior)


def test_windowed_minimum_finds_the_minimum_near_the_prior_and_keeps_the_prior_at_the_edge() -> None:
    d, h, w = 64, 1, 4
    total = np.ones((d, h, w), np.float32)
    total[10, 0, :] = 0.0  # a global minimum far from every prior
    # pixel 0: prior at plane 30, a local minimum (parabola vertex exactly on plane 31) inside the window
    total[30:33, 0, 0] = [0.6, 0.5, 0.6]
    # pixel 1: prior at plane 30, costs falling towards the window's lower edge -> the prior stays
    total[27:34, 0, 1] = [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    # pixel 2: prior at plane 1: the window is shifted to planes 0-6, and its minimum at plane 0 is the
    # range's own edge, so it counts
    total[0:7, 0, 2] = [0.1, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    # pixel 3: prior beside the global minimum: found, refined to plane 10 exactly
    prior = np.array([[PLANES[30], PLANES[30], PLANES[1], PLANES[11]]], np.float32)
    out = classical.windowed_minimum(total, PLANES, prior, window=3)
    assert out[0, 0] == pytest.approx(PLANES[31], rel=1e-6)
    assert out[0, 1] == prior[0, 1]
    assert out[0, 2] == pytest.approx(PLANES[0], rel=1e-6)
    assert out[0, 3] == pytest.approx(PLANES[10], rel=1e-6)


def test_windowed_minimum_checks_its_inputs() -> None:
    total = np.zeros((8, 2, 2), np.float32)
    planes = geometry.inverse_depth_planes(8)
    with pytest.raises(ValueError, match="prior shape"):
        classical.windowed_minimum(total, planes, np.zeros((3, 2)), 2)
    with pytest.raises(ValueError, match="window"):
        classical.windowed_minimum(total, planes, np.zeros((2, 2)), -1)


def test_hybrid_is_a_predictor_method_and_deterministic(tiny_weights) -> None:
    assert "hybrid" in METHODS
    scene = plane_scene(2.0, height=64, width=96)
    p = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), threads=1)
    first = p.predict(*scene)
    np.testing.assert_array_equal(first, p.predict(*scene))
    assert first.shape == (64, 96) and np.isfinite(first).all()


def test_hybrid_recovers_a_plane_the_untrained_network_misses(tiny_weights) -> None:
    # a random network knows nothing; SGM over a textured plane's cost volume does, within the window
    # wherever the prior lies near enough, and the prior itself elsewhere: never worse than the prior
    scene = plane_scene(2.0, height=64, width=96)
    net = Predictor(weights=tiny_weights, net_size=(96, 64), threads=1).predict(*scene)
    full = Predictor(weights=tiny_weights, method="hybrid", net_size=(96, 64), threads=1, hybrid_window=63)
    inner = (slice(8, -8), slice(8, -8))
    err_net = np.abs(1.0 / net[inner] - 2.0) / 2.0
    err_full = np.abs(1.0 / full.predict(*scene)[inner] - 2.0) / 2.0
    assert np.mean(err_full < 0.05) > 0.95 > np.mean(err_net < 0.05)
