import numpy as np
import pytest
import torch

from mvdepth_cli import cost_volume, native
from mvdepth_cli.cost_volume import authors_sampling, cost_volume_fast, cost_volume_torch, normalize_image
from mvdepth_cli.geometry import inverse_depth_planes, plane_homographies, pose_from_tq, relative_pose

from conftest import plane_scene


def _volume(scene, inv_depths):
    ref, meas, K, world_T_ref, poses = scene
    ref_n = normalize_image(ref)
    meas_n = [normalize_image(m) for m in meas]
    homs = [plane_homographies(K, K, relative_pose(world_T_ref, T), inv_depths) for T in poses]
    return ref_n, meas_n, homs


def test_fronto_parallel_plane_wins_its_plane():
    inv_depths = inverse_depth_planes(64, 0.5, 50.0)
    true_plane = 20  # 1.54 m: ~10 px of parallax, 0.5 px between neighbouring planes
    scene = plane_scene(1.0 / inv_depths[true_plane], baseline_m=0.15)
    ref_n, meas_n, homs = _volume(scene, inv_depths)
    cost = cost_volume_fast(ref_n, meas_n, homs)
    assert cost.shape == (64, 96, 128) and cost.dtype == np.float32
    win = cost.argmin(0)[8:-8, 16:-16]  # pixels that every measurement view covers
    assert (win == true_plane).mean() >= 0.95


def test_fast_and_torch_paths_agree():
    inv_depths = inverse_depth_planes(64, 0.5, 50.0)
    ref_n, meas_n, homs = _volume(plane_scene(2.0, n_meas=2, seed=3), inv_depths)
    fast = cost_volume_fast(ref_n, meas_n, homs)
    to_t = lambda a: torch.from_numpy(a).double().permute(2, 0, 1)  # noqa: E731
    slow = cost_volume_torch(to_t(ref_n)[None], torch.stack([to_t(m) for m in meas_n])[None],
                             torch.from_numpy(np.stack(homs))[None])[0].numpy()
    assert np.abs(fast - slow).max() < 1e-4
    # float32 sampling positions: same result to float32 rounding of the positions
    slow32 = cost_volume_torch(to_t(ref_n).float()[None], torch.stack([to_t(m).float() for m in meas_n])[None],
                               torch.from_numpy(np.stack(homs))[None])[0].numpy()
    assert np.abs(fast - slow32).mean() < 1e-5


def test_torch_path_is_differentiable():
    inv_depths = inverse_depth_planes(8, 0.5, 50.0)
    ref_n, meas_n, homs = _volume(plane_scene(2.0, n_meas=1, height=32, width=32), inv_depths)
    meas = torch.from_numpy(meas_n[0]).permute(2, 0, 1)[None, None].requires_grad_(True)
    cost = cost_volume_torch(torch.from_numpy(ref_n).permute(2, 0, 1)[None], meas, torch.from_numpy(np.stack(homs))[None])
    cost.sum().backward()
    assert meas.grad is not None and torch.isfinite(meas.grad).all() and meas.grad.abs().sum() > 0


def test_identical_measurement_frames_do_not_change_the_volume():
    inv_depths = inverse_depth_planes(64, 0.5, 50.0)
    ref_n, meas_n, homs = _volume(plane_scene(1.5, n_meas=1), inv_depths)
    one = cost_volume_fast(ref_n, meas_n, homs)
    three = cost_volume_fast(ref_n, meas_n * 3, homs * 3)
    np.testing.assert_allclose(one, three, atol=1e-5)


def test_out_of_view_samples_compare_against_zero():
    ref_n = np.full((8, 8, 3), 1.0, np.float32)
    meas_n = [np.full((8, 8, 3), 3.0, np.float32)]
    far_away = np.array([[1, 0, 1000.0], [0, 1, 0], [0, 0, 1]])  # every sample lands outside the image
    cost = cost_volume_fast(ref_n, meas_n, [np.stack([far_away, far_away])])  # two planes
    assert cost.shape == (2, 8, 8)
    np.testing.assert_allclose(cost, 3.0)  # |0 - 1| summed over three channels


def test_authors_sampling_convention():
    # their grid samples u' (W-1)/W: the identity homography maps pixel W to W-1
    H = authors_sampling(np.eye(3)[None], 320, 256)[0]
    p = H @ [320.0, 256.0, 1.0]
    np.testing.assert_allclose(p[:2] / p[2], [319.0, 255.0])


def test_normalize_image_orders_and_scales():
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0] = 116  # R
    n = normalize_image(rgb)
    assert n[0, 0, 0] == np.float32(1.0) and n[0, 0, 2] == np.float32(-81 / 35)
    assert normalize_image(rgb, bgr=True)[0, 0, 2] == np.float32(1.0)


