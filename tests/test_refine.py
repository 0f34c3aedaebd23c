"""The refinement at the output resolution (`refine`): window costs equal the full volume's, window SGM
equals full SGM where the windows span every plane and a per-pixel loop elsewhere, the selection's
edge rule, and `hybrid_refine`'s limits (SGM, the prior).

Every test of a compiled kernel runs on both backends (conftest's `backend` fixture)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import plane_scene
from mvdepth_cli import classical, cost_volume, cost_window, geometry, native, refine

PLANES = geometry.inverse_depth_planes(64, 0.5, 50.0)


def _views(depth_m: float = 2.0, height: int = 40, width: int = 56):
    """A textured plane: normalised images and per-frame plane homographies at the images' size."""
    ref, meas, K, world_T_ref, poses = plane_scene(depth_m, height=height, width=width)
    imgs = [cost_volume.normalize_image(im) for im in [ref, *meas]]
    homs = [geometry.plane_homographies(K, K, geometry.relative_pose(world_T_ref, T), PLANES) for T in poses]
    return imgs, homs


def _path_loop(cost_hwk: np.ndarray, lo_hw: np.ndarray, p1: float, p2: float, dy: int, dx: int) -> np.ndarray:
    """One path of the windowed recursion, pixel by pixel in plain Python (the definition)."""
    h, w, k = cost_hwk.shape
    out = np.zeros((h, w, k), np.float64)
    ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
    xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
    for y in ys:
        for x in xs:
            qy, qx = y - dy, x - dx
            if not (0 <= qy < h and 0 <= qx < w):
                out[y, x] = cost_hwk[y, x]
                continue
            prev = out[qy, qx]
            m = prev.min()
            for j in range(k):
                plane = lo_hw[y, x] + j

                def at(pl: int) -> float:
                    i = pl - lo_hw[qy, qx]
                    return prev[i] if 0 <= i < k else np.inf

                v = min(at(plane), at(plane - 1) + p1, at(plane + 1) + p1, m + p2)
                out[y, x, j] = cost_hwk[y, x, j] + v - m
    return out


@pytest.mark.usefixtures("backend")
def test_window_planes_centre_the_prior_and_shift_at_the_ends() -> None:
    prior = np.array([[PLANES[30], PLANES[1], PLANES[62], np.nan]], np.float32)
    np.testing.assert_array_equal(refine.window_planes(prior, PLANES, 3), [[27, 0, 57, 0]])
    assert refine.window_planes(prior, PLANES, 40).max() == 0  # wider than the range: every plane
    with pytest.raises(ValueError, match="window"):
        refine.window_planes(prior, PLANES, -1)


@pytest.mark.skipif(not native.available(), reason="the compiled kernels were not built")
@pytest.mark.parametrize("window", [0, 3, 15, 40])
def test_window_planes_and_selection_kernels_equal_numpy(window: int) -> None:
    rng = np.random.default_rng(window)
    prior = rng.uniform(PLANES[0] - 0.1, PLANES[-1] + 0.1, (37, 45)).astype(np.float32)
    prior.flat[:64] = PLANES  # exactly on the planes
    prior.flat[64:68] = [np.nan, np.inf, -np.inf, (PLANES[10] + PLANES[11]) / 2]
    for name, inv in {"ascending": PLANES, "shuffled": rng.permutation(PLANES), "one": PLANES[:1]}.items():
        total = rng.uniform(0, 1, (*prior.shape, min(2 * window + 1, len(inv)))).astype(np.float32)
        total[0, :3] = 0.5  # flat windows keep the prior
        if total.shape[-1] >= 5:
            total[1, :3, [1, 3]] = -1.0  # a tie: the first minimum wins
        runs = []
        for on in (True, False):
            with native.using(on):
                lo = refine.window_planes(prior, inv, window)
                runs.append((lo, refine.select_in_window(total, lo, inv, np.nan_to_num(prior), threads=2)))
        for got, want in zip(*runs):
            np.testing.assert_array_equal(got, want, err_msg=name)


