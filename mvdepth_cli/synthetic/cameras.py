"""Camera intrinsics and handheld-like camera paths for generated scenes (numpy, seeded).

Poses are 4x4 camera-to-world with camera x right, y down, z forward (geometry.py convention);
the world is z up.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from mvdepth_cli.geometry import make_K
from mvdepth_cli.synthetic.scenes import Scene, rot_axis_angle

HFOV_DEG = (45.0, 90.0)
BASELINE_M = (0.02, 0.5)
# `SceneGenerator(baseline_scale=...)` of the wide-baseline kinds and training share: neighbouring
# planes several pixels apart in the images, as stereo rigs and long lenses give
WIDE_BASELINE_SCALE = 3.0
MAX_ROT_DEG = 20.0
MIN_VALID_SHARE = 0.3  # the least share of a reference view's probe with valid depth
MIN_DEPTH_M, MAX_DEPTH_M = 0.5, 50.0

# probe(world_T_cam) -> depths (m) of a coarse ray grid, 0 where no valid hit
Probe = Callable[[np.ndarray], np.ndarray]


def random_intrinsics(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """K with horizontal FOV in HFOV_DEG, fy within 2 % of fx, principal point within 3 % of the centre."""
    hfov = np.radians(rng.uniform(*HFOV_DEG))
    fx = (width / 2.0) / np.tan(hfov / 2.0)
    fy = fx * rng.uniform(0.98, 1.02)
    cx = (width - 1) / 2.0 + rng.uniform(-0.03, 0.03) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.03, 0.03) * height
    return make_K(fx, fy, cx, cy)


def look_at(eye_3: np.ndarray, target_3: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world pose at `eye` looking at `target` with z up in the world and a roll about the axis."""
    f = target_3 - eye_3
    f = f / np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    if abs(f @ up) > 0.995:
        up = np.array([1.0, 0.0, 0.0])
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f], axis=1)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye_3
    return T


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (degrees) of the relative rotation R_a^T R_b."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _eye_ok(scene: Scene, eye_3: np.ndarray, margin: float) -> bool:
    if scene.room_lo_3 is not None and (np.any(eye_3 < scene.room_lo_3 + margin) or np.any(eye_3 > scene.room_hi_3 - margin)):
        return False
    if scene.room_lo_3 is None and eye_3[2] < 0.2:
        return False
    return not scene.inside_object(eye_3, margin)


def _draw_view(rng: np.random.Generator, scene: Scene, probe: Probe,
               spread_m: float) -> tuple[float, np.ndarray, float] | None:
    """One random reference pose -> (badness, world_T_ref, median depth m), or None where its eye is
    inside an object, its target too near or under MIN_VALID_SHARE of its probe has valid depth. Open scenes'
    eyes are N(0, spread_m) from the origin."""
    if scene.room_lo_3 is not None:
        lo, hi = scene.room_lo_3 + 0.35, scene.room_hi_3 - 0.35
        eye = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), rng.uniform(0.5, min(2.0, hi[2]))])
    else:
        eye = np.array([rng.normal(0, spread_m), rng.normal(0, spread_m), rng.uniform(0.8, 2.2)])
    if not _eye_ok(scene, eye, 0.25):
        return None
    target = scene.targets[int(rng.integers(len(scene.targets)))] + rng.normal(0, 0.3, 3)
    if np.linalg.norm(target - eye) < 0.7:
        return None
    pose = look_at(eye, target, rng.normal(0, np.radians(5)))
    depth = probe(pose)
    valid = depth > 0
    if valid.mean() < MIN_VALID_SHARE:
        return None
    near = (depth[valid] < 0.7).mean()
    med = float(np.median(depth[valid]))
    # Prefer typical handheld views: few very near pixels, median depth 1-4 m (rooms).
    bad = near * 5 + max(0.0, 1.0 - med) + (max(0.0, med - 4.0) * 0.3 if scene.room_lo_3 is not None else 0.0)
    return bad, pose, med