def _opencv_and_native(fn):
    """fn() with the compiled kernel off, then on (skipped where it was not built)."""
    if not native.available():
        pytest.skip("the compiled kernels were not built")
    with native.using(False):
        slow = fn()
    with native.using(True):
        return slow, fn()


@pytest.mark.parametrize("threads", [1, 2])
def test_compiled_kernel_matches_opencv_warps(threads):
    # a rotation and a baseline that take parts of every plane out of view, and the horizon (z = 0)
    # crossing the image in one frame; odd sizes so no row split or 4-pixel block is even
    rng = np.random.default_rng(5)
    h, w = 37, 53
    ref_n = rng.normal(size=(h, w, 3)).astype(np.float32)
    meas_n = [rng.normal(size=(h, w, 3)).astype(np.float32) for _ in range(2)]
    K = np.array([[40.0, 0, 26], [0, 40.0, 18], [0, 0, 1]])
    inv_depths = inverse_depth_planes(16, 0.5, 50.0)
    poses = [pose_from_tq([0.3, -0.1, 0.05], [0.02, 0.05, -0.03, 1.0]), pose_from_tq([-0.2, 0.2, 0.1], [0, 0, 0, 1.0])]
    homs = [plane_homographies(K, K, T, inv_depths) for T in poses]
    horizon = homs[1].copy()
    horizon[:, 2] = [0.02, 0.0, -0.5]  # z = 0.02 x - 0.5: 0 at x = 25
    homs[1] = horizon
    slow, fast = _opencv_and_native(lambda: cost_volume_fast(ref_n, meas_n, homs, threads=threads))
    assert np.isfinite(fast).all()
    # the same sampling in float64 positions: equal to float32 rounding
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-5)


def test_planes_last_layout_holds_the_same_volume():
    inv_depths = inverse_depth_planes(8, 0.5, 50.0)
    ref_n, meas_n, homs = _volume(plane_scene(1.5, n_meas=2, height=24, width=40), inv_depths)
    planes = cost_volume_fast(ref_n, meas_n, homs)
    for use in (False, True):
        if use and not native.available():
            continue
        with native.using(use):
            last = cost_volume_fast(ref_n, meas_n, homs, planes_last=True)
            out = np.empty((24, 40, 8), np.float32).transpose(2, 0, 1)
            filled = cost_volume_fast(ref_n, meas_n, homs, out_dhw=out, planes_last=True)
        assert last.shape == (8, 24, 40) and last.transpose(1, 2, 0).flags.c_contiguous
        assert filled is out or np.shares_memory(filled, out)
        np.testing.assert_allclose(last, planes, atol=1e-5)
        np.testing.assert_allclose(filled, planes, atol=1e-5)
    with pytest.raises(ValueError, match="out_dhw"):  # a C-contiguous (D, H, W) array is not planes-last memory
        cost_volume_fast(ref_n, meas_n, homs, out_dhw=np.empty((8, 24, 40), np.float32), planes_last=True)


def test_faster_path_picks_the_quicker_callable() -> None:
    import time

    from mvdepth_cli.cost_volume import faster_path

    calls = []
    runs = {"native": lambda: (calls.append("n"), time.sleep(0.004)), "opencv": lambda: calls.append("o")}
    assert faster_path(runs) == "opencv"
    runs = {"native": lambda: None, "opencv": lambda: time.sleep(0.004)}
    assert faster_path(runs) == "native"
    assert calls.count("n") == calls.count("o") == 3
    # within the margin the first (the kernel) keeps its place
    assert faster_path({"native": lambda: time.sleep(0.0105), "opencv": lambda: time.sleep(0.01)}, margin=0.3) == "native"


@pytest.mark.parametrize("choice", ["native", "opencv"])
def test_cost_volume_takes_the_measured_path_and_both_give_the_same_volume(monkeypatch, choice: str) -> None:
    from mvdepth_cli import cost_volume as cv
    from mvdepth_cli import native

    if native.kernels() is None:
        pytest.skip("needs the compiled kernels")
    rng = np.random.default_rng(0)
    ref, meas = (rng.normal(size=(24, 40, 3)).astype(np.float32) for _ in range(2))
    homs = np.stack([np.array([[1, 0, 0.3 * d], [0, 1, 0.1], [0, 0, 1]], np.float64) for d in range(8)])
    used = []
    monkeypatch.setattr(cv, "COST_PATHS", {})
    monkeypatch.setattr(cv, "faster_path", lambda runs, **k: (used.append(sorted(runs)), choice)[1])
    spy = {"native": cv._cost_native, "opencv": cv._cost_opencv}
    ran = []
    monkeypatch.setattr(cv, "_cost_native", lambda *a, **k: (ran.append("native"), spy["native"](*a, **k))[1])
    monkeypatch.setattr(cv, "_cost_opencv", lambda *a, **k: (ran.append("opencv"), spy["opencv"](*a, **k))[1])
    first = cv.cost_volume_fast(ref, [meas], [homs], threads=1)
    second = cv.cost_volume_fast(ref, [meas], [homs], threads=1)
    assert used == [["native", "opencv"]]  # measured once for this shape, then cached
    assert ran == [choice, choice]
    cv.cost_volume_fast(ref, [meas], [homs], threads=1, planes_last=True)  # the network's layout: the kernel
    assert ran[-1] == "native" and len(used) == 1
    np.testing.assert_array_equal(first, second)
    monkeypatch.setenv("MVDEPTH_COST_PATH", "opencv" if choice == "native" else "native")
    other = cv.cost_volume_fast(ref, [meas], [homs], threads=1)
    assert ran[-1] != choice
    np.testing.assert_allclose(other, first, atol=1e-5)


