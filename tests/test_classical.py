"""Classical baselines: SGM aggregation against a plain per-pixel loop, SGM vs winner-take-all on a
synthetic textureless scene, uniform costs, and the parabola refinement against closed forms.

Every test runs twice: with the compiled kernels (`native`, skipped where they were not built)
and with the numpy / torch code."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mvdepth_cli import classical, geometry, native
from mvdepth_cli.sgm_sweep import SGM_PATHS

PLANES_64 = geometry.inverse_depth_planes(64, 0.5, 50.0)


pytestmark = pytest.mark.usefixtures("backend")  # conftest's: compiled kernels, then the torch code


@pytest.mark.parametrize("shape", [(64, 23, 37), (13, 9, 21), (5, 4, 17), (1, 3, 3), (1030, 3, 4)])
def test_compiled_and_torch_sweeps_agree(backend: str, shape: tuple[int, int, int]) -> None:
    # plane counts that are not a power of 2 pad the median's sorting network; widths not a multiple of 16;
    # more than 1024 planes take numpy's argmin
    if backend != "native":
        pytest.skip("compares the compiled kernels with the torch code")
    cost = np.random.default_rng(sum(shape)).uniform(0.0, 3.0, shape).astype(np.float32)
    planes = geometry.inverse_depth_planes(shape[0], 0.5, 50.0) if shape[0] > 1 else np.array([0.5])
    fast = (classical.cost_spread(cost), classical.sgm_aggregate(cost, 0.3, 2.0, threads=2),
            classical.sgm_inverse_depth(cost, planes, threads=2), classical.sgm_inverse_depth(cost, planes, threads=1))
    native.use_native(False)
    slow = (classical.cost_spread(cost), classical.sgm_aggregate(cost, 0.3, 2.0),
            classical.sgm_inverse_depth(cost, planes))
    assert fast[0] == pytest.approx(slow[0], rel=1e-6)
    np.testing.assert_allclose(fast[1], slow[1], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(fast[2], slow[2], rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(fast[2], fast[3])  # the same numbers on one thread or two


def sgm_path_loop(cost_dhw: np.ndarray, p1: float, p2: float, dy: int, dx: int) -> np.ndarray:
    """L_r of one path direction (dy, dx), pixel by pixel and label by label, in float64."""
    n_labels, h, w = cost_dhw.shape
    L = np.zeros((n_labels, h, w))
    ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
    xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
    for y in ys:
        for x in xs:
            qy, qx = y - dy, x - dx
            if not (0 <= qy < h and 0 <= qx < w):
                L[:, y, x] = cost_dhw[:, y, x]
                continue
            prev = L[:, qy, qx]
            best = min(prev)
            for d in range(n_labels):
                options = [prev[d], best + p2]
                if d > 0:
                    options.append(prev[d - 1] + p1)
                if d < n_labels - 1:
                    options.append(prev[d + 1] + p1)
                L[d, y, x] = cost_dhw[d, y, x] + min(options) - best
    return L


@pytest.fixture(scope="module")
def small_volume() -> np.ndarray:
    return np.random.default_rng(3).uniform(0.0, 4.0, (8, 7, 9)).astype(np.float32)


@pytest.mark.parametrize("direction", SGM_PATHS[8])
def test_each_path_direction_matches_the_loop(small_volume: np.ndarray, direction: tuple[int, int]) -> None:
    p1, p2 = 0.7, 2.5
    fast = classical.sgm_aggregate(small_volume, p1, p2, directions=[direction])
    np.testing.assert_allclose(fast, sgm_path_loop(small_volume, p1, p2, *direction), rtol=0, atol=1e-5)


@pytest.mark.parametrize("paths", [4, 8])
@pytest.mark.parametrize("threads", [1, 2, None])
def test_sum_over_paths_matches_the_loop(small_volume: np.ndarray, paths: int, threads: int | None) -> None:
    p1, p2 = 0.7, 2.5
    expected = sum(sgm_path_loop(small_volume, p1, p2, *r) for r in SGM_PATHS[paths])
    before = torch.get_num_threads()
    fast = classical.sgm_aggregate(small_volume, p1, p2, paths=paths, threads=threads)
    assert torch.get_num_threads() == before
    assert fast.shape == small_volume.shape and fast.dtype == np.float32
    np.testing.assert_allclose(fast, expected, rtol=0, atol=1e-5)


def test_aggregation_of_lines_and_tall_images_matches_the_loop() -> None:
    # Images taller than wide, and single rows / columns, exercise the schedule's unequal sweeps.
    rng = np.random.default_rng(4)
    for shape in [(5, 11, 4), (5, 1, 6), (5, 6, 1), (3, 1, 1)]:
        cost = rng.uniform(0.0, 3.0, shape).astype(np.float32)
        expected = sum(sgm_path_loop(cost, 0.5, 1.5, *r) for r in SGM_PATHS[8])
        np.testing.assert_allclose(classical.sgm_aggregate(cost, 0.5, 1.5), expected, rtol=0, atol=1e-5)


def test_images_wider_than_tall_match_the_loop() -> None:
    # the vertical paths finish first: the later steps run on the horizontal and diagonal rows only
    cost = np.random.default_rng(6).uniform(0.0, 3.0, (4, 3, 20)).astype(np.float32)
    expected = sum(sgm_path_loop(cost, 0.5, 1.5, *r) for r in SGM_PATHS[8])
    np.testing.assert_allclose(classical.sgm_aggregate(cost, 0.5, 1.5), expected, rtol=0, atol=1e-5)


def test_zero_penalties_sum_the_raw_cost(small_volume: np.ndarray) -> None:
    np.testing.assert_allclose(classical.sgm_aggregate(small_volume, 0.0, 0.0), 8 * small_volume, rtol=1e-6)


def rectified_scene(textured_interiors: bool, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost volume of a rectified pair of fronto-parallel planes, the true plane label per pixel and
    a mask of the planes' interiors that the measurement camera sees.

    The measurement camera sits to the side with its principal point moved so that plane k shifts
    pixels by exactly k (disparity = f b (rho_k - rho_0), f b = 1 / plane step): a background plane
    (label 14) and a nearer rectangle (label 41). Each plane is textured in a band 3 px wide along
    its edges and, unless `textured_interiors`, one flat grey inside; both images get mild noise.
    The measurement image is painted far to near; what neither plane covers there is noise.
    """
    rng = np.random.default_rng(seed)
    h, w, n_planes, edge = 40, 150, 64, 3
    top, bottom, left, right = 8, 32, 70, 130
    label_hw = np.full((h, w), 14)
    label_hw[top:bottom, left:right] = 41
    flat_hw = np.zeros((h, w), bool)
    flat_hw[edge:-edge, edge:-edge] = True
    flat_hw[top - edge:bottom + edge, left - edge:right + edge] = False
    flat_hw[top + edge:bottom - edge, left + edge:right - edge] = True
    ref_hw = rng.uniform(0, 1, (h, w))
    if not textured_interiors:
        ref_hw[flat_hw] = np.where(label_hw == 41, 0.7, 0.3)[flat_hw]
    meas_hw = rng.uniform(0, 1, (h, w))
    seen_from_x = np.full((h, w), -1)  # which reference column each measurement pixel shows
    ys, xs = np.mgrid[0:h, 0:w]
    for label in (14, 41):
        on = (label_hw == label) & (xs - label >= 0)
        meas_hw[ys[on], xs[on] - label] = ref_hw[on]
        seen_from_x[ys[on], xs[on] - label] = xs[on]
    visible_hw = seen_from_x[ys, np.maximum(xs - label_hw, 0)] == xs
    ref_hw = ref_hw + rng.normal(0, 0.01, (h, w))
    meas_hw = meas_hw + rng.normal(0, 0.01, (h, w))
    cost_dhw = np.empty((n_planes, h, w), np.float32)
    for k in range(n_planes):
        shifted = np.zeros((h, w))  # zero outside the measurement image, as the real cost volume
        shifted[:, k:] = meas_hw[:, : w - k]
        cost_dhw[k] = np.abs(ref_hw - shifted)
    return cost_dhw, label_hw, flat_hw & visible_hw