def reference_pose(rng: np.random.Generator, scene: Scene, probe: Probe, tries: int = 24,
                   max_tries: int = 400) -> tuple[np.ndarray, float]:
    """A reference pose looking at structure, mostly 1-4 m away; returns (world_T_ref, median depth m).

    The best of `tries` draws; where none is acceptable, the room's centre looking along +x (the
    open scene's origin), unless under MIN_VALID_SHARE of that view has valid depth (0.6 % of seeds: a wall or
    a building closer than MIN_DEPTH_M): then further draws, up to `max_tries` in all, open scenes'
    eyes farther from the origin each round (a building can cover every eye near it), the first
    acceptable one kept. Every seed whose fallback sees enough keeps the sample it always had."""
    best: tuple[float, np.ndarray, float] | None = None
    for _ in range(tries):
        view = _draw_view(rng, scene, probe, 1.5)
        if view is not None and (best is None or view[0] < best[0]):
            best = view
        if best is not None and best[0] < 0.05:
            break
    if best is not None:
        return best[1], best[2]
    eye = (scene.room_lo_3 + scene.room_hi_3) / 2 if scene.room_lo_3 is not None else np.array([0.0, 0.0, 1.5])
    pose = look_at(eye, eye + np.array([1.0, 0.0, 0.0]))
    depth = probe(pose)
    if (depth > 0).mean() < MIN_VALID_SHARE:
        for i in range(tries, max_tries):
            if (view := _draw_view(rng, scene, probe, 1.5 * (1 + i // tries))) is not None:
                return view[1], view[2]
    med = float(np.median(depth[depth > 0])) if np.any(depth > 0) else 3.0
    return pose, med


def measurement_poses(
    rng: np.random.Generator, scene: Scene, world_T_ref: np.ndarray, median_depth_m: float, n: int,
    baseline_scale: float = 1.0,
) -> list[np.ndarray]:
    """n poses near the reference: baselines mostly 5-30 cm (2-50 cm), rotations <= 20 degrees;
    `baseline_scale` multiplies every baseline (wide-baseline rigs: large image motion per plane)."""
    R_ref, eye_ref = world_T_ref[:3, :3], world_T_ref[:3, 3]
    target0 = eye_ref + R_ref[:, 2] * min(median_depth_m, 8.0)
    poses: list[np.ndarray] = []
    while len(poses) < n:
        for _ in range(50):
            baseline = float(np.clip(np.exp(rng.normal(np.log(0.13), 0.55)), *BASELINE_M)) * baseline_scale
            step_cam = rng.normal(size=3) * np.array([1.0, 0.5, 0.6])
            eye = eye_ref + R_ref @ (step_cam / np.linalg.norm(step_cam)) * baseline
            if not _eye_ok(scene, eye, 0.05):
                continue
            target = target0 + rng.normal(0, 0.08 * median_depth_m, 3)
            pose = _align_roll(look_at(eye, target), R_ref)  # keep the reference roll, then jitter
            jitter = rot_axis_angle(rng.normal(size=3), np.radians(abs(rng.normal(0, 3.0))))
            pose[:3, :3] = pose[:3, :3] @ jitter
            if rotation_angle_deg(R_ref, pose[:3, :3]) <= MAX_ROT_DEG:
                poses.append(pose)
                break
        else:  # pure translation always satisfies the limits
            pose = world_T_ref.copy()
            pose[:3, 3] = eye_ref + R_ref[:, 0] * 0.1 * baseline_scale
            poses.append(pose)
    return poses


def _align_roll(pose: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Rotate `pose` about its optical axis so that its x axis is as close as possible to the reference's."""
    R = pose[:3, :3]
    x_ref_in_cam = R.T @ R_ref[:, 0]
    a = np.arctan2(x_ref_in_cam[1], x_ref_in_cam[0])
    c, s = np.cos(a), np.sin(a)
    out = pose.copy()
    out[:3, :3] = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return out
