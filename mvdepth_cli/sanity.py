"""Checks of input that is valid but likely wrong, each returning a one-line warning or None.

- pose units and baseline (`check_pose_units`, `check_baseline`): the two that need only the poses;
- parallax: measurement cameras so near the reference that the whole 0.5-50 m plane range moves a
  pixel only a few pixels at the network's resolution: depth cannot be told apart;
- overlap: a measurement camera that sees almost none of the reference view at any depth of the
  range, the usual sign of world-to-camera poses given as camera-to-world (or a wrong unit);
- depth range: a depth map mostly at the far (or near) end of the planes, the sign of a scene beyond
  50 m (nearer than 0.5 m), poses in millimetres, or too small a baseline.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .geometry import baseline_m, project, relative_pose, transform_points

MM_STEP_UNITS = 10.0  # median camera step (units) from which poses look like millimetres
MIN_PARALLAX_PX = 16.0  # over the whole plane range, at network resolution: 64 planes in 16 px are mush
MIN_OVERLAP = 0.1  # fraction of the reference view a measurement camera should see at some depth
SATURATED_FRACTION = 0.3  # share of valid pixels at one end of the plane range that is worth a warning
_OVERLAP_DEPTHS_M = (0.5, 1.0, 2.0, 5.0, 10.0, 50.0)
_GRID = 12  # reference pixels per side tested for overlap


def _centres(poses: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 3) camera centres of 4x4 camera-to-world poses."""
    return np.asarray([np.asarray(T)[:3, 3] for T in poses], dtype=np.float64)


def check_pose_units(poses: Sequence[np.ndarray], source: str | Path) -> str | None:
    """A warning when consecutive camera steps look like millimetres (median >= 10 units), else None."""
    if len(poses) < 2:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        median = float(np.median(np.linalg.norm(np.diff(_centres(poses), axis=0), axis=1)))
    if not median >= MM_STEP_UNITS:
        return None
    return (f"{source}: the median camera step between consecutive poses is {median:.4g} units, which "
            "looks like millimetres; metres are expected (divide the translations by 1000)")


def check_baseline(poses: Sequence[np.ndarray], source: str | Path, min_baseline_m: float = 1e-6) -> str | None:
    """A warning when all camera centres coincide (identical poses or pure rotation), else None."""
    if len(poses) < 2:
        return None
    centres = _centres(poses)
    with np.errstate(over="ignore", invalid="ignore"):
        spread = float(np.linalg.norm(centres - centres[0], axis=1).max())
    if spread >= min_baseline_m:
        return None
    return (f"{source}: all {len(poses)} cameras are at the same position (no baseline), "
            "so depth cannot be observed")


def plane_range_parallax_px(fx_net: float, baseline: float, min_depth: float, max_depth: float) -> float:
    """Pixels a point moves between the far and the near plane for a sideways baseline (m)."""
    return fx_net * baseline * (1.0 / min_depth - 1.0 / max_depth)


def check_parallax(ref_T: np.ndarray, meas_Ts: Sequence[np.ndarray], fx_net: float, min_depth: float,
                   max_depth: float, source: str | Path) -> str | None:
    """A warning when even the farthest measurement camera gives under `MIN_PARALLAX_PX` of parallax
    over the plane range (at the network's focal length `fx_net`, px); None when it is enough or when
    every camera is at the reference's position (`check_baseline` says so)."""
    longest = max(baseline_m(ref_T, T) for T in meas_Ts)
    parallax = plane_range_parallax_px(fx_net, longest, min_depth, max_depth)
    if longest < 1e-6 or parallax >= MIN_PARALLAX_PX:
        return None
    needed = longest * MIN_PARALLAX_PX / parallax
    return (f"{source}: the measurement cameras are at most {longest:.3g} m from the reference, {parallax:.1f} px "
            f"of parallax over the {min_depth:g}-{max_depth:g} m planes at the network's resolution; too little "
            f"to tell depths apart: use images taken at least {needed:.2g} m apart")


def view_overlap(K_ref: np.ndarray, ref_size: tuple[int, int], K_meas: np.ndarray, meas_size: tuple[int, int],
                 meas_T_ref: np.ndarray, depths_m: Sequence[float] = _OVERLAP_DEPTHS_M) -> float:
    """Largest fraction, over fronto-parallel depths (m), of a grid of reference pixels that land in
    front of the measurement camera and inside its (W, H) image."""
    (w, h), (mw, mh) = ref_size, meas_size
    u, v = np.meshgrid(np.linspace(0, w - 1, _GRID), np.linspace(0, h - 1, _GRID))
    rays_gg3 = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_ref).T  # z = 1
    best = 0.0
    for d in depths_m:
        uv, z = project(transform_points(meas_T_ref, rays_gg3 * d), K_meas)
        with np.errstate(invalid="ignore"):
            inside = (z > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] < mw) & (uv[..., 1] >= 0) & (uv[..., 1] < mh)
        best = max(best, float(inside.mean()))
    return best