@pytest.mark.usefixtures("backend")
def test_window_costs_equal_the_full_volume_in_the_window() -> None:
    imgs, homs = _views()
    full = cost_volume.cost_volume_fast(imgs[0], imgs[1:], homs, threads=1)
    lo = np.random.default_rng(1).integers(0, 64 - 7 + 1, full.shape[1:]).astype(np.int32)
    window = cost_window.cost_volume_window(imgs[0], imgs[1:], homs, lo, 7, threads=2)
    np.testing.assert_allclose(window, cost_window.window_costs(full, lo, 7), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="do not fit"):
        cost_window.cost_volume_window(imgs[0], imgs[1:], homs, lo + 1, 7)


def test_plane_homographies_are_affine_in_the_inverse_depth() -> None:
    _, homs = _views()
    base, delta, step = cost_window.affine_homographies(homs)
    np.testing.assert_allclose(base[:, None] + step[None, :, None] * delta[:, None],
                               np.stack(homs).reshape(2, 64, 9), rtol=1e-12, atol=1e-9)
    bent = [h.copy() for h in homs]
    bent[0][5, 0, 0] += 1.0
    assert cost_window.affine_homographies(bent) is None


@pytest.mark.usefixtures("backend")
def test_window_sgm_over_every_plane_equals_sgm() -> None:
    cost = np.random.default_rng(3).uniform(0.0, 3.0, (16, 9, 11)).astype(np.float32)
    lo = np.zeros((9, 11), np.int32)
    full = classical.sgm_aggregate(cost, 0.2, 1.5, threads=1).transpose(1, 2, 0)
    window = refine.window_sgm_aggregate(cost_window.window_costs(cost, lo, 16), lo, 0.2, 1.5, threads=2)
    np.testing.assert_allclose(window, full, rtol=1e-5, atol=1e-5)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("direction", [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1)])
def test_window_sgm_follows_the_recursion_with_shifting_windows(direction: tuple[int, int]) -> None:
    rng = np.random.default_rng(7)
    h, w, k = 6, 7, 5
    cost = rng.uniform(0.0, 2.0, (h, w, k)).astype(np.float32)
    lo = rng.integers(0, 12, (h, w)).astype(np.int32)  # neighbours' windows overlap, or not at all
    out = refine.window_sgm_aggregate(cost, lo, 0.3, 1.1, directions=[direction], threads=1)
    np.testing.assert_allclose(out, _path_loop(cost, lo, 0.3, 1.1, *direction), rtol=1e-5, atol=1e-5)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("k", [7, 15, 21, 31])  # one to four vectors of the compiled path
def test_window_sgm_of_wide_windows_follows_the_recursion(k: int) -> None:
    rng = np.random.default_rng(k)
    h, w = 9, 11
    cost = rng.uniform(0.0, 2.0, (h, w, k)).astype(np.float32)
    lo = np.clip(20 + rng.integers(-k, k + 1, (h, w)), 0, 64 - k).astype(np.int32)
    out = refine.window_sgm_aggregate(cost, lo, 0.3, 1.1, directions=[(1, 1), (0, -1)], threads=1)
    expected = _path_loop(cost, lo, 0.3, 1.1, 1, 1) + _path_loop(cost, lo, 0.3, 1.1, 0, -1)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def test_window_sgm_checks_its_inputs() -> None:
    with pytest.raises(ValueError, match="first planes"):
        refine.window_sgm_aggregate(np.zeros((3, 4, 5), np.float32), np.zeros((4, 3), np.int32), 1.0, 2.0)
    with pytest.raises(ValueError, match="non-finite"):
        refine.window_sgm_aggregate(np.full((3, 4, 5), np.nan, np.float32), np.zeros((3, 4), np.int32), 1.0, 2.0)
    with pytest.raises(ValueError, match="penalties"):
        refine.window_sgm_aggregate(np.zeros((3, 4, 5), np.float32), np.zeros((3, 4), np.int32), -1.0, 2.0)


