"""Pure camera geometry: poses, quaternions, intrinsics, projection, depth planes, homographies.

Conventions: poses are 4x4 camera-to-world (`world_T_cam`, metres); `a_T_b` maps points of
frame b into frame a. Pixels are (u, v) with integer coordinates at pixel centres (0..W-1).
Quaternions follow TUM order (qx, qy, qz, qw). Nothing here knows of files or networks.
"""
from __future__ import annotations

import numpy as np

ROTATION_TOL = 1e-3


def quat_to_rot(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit-normalised quaternion (qx, qy, qz, qw) -> 3x3 rotation. Raises ValueError on a zero/non-finite q."""
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion is zero or not finite")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (qx, qy, qz, qw) with qw >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def is_rotation(R: np.ndarray, tol: float = ROTATION_TOL) -> bool:
    """True when R is a proper rotation: R^T R = I and det R = +1 within tol."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


def is_intrinsics(K: np.ndarray) -> bool:
    """True when K is a finite 3x3 matrix with positive focal lengths (px)."""
    K = np.asarray(K)
    return bool(K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0)


def is_rigid(T: np.ndarray) -> bool:
    """True when T is a finite 4x4 rigid transform: a rotation block and a last row 0 0 0 1."""
    T = np.asarray(T)
    return bool(T.shape == (4, 4) and np.all(np.isfinite(T)) and is_rotation(T[:3, :3])
                and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]))


def pose_from_tq(t_xyz: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Translation (m) + quaternion -> 4x4 pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q_xyzw)
    T[:3, 3] = np.asarray(t_xyz, dtype=np.float64).reshape(3)
    return T


POSE_CONVENTIONS = ("opencv", "opengl")  # camera axes: x right, y down, z forward | x right, y up, z backward
POSE_DIRECTIONS = ("c2w", "w2c")  # camera-to-world (world_T_cam) | world-to-camera (cam_T_world)
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def to_opencv_c2w(T: np.ndarray, convention: str = "opencv", direction: str = "c2w") -> np.ndarray:
    """A pose given in `convention` axes and `direction` -> 4x4 camera-to-world in OpenCV axes (what
    the tool uses): a world-to-camera pose is inverted, OpenGL camera axes (y up, z backward) are
    turned into OpenCV's (y down, z forward)."""
    if convention not in POSE_CONVENTIONS or direction not in POSE_DIRECTIONS:
        raise ValueError(f"pose convention must be one of {POSE_CONVENTIONS} and direction one of {POSE_DIRECTIONS}")
    T = np.asarray(T, np.float64)
    c2w = invert_pose(T) if direction == "w2c" else T.copy()
    return c2w @ _OPENGL_TO_OPENCV if convention == "opengl" else c2w


def invert_pose(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: a_T_b -> b_T_a."""
    R, t = a_T_b[:3, :3], a_T_b[:3, 3]
    b_T_a = np.eye(4)
    b_T_a[:3, :3] = R.T
    b_T_a[:3, 3] = -R.T @ t
    return b_T_a


def relative_pose(world_T_ref: np.ndarray, world_T_meas: np.ndarray) -> np.ndarray:
    """meas_T_ref = world_T_meas^-1 world_T_ref: maps reference-camera points into the measurement camera."""
    return invert_pose(np.asarray(world_T_meas, dtype=np.float64)) @ np.asarray(world_T_ref, dtype=np.float64)


def view_angle_deg(world_T_a: np.ndarray, world_T_b: np.ndarray) -> float:
    """Angle (degrees) between the optical axes of two cameras (paper Eq. 4)."""
    R_ab = world_T_a[:3, :3].T @ world_T_b[:3, :3]
    c = float(np.clip(R_ab[2, 2], -1.0, 1.0))  # (R_ab e_z) . e_z
    return float(np.degrees(np.arccos(c)))


def baseline_m(world_T_a: np.ndarray, world_T_b: np.ndarray) -> float:
    """Distance (m) between two camera centres (paper Eq. 5)."""
    return float(np.linalg.norm(world_T_a[:3, 3] - world_T_b[:3, 3]))


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole intrinsics."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) per axis: fx, cx scale by sx; fy, cy by sy.

    This is the convention of the authors' code and of the accuracy protocol (no half-pixel shift).
    """
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, :] *= sx
    K2[1, :] *= sy
    return K2


