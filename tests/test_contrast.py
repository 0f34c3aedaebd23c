"""Local contrast normalisation (`contrast.local_contrast`): closed forms (a flat image is 0, a gain
and an offset change nothing once the floor scales with the gain, a step edge is odd about it) and
bad input; the compiled kernel against OpenCV's filters (every closed-form test runs on both:
conftest's `backend` fixture) and its row bands against one band."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from mvdepth_cli import native
from mvdepth_cli.contrast import gaussian_taps, local_contrast


@pytest.mark.usefixtures("backend")
def test_a_flat_image_is_zero_and_shapes_are_kept() -> None:
    flat = np.full((20, 30, 3), 0.7, np.float32)
    out = local_contrast(flat)
    assert out.shape == (20, 30, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, 0.0, atol=1e-5)
    assert local_contrast(flat[..., 0]).shape == (20, 30)


@pytest.mark.usefixtures("backend")
def test_gain_and_offset_change_nothing_when_the_floor_scales_with_the_gain() -> None:
    img = np.random.default_rng(3).uniform(0.0, 1.0, (40, 48, 3)).astype(np.float32)
    base = local_contrast(img, sigma_px=2.0, floor=0.01)
    np.testing.assert_allclose(local_contrast(3.0 * img - 5.0, sigma_px=2.0, floor=0.03), base, atol=1e-4)
    # textured input comes out with about unit local standard deviation, whatever its own contrast
    assert 0.8 < float(local_contrast(0.05 * img, sigma_px=2.0, floor=1e-4).std()) < 1.05


@pytest.mark.usefixtures("backend")
def test_a_step_edge_is_odd_about_the_step_and_zero_far_from_it() -> None:
    img = np.zeros((16, 64), np.float32)
    img[:, 32:] = 1.0
    out = local_contrast(img, sigma_px=2.0, floor=0.01)
    np.testing.assert_allclose(out[:, 31], -out[:, 32], atol=1e-4)
    assert out[0, 31] < -0.5 and out[0, 32] > 0.5
    np.testing.assert_allclose(out[:, :16], 0.0, atol=1e-4)
    np.testing.assert_allclose(out[:, 48:], 0.0, atol=1e-4)


@pytest.mark.parametrize(("kwargs", "match"), [({"sigma_px": 0.0}, "sigma"), ({"sigma_px": np.nan}, "sigma"),
                                               ({"floor": 0.0}, "floor"), ({"floor": np.inf}, "floor")])
def test_bad_settings_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        local_contrast(np.zeros((8, 8, 3), np.float32), **kwargs)


def test_a_bad_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="image"):
        local_contrast(np.zeros((2, 3, 4, 5), np.float32))


def test_the_taps_are_opencvs_gaussian() -> None:
    for sigma in (0.3, 1.5, 3.0):
        g = gaussian_taps(sigma)
        assert len(g) % 2 == 1 and abs(float(g.sum()) - 1.0) < 1e-6
        img = np.random.default_rng(1).uniform(0.0, 1.0, (30, 40)).astype(np.float32)
        np.testing.assert_allclose(cv2.sepFilter2D(img, -1, g, g, borderType=cv2.BORDER_REFLECT_101),
                                   cv2.GaussianBlur(img, (0, 0), sigma), atol=1e-6)


@pytest.mark.skipif(not native.available(), reason="the compiled kernels were not built")
@pytest.mark.parametrize("shape, sigma", [((64, 80, 3), 3.0), ((37, 45, 3), 1.5), ((7, 5, 3), 3.0), ((1, 9, 3), 1.5),
                                          ((1, 1, 3), 3.0), ((40, 30), 2.0), ((33, 17, 3), 0.7), ((20, 20, 3), 0.3)])
def test_the_compiled_kernel_gives_opencvs_numbers_on_any_number_of_threads(shape: tuple, sigma: float) -> None:
    rng = np.random.default_rng(len(shape) * 100 + shape[0])
    img = rng.uniform(-1.0, 3.0, shape).astype(np.float32)
    img[: shape[0] // 3] = 0.25  # a flat band: there the floor alone divides
    out = local_contrast(img, sigma)
    with native.using(False):
        reference = local_contrast(img, sigma)
    assert out.shape == reference.shape and out.dtype == np.float32
    # float32 sums in another order, divided by the floor (x50) where the image is flat
    np.testing.assert_allclose(out, reference, atol=5e-5)
    for threads in (2, 3, None, 64):  # bands of rows: each output pixel's sums are the same
        assert np.array_equal(local_contrast(img, sigma, threads=threads), out)


@pytest.mark.skipif(not native.available(), reason="the compiled kernels were not built")
@pytest.mark.parametrize("shape", [(64, 80, 3), (37, 45, 3), (9, 7, 1), (50, 107, 3)])
def test_the_kernels_register_widths_give_the_same_numbers(shape: tuple, monkeypatch) -> None:
    # where the CPU has AVX-512 the filter's 512-bit body runs, with MVDEPTH_NATIVE_AVX512=0 the
    # 256-bit one (on an AVX2-only CPU both are that one): the same sums lane by lane, so equal bits;
    # rows of 240, 135, 7 and 321 floats leave every kind of tail
    img = np.random.default_rng(shape[1]).uniform(-1.0, 3.0, shape).astype(np.float32)
    wide = local_contrast(img, 2.5)
    monkeypatch.setenv("MVDEPTH_NATIVE_AVX512", "0")
    assert np.array_equal(local_contrast(img, 2.5), wide)
