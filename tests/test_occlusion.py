"""Pixels no measurement frame sees (`occlusion.unseen`) and their fill from the background
(`occlusion.fill_from_background`): closed forms of a square in front of a wall seen by a camera
moved sideways, the two backends against each other, and bad input.

Every test of a compiled kernel runs on both backends (conftest's `backend` fixture)."""
from __future__ import annotations

import numpy as np
import pytest

from mvdepth_cli import geometry, native, occlusion

PLANES = geometry.inverse_depth_planes(64, 0.5, 50.0)
FX, H, W = 100.0, 32, 64
K = geometry.make_K(FX, FX, W / 2, H / 2)
WALL, SQUARE = 0.3, 1.0  # inverse depths (1/m): a wall at 3.3 m, a square at 1 m
SQUARE_COLS = slice(30, 40)


def _homs(baseline_x_m: float) -> np.ndarray:
    """Plane homographies to a camera at +baseline along the reference camera's x axis."""
    world_T_meas = np.eye(4)
    world_T_meas[0, 3] = baseline_x_m
    return geometry.plane_homographies(K, K, geometry.relative_pose(np.eye(4), world_T_meas), PLANES)


def _wall_and_square() -> np.ndarray:
    inv = np.full((H, W), WALL, np.float32)
    inv[8:24, SQUARE_COLS] = SQUARE
    return inv


def test_projection_is_the_closed_form_of_a_sideways_move() -> None:
    """A camera b m to the right sees reference pixel u at u - fx b rho, at the same depth."""
    inv = np.random.default_rng(0).uniform(PLANES[0], PLANES[-1], (H, W)).astype(np.float32)
    u, v, z = occlusion.project_at_inverse_depth(inv, PLANES, _homs(0.1))
    cols = np.arange(W)[None, :]
    np.testing.assert_allclose(u, cols - FX * 0.1 * inv.astype(np.float64), atol=1e-9)
    np.testing.assert_allclose(v, np.broadcast_to(np.arange(H)[:, None], (H, W)), atol=1e-9)
    np.testing.assert_allclose(z, 1.0 / inv.astype(np.float64), rtol=1e-9)


def test_wall_hidden_behind_the_square_and_outside_the_image(backend: str) -> None:
    """b = 0.1 m: the square (10 px of shift) lands on measurement columns 20..29 (splatted onto
    20..30), where the wall (3 px of shift) of reference columns 23..29 lands: hidden; the wall's
    columns 0..2 land left of the image. Everything else is seen, the square itself included."""
    unseen = occlusion.unseen(_wall_and_square(), PLANES, [_homs(0.1)], [(H, W)])
    expected = np.zeros(W, bool)
    expected[:3] = expected[23:30] = True
    np.testing.assert_array_equal(unseen[10:22], np.broadcast_to(expected, (12, W)))  # rows inside the square's
    np.testing.assert_array_equal(unseen[:6], np.broadcast_to(np.arange(W) < 3, (6, W)))  # above it: the edge


def test_a_second_frame_on_the_other_side_sees_what_the_first_does_not(backend: str) -> None:
    both = occlusion.unseen(_wall_and_square(), PLANES, [_homs(0.1), _homs(-0.1)], [(H, W), (H, W)])
    assert not both.any()
    alone = occlusion.unseen(_wall_and_square(), PLANES, [_homs(-0.1)], [(H, W)])
    assert alone[10:22, 40:48].all() and alone[10:22, -3:].all()  # hidden right of the square, and the right edge
    assert not alone[10:22, 3:40].any() and not alone[10:22, 48:-3].any()


def test_tolerance_and_invalid_depths(backend: str) -> None:
    """A wall slightly behind a surface in front of it counts as seen within the tolerance; a
    non-positive inverse depth is never seen."""
    inv = _wall_and_square()
    inv[8:24, SQUARE_COLS] = WALL * 1.04  # 4 % nearer than the wall: within 5 %, beyond 2 %
    loose = occlusion.unseen(inv, PLANES, [_homs(0.1)], [(H, W)], tol=0.05)
    tight = occlusion.unseen(inv, PLANES, [_homs(0.1)], [(H, W)], tol=0.02)
    assert loose[10:22, 3:].sum() == 0 and tight[10:22, 3:].sum() > 0
    inv[0, 10] = 0.0
    assert occlusion.unseen(inv, PLANES, [_homs(0.1)], [(H, W)])[0, 10]