def share_within(inv_depth_hw: np.ndarray, label_hw: np.ndarray, mask: np.ndarray, rel: float = 0.05) -> float:
    depth_true = 1.0 / PLANES_64[label_hw]
    return float(np.mean(np.abs(1.0 / inv_depth_hw[mask] - depth_true[mask]) <= rel * depth_true[mask]))


def test_sgm_recovers_textureless_interiors_where_winner_take_all_fails() -> None:
    cost_dhw, label_hw, interior = rectified_scene(textured_interiors=False)
    sgm = share_within(classical.sgm_inverse_depth(cost_dhw, PLANES_64), label_hw, interior)
    wta = share_within(classical.planesweep_inverse_depth(cost_dhw, PLANES_64, box=1), label_hw, interior)
    box = share_within(classical.planesweep_inverse_depth(cost_dhw, PLANES_64, box=5), label_hw, interior)
    # measured: SGM 0.89, plain winner-take-all 0.07, after a 5 x 5 box 0.36
    assert sgm >= 0.8
    assert sgm >= 2 * wta and sgm >= 2 * box


def test_both_methods_recover_a_textured_scene() -> None:
    cost_dhw, label_hw, interior = rectified_scene(textured_interiors=True)
    for inv_depth in (classical.sgm_inverse_depth(cost_dhw, PLANES_64),
                      classical.planesweep_inverse_depth(cost_dhw, PLANES_64, box=5)):
        assert inv_depth.shape == label_hw.shape and inv_depth.dtype == np.float32
        assert share_within(inv_depth, label_hw, interior) >= 0.95