@pytest.mark.usefixtures("backend")
@pytest.mark.usefixtures("backend")
def test_select_in_window_refines_inside_and_keeps_the_prior_on_the_edge() -> None:
    k = 7
    total = np.ones((1, 4, k), np.float32)
    total[0, 0, 2:5] = [0.6, 0.5, 0.6]  # a minimum inside: the parabola's vertex on its plane
    total[0, 1] = np.linspace(0.2, 0.8, k)  # falling towards the window's lower edge: prior kept
    total[0, 2] = np.linspace(0.1, 0.7, k)  # the same at plane 0, the range's own edge: it counts
    # pixel 3: every cost equal: the prior
    lo = np.array([[20, 20, 0, 20]], np.int32)
    prior = np.full((1, 4), PLANES[23], np.float32)
    out = refine.select_in_window(total, lo, PLANES, prior)
    assert out[0, 0] == pytest.approx(PLANES[23], rel=1e-6)
    assert out[0, 1] == prior[0, 1] and out[0, 3] == prior[0, 3]
    assert out[0, 2] == pytest.approx(PLANES[0], rel=1e-6)


@pytest.mark.usefixtures("backend")
def test_hybrid_refine_over_every_plane_equals_sgm_and_keeps_the_prior_without_information() -> None:
    imgs, homs = _views()
    full = cost_volume.cost_volume_fast(imgs[0], imgs[1:], homs, threads=1)
    prior = np.random.default_rng(4).uniform(PLANES[0], PLANES[-1], full.shape[1:]).astype(np.float32)
    s = 0.25
    out = refine.hybrid_refine(imgs[0], imgs[1:], homs, PLANES, prior, s, window=63, threads=1)
    sgm = classical.winner_take_all(classical.sgm_aggregate(full, 2.0 * s, 32.0 * s, threads=1), PLANES)
    np.testing.assert_allclose(out, sgm, rtol=1e-5, atol=1e-6)
    blank = [np.zeros_like(imgs[0])] * 3  # every plane alike: nothing to learn from the images
    np.testing.assert_array_equal(refine.hybrid_refine(blank[0], blank[1:], homs, PLANES, prior, s, 3), prior)