def check_overlap(ref_T: np.ndarray, meas_Ts: Sequence[np.ndarray], Ks: Sequence[np.ndarray],
                  sizes: Sequence[tuple[int, int]], names: Sequence[str], source: str | Path) -> str | None:
    """A warning naming the measurement images that see under `MIN_OVERLAP` of the reference view at
    every depth of the range (Ks, sizes (W, H) and names: reference first)."""
    poor = []
    for T, K, size, name in zip(meas_Ts, Ks[1:], sizes[1:], names[1:]):
        seen = view_overlap(Ks[0], sizes[0], K, size, relative_pose(ref_T, T))
        if seen < MIN_OVERLAP:
            poor.append(f"{name} ({seen:.0%})")
    if not poor:
        return None
    return (f"{source}: {', '.join(poor)} of the measurement images barely see the reference view at any depth "
            "from 0.5 to 50 m; check that the poses are camera-to-world (not world-to-camera) and in metres")


def saturated_fractions(inv_depth_hw: np.ndarray, min_depth: float, max_depth: float) -> tuple[float, float]:
    """(near, far): shares of the valid inverse depths within 5 % of the near / far plane."""
    inv = np.asarray(inv_depth_hw, dtype=np.float64)
    valid = np.isfinite(inv) & (inv > 0)
    n = int(np.count_nonzero(valid))
    if n == 0:
        return 0.0, 0.0
    ok = inv[valid]
    return float(np.count_nonzero(ok >= 0.95 / min_depth)) / n, float(np.count_nonzero(ok <= 1.05 / max_depth)) / n


def check_depth_range(inv_depth_hw: np.ndarray, min_depth: float, max_depth: float, source: str | Path) -> str | None:
    """A warning when more than `SATURATED_FRACTION` of a depth map sits at one end of the planes."""
    near, far = saturated_fractions(inv_depth_hw, min_depth, max_depth)
    if far > SATURATED_FRACTION:
        return (f"{source}: {far:.0%} of the depth map is at the far end ({max_depth:g} m) of the depths the model "
                "resolves: the scene may be farther, the poses in millimetres, or the baseline too small")
    if near > SATURATED_FRACTION:
        return (f"{source}: {near:.0%} of the depth map is at the near end ({min_depth:g} m) of the depths the model "
                "resolves: the scene may be nearer, or the poses in a unit larger than metres")
    return None


def check_sequence_overlap(poses: Sequence[np.ndarray], K: np.ndarray, size: tuple[int, int],
                           pairs: Sequence[tuple[int, int]], source: str | Path, max_pairs: int = 200) -> str | None:
    """A warning when most (reference, measurement) frame pairs of a sequence barely overlap (up to
    `max_pairs`, evenly spread, are tested)."""
    if not pairs:
        return None
    tested = [pairs[k] for k in np.linspace(0, len(pairs) - 1, min(len(pairs), max_pairs)).round().astype(int)]
    poor = sum(view_overlap(K, size, K, size, relative_pose(poses[i], poses[j])) < MIN_OVERLAP for i, j in tested)
    if poor <= len(tested) / 2:
        return None
    return (f"{source}: {poor} of {len(tested)} frames tested barely see what their measurement frame sees at any "
            "depth from 0.5 to 50 m; check that the poses are camera-to-world (not world-to-camera) and in metres")


# another reading of the poses is named only where the poses as given explain the images poorly (their
# residual at least POOR_RESIDUAL) and the other reading at least twice as well: real sequences with
# correct poses and small or mostly rotational motion can match a wrong reading nearly as well
POOR_RESIDUAL = 0.2
BETTER_RATIO = 0.5


def swap_quaternion_order(world_T_cam: np.ndarray) -> np.ndarray:
    """The pose its file would have given had its quaternion been written qw qx qy qz where
    qx qy qz qw was read (the translation unchanged)."""
    from .geometry import quat_to_rot, rot_to_quat  # noqa: PLC0415

    qx, qy, qz, qw = rot_to_quat(np.asarray(world_T_cam, np.float64)[:3, :3])
    T = np.array(world_T_cam, np.float64, copy=True)
    T[:3, :3] = quat_to_rot(np.array([qy, qz, qw, qx]))
    return T


def photometric_residual(ref_rgb: np.ndarray, meas_rgb: np.ndarray, K_ref: np.ndarray, K_meas: np.ndarray,
                         world_T_ref: np.ndarray, world_T_meas: np.ndarray, size: tuple[int, int] = (160, 128)) -> float:
    """How badly the poses explain two images: the residual of their plane-sweep cost volume at
    `size` (`classical.hybrid_statistics`: near 0 where some plane matches every pixel, larger where
    none does)."""
    from .checkpoint import ModelSettings  # noqa: PLC0415
    from .classical import hybrid_statistics  # noqa: PLC0415
    from .cost_volume import cost_volume_fast  # noqa: PLC0415
    from .views import prepare_views  # noqa: PLC0415

    imgs, homs = prepare_views(ModelSettings(), [ref_rgb, meas_rgb], [K_ref, K_meas], [world_T_ref, world_T_meas],
                               size)
    return hybrid_statistics(cost_volume_fast(imgs[0], imgs[1:], homs, threads=1))[1]