@pytest.mark.parametrize("cost_dhw", [np.full((64, 12, 10), 3.5, np.float32),
                                      np.broadcast_to(np.random.default_rng(1).uniform(0, 5, (1, 12, 10)),
                                                      (64, 12, 10)).astype(np.float32),
                                      np.zeros((64, 12, 10), np.float32)])
def test_a_cost_without_information_gives_a_finite_constant_answer(cost_dhw: np.ndarray) -> None:
    assert classical.cost_spread(cost_dhw) == 0.0
    for inv_depth in (classical.sgm_inverse_depth(cost_dhw, PLANES_64),
                      classical.planesweep_inverse_depth(cost_dhw, PLANES_64)):
        assert np.all(np.isfinite(inv_depth))
        assert np.ptp(inv_depth) == 0.0
        np.testing.assert_allclose(inv_depth, PLANES_64[0], rtol=1e-6)  # the far plane, first of the ties


def test_cost_spread_closed_form() -> None:
    # plane k costs k * a(pixel): median over 8 planes 3.5 a, min 0; pixels' a = 1, 2, 4, 4, 10.
    a_hw = np.array([[1.0, 2.0, 4.0, 4.0, 10.0]])
    cost_dhw = (np.arange(8.0)[:, None, None] * a_hw[None]).astype(np.float32)
    assert classical.cost_spread(cost_dhw) == pytest.approx(3.5 * 4.0)
    # the planes' order does not matter, an offset per pixel does not either
    rng = np.random.default_rng(2)
    shuffled = cost_dhw[rng.permutation(8)] + rng.uniform(0, 9, (1, 1, 5)).astype(np.float32)
    assert classical.cost_spread(shuffled) == pytest.approx(3.5 * 4.0, rel=1e-6)