@pytest.mark.usefixtures("backend")
def test_coarse_to_fine_is_the_full_refinement_of_the_coarse_ones_result() -> None:
    import cv2

    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=40, width=56)
    imgs = [cost_volume.normalize_image(im) for im in [ref, *meas]]
    homs = [geometry.plane_homographies(K, K, geometry.relative_pose(world_T_ref, T), PLANES) for T in poses]
    K_half = np.diag([0.5, 0.5, 1.0]) @ K
    K_half[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5  # pixel centres of the half-size grid
    small = [cv2.resize(im, (28, 20), interpolation=cv2.INTER_AREA) for im in imgs]
    small_homs = [geometry.plane_homographies(K_half, K_half, geometry.relative_pose(world_T_ref, T), PLANES)
                  for T in poses]
    prior = np.full((40, 56), PLANES[40], np.float32)
    full, coarse = (imgs[0], imgs[1:], homs), (small[0], small[1:], small_homs)
    # the fine window over every plane: SGM at the full size, whatever the coarse stage did
    out = refine.hybrid_refine_coarse_to_fine(full, coarse, PLANES, prior, 0.25, 5, 63, threads=1)
    np.testing.assert_allclose(out, refine.hybrid_refine(*full, PLANES, prior, 0.25, 63, threads=1), rtol=1e-6)
    # a fine window of one plane says nothing: the prior plus the coarse stage's change, upsampled
    small_prior = cv2.resize(prior, (28, 20), interpolation=cv2.INTER_AREA)
    first = refine.hybrid_refine(*coarse, PLANES, small_prior, 0.25, 9, threads=1)
    out = refine.hybrid_refine_coarse_to_fine(full, coarse, PLANES, prior, 0.25, 9, 0, threads=1)
    np.testing.assert_allclose(out, prior + cv2.resize(first - small_prior, (56, 40), interpolation=cv2.INTER_LINEAR),
                               rtol=1e-6)
    # the band is against the prior: nothing may move more than band x it
    banded = refine.hybrid_refine_coarse_to_fine(full, coarse, PLANES, prior, 0.25, 9, 3, band=0.1, threads=1)
    moved = banded != prior
    assert np.all(np.abs(banded - prior) <= 0.1 * prior + 1e-6) and moved.any()
    # a prior 7 planes off the plane at 2 m: the coarse stage (+-9) reaches it, the fine one (+-3) alone not
    near = np.full((40, 56), PLANES[int(np.argmin(np.abs(PLANES - 0.5))) + 7], np.float32)
    inner = (slice(6, -6), slice(6, -6))  # the border sees the warps' zero padding
    found = refine.hybrid_refine_coarse_to_fine(full, coarse, PLANES, near, 0.25, 9, 3, threads=1)
    alone = refine.hybrid_refine(*full, PLANES, near, 0.25, 3, threads=1)
    assert np.mean(np.abs(1.0 / found[inner] - 2.0) < 0.1) > 0.9 > np.mean(np.abs(1.0 / alone[inner] - 2.0) < 0.1)


@pytest.mark.usefixtures("backend")
def test_hybrid_refine_finds_the_plane_near_a_rough_prior() -> None:
    imgs, homs = _views(depth_m=2.0, height=48, width=64)
    prior = np.full((48, 64), 1.0 / 2.3, np.float32)  # 15 % off: a few planes away
    out = refine.hybrid_refine(imgs[0], imgs[1:], homs, PLANES, prior, 0.25, window=5, threads=2)
    inner = out[8:-8, 12:-12]  # where both measurement cameras see the plane
    assert np.mean(np.abs(1.0 / inner - 2.0) / 2.0 < 0.02) > 0.95


@pytest.mark.usefixtures("backend")
def test_select_in_window_with_a_band_keeps_the_prior_where_the_minimum_is_far_from_it() -> None:
    k = 7
    total = np.ones((1, 2, k), np.float32)
    total[0, :, 5] = 0.0  # the minimum two planes above each prior's
    lo = np.array([[0, 20]], np.int32)
    prior = np.array([[PLANES[3], PLANES[23]]], np.float32)
    # near plane 3 (far from the camera) two planes are +-50 % of inverse depth; near plane 23, ~10 %
    assert abs(PLANES[5] - PLANES[3]) > 0.3 * PLANES[3] and abs(PLANES[25] - PLANES[23]) < 0.3 * PLANES[23]
    out = refine.select_in_window(total, lo, PLANES, prior, band=0.3)
    assert out[0, 0] == prior[0, 0]
    assert out[0, 1] == pytest.approx(PLANES[25], rel=1e-6)
    np.testing.assert_allclose(refine.select_in_window(total, lo, PLANES, prior)[0], [PLANES[5], PLANES[25]], rtol=1e-6)
    with pytest.raises(ValueError, match="band"):
        refine.select_in_window(total, lo, PLANES, prior, band=-1.0)


def test_subdivided_planes_are_uniform_between_the_planes_with_exact_homographies() -> None:
    _, homs = _views()
    fine, fine_homs = refine.subdivided_planes(PLANES, homs, 4)
    assert fine.shape == (63 * 4 + 1,) and fine.dtype == PLANES.dtype
    np.testing.assert_allclose(fine[::4], PLANES, rtol=1e-12)
    np.testing.assert_allclose(np.diff(fine), (PLANES[1] - PLANES[0]) / 4, rtol=1e-9)
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=40, width=56)
    for H, T in zip(fine_homs, poses):  # the homographies of the planes at those inverse depths
        np.testing.assert_allclose(H, geometry.plane_homographies(K, K, geometry.relative_pose(world_T_ref, T), fine),
                                   rtol=1e-9, atol=1e-9)
    same, same_homs = refine.subdivided_planes(PLANES, homs, 1)
    assert same is PLANES and all(a is b for a, b in zip(same_homs, homs))
    with pytest.raises(ValueError, match="label"):
        refine.subdivided_planes(PLANES, homs, 0)