def test_backends_agree_on_random_scenes() -> None:
    if not native.available():
        pytest.skip("the compiled kernels were not built")
    rng = np.random.default_rng(1)
    inv = np.clip(rng.uniform(0.2, 1.2, (H // 4, W // 4)).repeat(4, 0).repeat(4, 1)
                  + rng.normal(0, 0.02, (H, W)), PLANES[0], PLANES[-1]).astype(np.float32)
    homs = [_homs(0.1), _homs(-0.05)]
    mask = rng.random((H, W)) < 0.4
    with native.using(True):
        got = occlusion.unseen(inv, PLANES, homs, [(H, W)] * 2), [occlusion.fill_from_background(inv, mask, r)
                                                                   for r in range(4)]
    with native.using(False):
        want = occlusion.unseen(inv, PLANES, homs, [(H, W)] * 2), [occlusion.fill_from_background(inv, mask, r)
                                                                    for r in range(4)]
    np.testing.assert_array_equal(got[0], want[0])
    for a, b in zip(got[1], want[1]):
        np.testing.assert_array_equal(a, b)


def test_fill_takes_the_farther_side(backend: str) -> None:
    """A hole 4 px wide across the whole height between a near left part and a far right one: its
    8 paths reach the near side, the far one or (up, down, diagonals leaving the image) nothing, as
    many on each side; ranks 0 and 1 give the far side's everywhere, and 4 rows from the top and the
    bottom, where 3 paths reach each side, rank 2 too and rank 3 the near side's."""
    inv = np.full((12, 12), 0.25, np.float32)
    inv[:, :4] = 1.0
    mask = np.zeros(inv.shape, bool)
    mask[:, 4:8] = True
    garbage = inv * np.where(mask, 7.0, 1.0)
    for rank in (0, 1):
        np.testing.assert_array_equal(occlusion.fill_from_background(garbage, mask, rank), inv)
    np.testing.assert_array_equal(occlusion.fill_from_background(garbage, mask, 2)[4:8], inv[4:8])
    out = occlusion.fill_from_background(garbage, mask, 3)
    assert (out[4:8, 4:8] == 1.0).all() and (out[~mask] == inv[~mask]).all()


def test_fill_is_robust_to_one_far_outlier(backend: str) -> None:
    """A hole in a plane with one wrong far value on one of its paths: rank 0 takes it, rank 1 not."""
    inv = np.full((9, 9), 0.5, np.float32)
    mask = np.zeros(inv.shape, bool)
    mask[4, 4] = True
    inv[4, 4] = 9.0
    inv[4, 5] = 0.1  # the right path's nearest seen pixel
    assert occlusion.fill_from_background(inv, mask, 0)[4, 4] == np.float32(0.1)
    assert occlusion.fill_from_background(inv, mask, 1)[4, 4] == np.float32(0.5)


def test_fill_keeps_what_nothing_reaches(backend: str) -> None:
    inv = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(occlusion.fill_from_background(inv, np.ones((3, 4), bool)), inv)
    np.testing.assert_array_equal(occlusion.fill_from_background(inv, np.zeros((3, 4), bool)), inv)


def test_bad_input() -> None:
    inv = _wall_and_square()
    with pytest.raises(ValueError, match="mask of its shape"):
        occlusion.fill_from_background(inv, np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="rank"):
        occlusion.fill_from_background(inv, np.zeros(inv.shape, bool), 8)
    with pytest.raises(ValueError, match="tolerance"):
        occlusion.unseen(inv, PLANES, [_homs(0.1)], [(H, W)], tol=-1.0)
    with pytest.raises(ValueError, match="one image size per measurement frame"):
        occlusion.unseen(inv, PLANES, [_homs(0.1)], [])
    with pytest.raises(ValueError, match="homographies"):
        occlusion.unseen(inv, PLANES, [_homs(0.1)[:3]], [(H, W)])


def test_left_right_check_of_exact_estimates() -> None:
    """Both views' true inverse depths: the wall hidden behind the square (its round trip lands on
    the square in the measurement view and comes back 7 px off) and the wall outside the measurement
    image fail; every other pixel comes back to itself."""
    meas_inv = np.full((H, W), WALL, np.float32)
    meas_inv[8:24, 20:30] = SQUARE  # the square 10 px to the left in the camera 0.1 m to the right
    bad = occlusion.inconsistent(_wall_and_square(), meas_inv, PLANES, _homs(0.1), _homs(-0.1), max_px=1.0)
    expected = np.zeros(W, bool)
    expected[:3] = expected[23:30] = True
    np.testing.assert_array_equal(bad[10:22], np.broadcast_to(expected, (12, W)))
    np.testing.assert_array_equal(bad[:6], np.broadcast_to(np.arange(W) < 3, (6, W)))
    # a measurement estimate 2 px of shift off everywhere fails a 1 px check and passes a 3 px one
    off = np.full((H, W), WALL + 0.02, np.float32)  # 0.02 1/m x 100 px x 0.1 m = 0.2 px: passes
    assert not occlusion.inconsistent(np.full((H, W), WALL, np.float32), off, PLANES, _homs(0.1), _homs(-0.1))[:, 3:].any()
    off = np.full((H, W), WALL + 0.2, np.float32)  # 2 px
    plain = np.full((H, W), WALL, np.float32)
    assert occlusion.inconsistent(plain, off, PLANES, _homs(0.1), _homs(-0.1), 1.0)[:, 3:].all()
    assert not occlusion.inconsistent(plain, off, PLANES, _homs(0.1), _homs(-0.1), 3.0)[:, 3:].any()
    with pytest.raises(ValueError, match="left-right tolerance"):
        occlusion.inconsistent(plain, off, PLANES, _homs(0.1), _homs(-0.1), -1.0)