def test_parabola_refinement_finds_the_vertex_between_planes() -> None:
    # cost(k) = a (k - k0)^2 + b: the fit through the cheapest plane and its neighbours is exact.
    h, w = 6, 7
    rng = np.random.default_rng(5)
    k0_hw = rng.uniform(1.0, 62.0, (h, w))
    a_hw = rng.uniform(0.5, 2.0, (h, w))
    k = np.arange(64.0)[:, None, None]
    cost_dhw = (a_hw * (k - k0_hw) ** 2 + 3.0).astype(np.float64)
    step = PLANES_64[1] - PLANES_64[0]
    expected = PLANES_64[0] + k0_hw * step
    inv_depth = classical.planesweep_inverse_depth(cost_dhw.astype(np.float32), PLANES_64, box=1)
    np.testing.assert_allclose(inv_depth, expected, rtol=1e-4)
    # the same along the last axis, as SGM calls it
    np.testing.assert_allclose(classical.winner_take_all(cost_dhw.transpose(1, 2, 0), PLANES_64, axis=2),
                               expected, rtol=1e-6)


def test_parabola_refinement_stays_inside_the_plane_range() -> None:
    k = np.arange(64.0)[:, None, None]
    beyond_near = ((k - 66.0) ** 2).astype(np.float32) * np.ones((1, 2, 2), np.float32)
    beyond_far = ((k + 3.0) ** 2).astype(np.float32) * np.ones((1, 2, 2), np.float32)
    np.testing.assert_allclose(classical.planesweep_inverse_depth(beyond_near, PLANES_64, box=1), PLANES_64[-1])
    np.testing.assert_allclose(classical.planesweep_inverse_depth(beyond_far, PLANES_64, box=1), PLANES_64[0])


def test_box_filter_is_a_mean_over_the_window() -> None:
    # one plane is cheapest at a single pixel only: a 3x3 mean spreads it over that pixel's 3x3
    # neighbourhood (a mean cost of 0 beats plane 20's 0.5), and the rest of the image keeps plane 20.
    cost_dhw = np.ones((64, 9, 9), np.float32)
    cost_dhw[20] = 0.5
    cost_dhw[40, 4, 4] = -8.0
    inv_depth = classical.planesweep_inverse_depth(cost_dhw, PLANES_64, box=3)
    near = np.zeros((9, 9), bool)
    near[3:6, 3:6] = True
    np.testing.assert_allclose(inv_depth[near], PLANES_64[40])
    np.testing.assert_allclose(inv_depth[~near], PLANES_64[20])


def test_bad_arguments_raise() -> None:
    cost = np.ones((8, 4, 5), np.float32)
    with pytest.raises(ValueError):
        classical.sgm_aggregate(cost, -1.0, 2.0)
    with pytest.raises(ValueError):
        classical.sgm_aggregate(cost, 1.0, 2.0, paths=6)
    with pytest.raises(ValueError):
        classical.sgm_aggregate(cost, 1.0, 2.0, directions=[(2, 0)])
    with pytest.raises(ValueError):
        classical.sgm_aggregate(cost, 1.0, 2.0, threads=0)
    with pytest.raises(ValueError):
        classical.planesweep_inverse_depth(cost, PLANES_64, box=3)  # 64 inverse depths for 8 planes
    with pytest.raises(ValueError):
        classical.planesweep_inverse_depth(cost, np.arange(8.0), box=0)
    cost[0, 0, 0] = np.nan
    with pytest.raises(ValueError):
        classical.sgm_inverse_depth(cost, np.arange(8.0))


def test_a_direction_given_twice_counts_twice(small_volume: np.ndarray) -> None:
    once = classical.sgm_aggregate(small_volume, 0.7, 2.5, directions=[(1, -1)])
    twice = classical.sgm_aggregate(small_volume, 0.7, 2.5, directions=[(1, -1), (0, 1), (1, -1)])
    np.testing.assert_allclose(twice, 2 * once + classical.sgm_aggregate(small_volume, 0.7, 2.5, directions=[(0, 1)]),
                               rtol=1e-6, atol=1e-5)