def test_opencv_warps_give_the_same_volume_whatever_runs_beside_them() -> None:
    # OpenCV's warps differ by a float32 step at a few pixels with 1 or 2 of its own threads, and its
    # busy pool runs a second thread's call in one stripe: the sweep keeps OpenCV's threading off,
    # so a volume does not depend on OpenCV's setting or on a volume made at the same time
    import threading

    import cv2

    rng = np.random.default_rng(0)
    h, w = 128, 160  # a size where 1 and 2 OpenCV threads warp differently (31 samples of 64 planes)
    ref_n, meas_n = (rng.normal(size=(h, w, 3)).astype(np.float32) for _ in range(2))
    K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])
    T = pose_from_tq([0.2, -0.05, 0.03], [0.02, 0.04, -0.01, 1.0])
    homs = [plane_homographies(K, K, T, inverse_depth_planes(64, 0.5, 50.0))]
    before = cv2.getNumThreads()
    try:
        with native.using(False):
            cv2.setNumThreads(1)
            reference = cost_volume_fast(ref_n, [meas_n], homs, threads=1)
            cv2.setNumThreads(2)
            volumes = {}
            runs = [threading.Thread(target=lambda k=k: volumes.setdefault(k, cost_volume_fast(
                ref_n, [meas_n], homs, threads=1 + k))) for k in range(2)]
            for run in runs:
                run.start()
            for run in runs:
                run.join()
            alone = cost_volume_fast(ref_n, [meas_n], homs, threads=1)
        assert cv2.getNumThreads() == 2  # restored after the sweeps
    finally:
        cv2.setNumThreads(before)
    for volume in (alone, *volumes.values()):
        np.testing.assert_array_equal(volume, reference)


@pytest.mark.skipif(not native.available(), reason="the compiled kernels were not built")
@pytest.mark.parametrize("shape", [(1, 1, 3), (3, 7, 3), (40, 56, 3)])
def test_padded_images_are_the_same_copies_from_the_kernel(shape: tuple[int, int, int]) -> None:
    rng = np.random.default_rng(shape[1])
    ref, *meas = [rng.uniform(-2.0, 2.0, shape).astype(np.float32) for _ in range(3)]
    ref4, padded = cost_volume.padded_images(ref, meas)
    with native.using(False):
        ref4_np, padded_np = cost_volume.padded_images(ref, meas)
    h, w = shape[:2]
    assert ref4.shape == (h, w, 4) and all(m.shape == (h + 3, w + 3, 4) for m in padded)
    assert np.array_equal(ref4, ref4_np) and all(np.array_equal(a, b) for a, b in zip(padded, padded_np))
    assert not padded[0][0].any() and not padded[0][:, 0].any() and not padded[0][h + 1:].any()
    np.testing.assert_array_equal(padded[1][1:h + 1, 1:w + 1, :3], meas[1])


@pytest.mark.skipif(not native.available(), reason="the compiled kernels were not built")
@pytest.mark.parametrize("planes_last", [False, True])
def test_the_avx512_sampling_gives_the_avx2_numbers(planes_last: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Bit for bit (where the CPU has no AVX-512 both runs take the AVX2 path)."""
    from mvdepth_cli.cost_window import cost_volume_window

    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=37, width=61)
    imgs = [normalize_image(im) for im in [ref, *meas]]
    planes = inverse_depth_planes(64, 0.5, 50.0)
    homs = [plane_homographies(K, K, relative_pose(world_T_ref, T), planes) for T in poses]
    lo = np.random.default_rng(5).integers(0, 58, (37, 61)).astype(np.int32)
    monkeypatch.setenv("MVDEPTH_COST_PATH", "native")

    def both() -> tuple[np.ndarray, np.ndarray]:
        return (cost_volume_fast(imgs[0], imgs[1:], homs, threads=2, planes_last=planes_last),
                cost_volume_window(imgs[0], imgs[1:], homs, lo, 6, threads=2))

    fast = both()
    monkeypatch.setenv("MVDEPTH_NATIVE_AVX512", "0")
    avx2 = both()
    assert all(np.array_equal(a, b) for a, b in zip(fast, avx2))
