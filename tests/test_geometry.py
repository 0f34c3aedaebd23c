import numpy as np
import pytest

from mvdepth_cli import geometry as g


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[3])
        R = g.quat_to_rot(q)
        assert g.is_rotation(R)
        np.testing.assert_allclose(g.rot_to_quat(R), q, atol=1e-12)
        np.testing.assert_allclose(g.quat_to_rot(g.rot_to_quat(R)), R, atol=1e-12)


def test_quaternion_closed_form_and_zero():
    # 90 degrees about z: x -> y
    R = g.quat_to_rot([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    with pytest.raises(ValueError):
        g.quat_to_rot([0, 0, 0, 0])


def test_invert_and_relative_pose():
    T = g.pose_from_tq([1, 2, 3], [0.1, -0.2, 0.3, 0.9])
    np.testing.assert_allclose(g.invert_pose(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.relative_pose(T, T), np.eye(4), atol=1e-12)


def test_project_backproject_returns_grid():
    K = g.make_K(500, 480, 319.5, 239.5)
    depth = np.random.default_rng(0).uniform(0.5, 10, size=(48, 64))
    uv, z = g.project(g.backproject(depth, K), K)
    grid = g.pixel_grid(48, 64)[..., :2]
    np.testing.assert_allclose(uv, grid, atol=1e-9)
    np.testing.assert_allclose(z, depth, atol=1e-12)


def test_x_translation_shifts_f_b_over_d_pixels():
    f, b, d = 400.0, 0.25, 2.0
    K = g.make_K(f, f, 160, 120)
    world_T_ref = np.eye(4)
    world_T_meas = g.pose_from_tq([b, 0, 0], [0, 0, 0, 1])
    meas_T_ref = g.relative_pose(world_T_ref, world_T_meas)
    pts = g.backproject(np.full((240, 320), d), K)
    uv, _ = g.project(g.transform_points(meas_T_ref, pts), K)
    shift = uv - g.pixel_grid(240, 320)[..., :2]
    np.testing.assert_allclose(shift[..., 0], -f * b / d, atol=1e-9)
    np.testing.assert_allclose(shift[..., 1], 0.0, atol=1e-9)


def test_plane_homography_matches_point_transfer():
    K_ref = g.make_K(300, 310, 100, 80)
    K_meas = g.make_K(350, 340, 110, 70)  # a second camera with its own intrinsics
    world_T_ref = g.pose_from_tq([0, 0, 0], [0, 0, 0, 1])
    world_T_meas = g.pose_from_tq([0.2, -0.05, 0.1], [0.02, 0.05, -0.01, 1])
    meas_T_ref = g.relative_pose(world_T_ref, world_T_meas)
    d = 3.0
    H = g.plane_homographies(K_ref, K_meas, meas_T_ref, [1 / d])[0]
    pix = g.pixel_grid(20, 30)
    p = pix @ H.T
    uv_h = p[..., :2] / p[..., 2:]
    uv_p, _ = g.project(g.transform_points(meas_T_ref, g.backproject(np.full((20, 30), d), K_ref)), K_meas)
    np.testing.assert_allclose(uv_h, uv_p, atol=1e-9)


def test_inverse_depth_planes_eq3():
    inv = g.inverse_depth_planes(64, 0.5, 50.0)
    assert inv.shape == (64,)
    assert inv[0] == pytest.approx(1 / 50) and inv[-1] == pytest.approx(2.0)
    np.testing.assert_allclose(np.diff(inv), (2.0 - 0.02) / 63)


def test_view_angle_and_baseline():
    a = np.eye(4)
    b = g.pose_from_tq([0.3, 0.4, 0], [np.sin(np.radians(10)), 0, 0, np.cos(np.radians(10))])  # 20 deg about x
    assert g.view_angle_deg(a, b) == pytest.approx(20.0)
    assert g.baseline_m(a, b) == pytest.approx(0.5)


def test_scale_and_flip_intrinsics():
    K = g.make_K(500, 500, 320, 240)
    K2 = g.scale_intrinsics(K, 0.5, 0.25)
    np.testing.assert_allclose(K2, g.make_K(250, 125, 160, 60))
    assert g.flip_intrinsics_horizontal(K, 640)[0, 2] == 319


def test_intrinsics_and_rigid_transform_checks() -> None:
    from mvdepth_cli.geometry import is_intrinsics, is_rigid

    K = np.array([[500.0, 0, 160], [0, 500.0, 128], [0, 0, 1]])
    assert is_intrinsics(K) and not is_intrinsics(K[:2]) and not is_intrinsics(np.diag([0.0, 500.0, 1.0]))
    assert not is_intrinsics(np.where(np.eye(3) > 0, np.nan, K))
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert is_rigid(T) and not is_rigid(T[:3]) and not is_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))
    bad_row = T.copy()
    bad_row[3, 0] = 0.5
    assert not is_rigid(bad_row)


def test_plane_step_of_a_sideways_baseline_is_baseline_times_focal_times_plane_spacing() -> None:
    K = g.make_K(300.0, 300.0, 160.0, 128.0)
    inv = g.inverse_depth_planes(64, 0.5, 50.0)
    meas_T_ref = np.eye(4)
    meas_T_ref[0, 3] = -0.2  # the measurement camera 20 cm to the right: disparity = f b / d
    homs = g.plane_homographies(K, K, meas_T_ref, inv)
    step = g.plane_step_px([homs], 320, 256)
    assert step.shape == (63,)
    np.testing.assert_allclose(step, 300.0 * 0.2 * (inv[1] - inv[0]), rtol=1e-9)
    # the largest motion over the frames given; none without motion
    np.testing.assert_allclose(g.plane_step_px([homs, g.plane_homographies(K, K, np.eye(4), inv)], 320, 256), step)
    assert not g.plane_step_px([g.plane_homographies(K, K, np.eye(4), inv)], 320, 256).any()