def better_poses(views: Sequence[tuple], used: Sequence[tuple], alternatives: dict[str, Sequence[tuple]],
                 ratio: float = BETTER_RATIO, poor: float = POOR_RESIDUAL) -> tuple[str, float, float] | None:
    """Which reading of the poses explains the images best, where it is not the one used:
    views (ref_rgb, meas_rgb, K_ref, K_meas) of frame pairs, their poses as used (world_T_ref,
    world_T_meas) and under each alternative reading (name -> the same pairs) -> (name, its median
    `photometric_residual`, the used poses'), or None unless the used poses' is at least `poor` and
    an alternative's at most `ratio` x it."""
    if not views:
        return None

    def median_residual(pose_pairs: Sequence[tuple]) -> float:
        return float(np.median([photometric_residual(r, m, Kr, Km, Tr, Tm)
                                for (r, m, Kr, Km), (Tr, Tm) in zip(views, pose_pairs)]))

    as_used = median_residual(used)
    if not as_used >= poor:
        return None
    best = None
    for name, pose_pairs in alternatives.items():
        residual = median_residual(pose_pairs)
        if residual <= ratio * as_used and (best is None or residual < best[1]):
            best = (name, residual, as_used)
    return best


def check_pose_reading(views: Sequence[tuple], raw_pairs: Sequence[tuple], convention: str, direction: str,
                       source: str | Path, quaternions: bool = False) -> str | None:
    """A warning naming what would fix the poses when the images of the frame pairs `views`
    (ref_rgb, meas_rgb, K_ref, K_meas) match far better (`better_poses`) with the raw poses
    `raw_pairs` (world_T_ref, world_T_meas as read) taken in the other direction (w2c / c2w), the
    other camera axes (OpenGL / OpenCV), both, or, for a file of quaternions (`quaternions`), with
    those written w first, than as given (`geometry.to_opencv_c2w`)."""
    from .geometry import POSE_CONVENTIONS, POSE_DIRECTIONS, to_opencv_c2w  # noqa: PLC0415

    def read(conv: str, dirn: str, swap: bool = False) -> list[tuple]:
        fix = swap_quaternion_order if swap else (lambda T: T)
        return [(to_opencv_c2w(fix(Tr), conv, dirn), to_opencv_c2w(fix(Tm), conv, dirn)) for Tr, Tm in raw_pairs]

    other_direction = next(d for d in POSE_DIRECTIONS if d != direction)
    other_convention = next(c for c in POSE_CONVENTIONS if c != convention)
    readings = {f"--pose-direction {other_direction}": read(convention, other_direction),
                f"--pose-convention {other_convention}": read(other_convention, direction),
                f"--pose-direction {other_direction} --pose-convention {other_convention}":
                    read(other_convention, other_direction)}
    if quaternions:
        readings["qw qx qy qz"] = read(convention, direction, swap=True)
    found = better_poses(views, read(convention, direction), readings)
    if found is None:
        return None
    name, better, as_given = found
    if name == "qw qx qy qz":
        return (f"{source}: the images match far better with the quaternions read as qw qx qy qz (residual "
                f"{better:.2f} against {as_given:.2f} as read, qx qy qz qw): check the order of the pose file's "
                "columns (tx ty tz qx qy qz qw is expected)")
    return (f"{source}: the images match far better with the poses read as if {name} were given (residual "
            f"{better:.2f} against {as_given:.2f} as given: {direction}, {convention} camera axes); give {name} "
            "if that is what the file holds")


# ground truth read at the wrong scale: prediction / ground truth near one of these factors, each the
# mistake it comes from (PNG codes per metre: TUM 5000, millimetres 1000)
GT_SCALE_FACTORS = (5.0, 1000.0 / 5000.0, 1.0 / 1000.0, 1000.0)
GT_SCALE_NEAR = 1.5  # "near" a factor: within this ratio of it


def check_gt_scale(median_ratio: float, gt_scale: float, source: str | Path, png: bool = True) -> str | None:
    """A warning naming --gt-scale when the median ratio of predicted to ground-truth depth is near
    5, 1/5, 1/1000 or 1000 (`GT_SCALE_FACTORS`): the ground truth read with the wrong PNG scale
    (TUM's 5000 for millimetres, or the reverse) or in another unit. png: the ground truth is PNG
    (so `--gt-scale` applies), else EXR / npy."""
    if not (math.isfinite(median_ratio) and median_ratio > 0):
        return None
    factor = next((f for f in GT_SCALE_FACTORS if abs(math.log(median_ratio / f)) < math.log(GT_SCALE_NEAR)), None)
    if factor is None:
        return None
    said = (f"the predictions are {median_ratio:.3g} times the ground truth (median ratio), so the ground truth's "
            "scale looks wrong")
    if png:
        return (f"{source}: {said}: --gt-scale {gt_scale / factor:g} would fit it (--gt-scale is {gt_scale:g}; PNG "
                "codes per metre: 5000 TUM, 1000 7-Scenes, ScanNet, DeepVideoMVS)")
    return (f"{source}: {said}: it may be in another unit than metres (--gt-scale applies to PNG ground truth "
            f"only; an EXR or .npy one is read as metres: divide it by {1 / factor:g})")