def test_labels_per_plane_keep_neighbouring_labels_within_the_step_and_the_kernel() -> None:
    K = geometry.make_K(300.0, 300.0, 160.0, 128.0)
    meas_T_ref = np.eye(4)
    meas_T_ref[0, 3] = -0.2
    homs = [geometry.plane_homographies(K, K, meas_T_ref, PLANES)]  # 1.886 px between planes
    prior = np.full((256, 320), 0.5, np.float32)
    assert [refine.labels_per_plane(prior, PLANES, homs, s, 3) for s in (2.0, 1.0, 0.5, 0.1)] == [1, 2, 4, 5]
    assert refine.labels_per_plane(prior, PLANES, homs, 0.1, 7) == 2  # +-7 planes: at most +-15 labels
    assert refine.labels_per_plane(prior, PLANES, homs, 0.1, 63) == 1
    with pytest.raises(ValueError, match="sub-plane"):
        refine.labels_per_plane(prior, PLANES, homs, 0.0, 3)


@pytest.mark.usefixtures("backend")
def test_labels_between_planes_find_a_plane_between_two_planes_far_apart_in_the_images() -> None:
    depth = 1.0 / (0.5 * (PLANES[10] + PLANES[11]))  # midway between two planes, 2.9 m
    ref, meas, K, world_T_ref, poses = plane_scene(depth, height=64, width=128, baseline_m=1.0, n_meas=1)
    imgs = [cost_volume.normalize_image(im) for im in [ref, *meas]]
    homs = [geometry.plane_homographies(K, K, geometry.relative_pose(world_T_ref, T), PLANES) for T in poses]
    assert geometry.plane_step_px(homs, 128, 64).min() > 3.0  # texture skipped between planes
    prior = np.full((64, 128), PLANES[9], np.float32)
    err = {}
    for sub_px in (None, 1.0, 10.0):
        out = refine.hybrid_refine(imgs[0], imgs[1:], homs, PLANES, prior, 0.25, window=3, threads=1, sub_px=sub_px)
        err[sub_px] = np.median(np.abs(out[8:-8] * depth - 1.0))
        if sub_px == 10.0:  # planes within 10 px: no labels between them
            np.testing.assert_array_equal(out, refine.hybrid_refine(imgs[0], imgs[1:], homs, PLANES, prior, 0.25,
                                                                    window=3, threads=1))
    assert err[1.0] < 0.005 < 0.02 < err[None]


def test_far_guard_keeps_the_prior_only_where_the_result_is_far_behind_it() -> None:
    """far_band 0.8: the result stands down to 0.2 x the prior's inverse depth (5 x its depth), nearer
    and a little farther are kept; anything farther takes the prior; bad bands are refused."""
    prior = np.full((2, 3), 0.5, np.float32)
    inv = np.array([[0.5, 2.0, 0.1], [0.0999, 0.3, 0.01]], np.float32)
    out = refine.far_guarded(inv, prior, 0.8)
    np.testing.assert_array_equal(out, np.array([[0.5, 2.0, 0.1], [0.5, 0.3, 0.5]], np.float32))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(refine.far_guarded(inv, prior, 0.0), np.maximum(inv, prior))
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="far_band"):
            refine.far_guarded(inv, prior, bad)