def flip_intrinsics_horizontal(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of the horizontally mirrored image: cx -> W - 1 - cx."""
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 2] = width - 1 - K2[0, 2]
    return K2


def pixel_grid(height: int, width: int) -> np.ndarray:
    """Homogeneous pixel coordinates, shape (H, W, 3): [u, v, 1] with u the column."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v, np.ones_like(u)], axis=-1)


def backproject(depth_hw: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth map (m, along the optical axis) -> camera-frame points, shape (H, W, 3)."""
    h, w = depth_hw.shape
    rays_hw3 = pixel_grid(h, w) @ np.linalg.inv(K).T
    return rays_hw3 * depth_hw[..., None]


def project(points_n3: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2) and their depths z (...)."""
    p = points_n3 @ np.asarray(K, dtype=np.float64).T
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[..., :2] / z[..., None]
    return uv, z


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3)."""
    return points_b @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def inverse_depth_planes(n_planes: int = 64, min_depth: float = 0.5, max_depth: float = 50.0) -> np.ndarray:
    """Inverse depths (1/m) of the sweep planes, paper Eq. 3: plane 0 is the far plane, plane N-1 the near one."""
    i = np.arange(n_planes, dtype=np.float64)
    return 1.0 / max_depth + i * (1.0 / min_depth - 1.0 / max_depth) / (n_planes - 1)


def plane_homographies(
    K_ref: np.ndarray, K_meas: np.ndarray, meas_T_ref: np.ndarray, inv_depths: np.ndarray
) -> np.ndarray:
    """Homographies (N, 3, 3) taking reference pixels to measurement pixels for fronto-parallel planes.

    For the plane z = d in the reference camera: H = K_m (R + t n^T / d) K_r^-1 with n = (0, 0, 1)
    (supplementary Eq. 4, here allowing each camera its own K).
    """
    R, t = meas_T_ref[:3, :3], meas_T_ref[:3, 3]
    K_ref_inv = np.linalg.inv(K_ref)
    n = np.array([0.0, 0.0, 1.0])
    inv_d = np.asarray(inv_depths, dtype=np.float64).reshape(-1, 1, 1)
    M = R[None] + inv_d * np.outer(t, n)[None]
    return np.asarray(K_meas, dtype=np.float64)[None] @ M @ K_ref_inv[None]


def plane_step_px(homs_list_d33: list[np.ndarray], width: int, height: int, grid_px: int = 32) -> np.ndarray:
    """Image motion between neighbouring sweep planes -> (D - 1,) float64 pixels: for planes i and
    i + 1, the largest distance between where they take a reference pixel (over a `grid_px` grid of
    the width x height image and its last row and column, over the measurement frames given). Above
    ~1-2 px the sweep skips texture between planes (aliasing). homs_list_d33: one (D, 3, 3) stack per
    measurement frame, reference pixel -> measurement pixel (`plane_homographies`)."""
    ys, xs = np.meshgrid(np.unique(np.r_[np.arange(0, height, grid_px), height - 1]),
                         np.unique(np.r_[np.arange(0, width, grid_px), width - 1]), indexing="ij")
    pix_3n = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).astype(np.float64)
    step = np.zeros(len(homs_list_d33[0]) - 1)
    for homs in homs_list_d33:
        q = np.einsum("dij,jn->din", np.asarray(homs, np.float64), pix_3n)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = q[:, :2] / q[:, 2:3]
            ahead = (q[:-1, 2] > 0) & (q[1:, 2] > 0)  # both in front of the measurement camera
            dist = np.where(ahead, np.linalg.norm(np.diff(uv, axis=0), axis=1), 0.0)
        step = np.maximum(step, np.nan_to_num(dist, nan=0.0, posinf=0.0).max(axis=1))
    return step
