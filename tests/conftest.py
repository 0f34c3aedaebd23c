"""Shared test helpers: small synthetic posed scenes made in the test."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvdepth_cli import native
from mvdepth_cli.geometry import make_K, plane_homographies, pose_from_tq, relative_pose


def textured_image(height: int, width: int, seed: int = 0, blur: float = 1.2) -> np.ndarray:
    """A richly textured RGB uint8 image (blurred noise at two scales)."""
    rng = np.random.default_rng(seed)
    fine = rng.random((height, width, 3)).astype(np.float32)
    coarse = cv2.resize(rng.random((height // 8 + 1, width // 8 + 1, 3)).astype(np.float32), (width, height))
    img = cv2.GaussianBlur(0.6 * fine + 0.4 * coarse, (0, 0), blur)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def plane_scene(depth_m: float, height: int = 96, width: int = 128, baseline_m: float = 0.3, n_meas: int = 2,
                seed: int = 0, texture: np.ndarray | None = None):
    """A fronto-parallel textured plane at `depth_m` seen by a reference camera and `n_meas` cameras
    translated sideways (and slightly up). Returns (ref_rgb, meas_rgbs, K, world_T_ref, world_T_meas)."""
    K = make_K(0.8 * width, 0.8 * width, width / 2 - 0.5, height / 2 - 0.5)
    ref = textured_image(height, width, seed) if texture is None else texture
    world_T_ref = pose_from_tq([0.2, -0.1, 0.05], [0.0, 0.0, 0.0, 1.0])
    meas, poses = [], []
    for k in range(n_meas):
        sign = 1.0 if k % 2 == 0 else -1.0
        T = world_T_ref.copy()
        T[:3, 3] += [sign * baseline_m * (1 + 0.3 * k), 0.1 * baseline_m, 0.0]
        H = plane_homographies(K, K, relative_pose(world_T_ref, T), [1.0 / depth_m])[0]
        # the measurement image shows the same plane: meas(H u) = ref(u)
        meas.append(cv2.warpPerspective(ref, H, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        poses.append(T)
    return ref, meas, K, world_T_ref, poses


def write_scene(folder: Path, scene, stem: str = "ref") -> dict:
    """Write a plane_scene to PNGs, a 16-number pose file and a 9-number K file; return the paths."""
    ref, meas, K, world_T_ref, poses = scene
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{stem}.png"] + [folder / f"meas{i}.png" for i in range(len(meas))]
    for p, img in zip(paths, [ref, *meas]):
        cv2.imwrite(str(p), img[:, :, ::-1])
    pose_file = folder / "poses.txt"
    pose_file.write_text("# camera-to-world, 4x4 row-major\n" +
                         "\n".join(" ".join(f"{v:.9f}" for v in T.flatten()) for T in [world_T_ref, *poses]) + "\n")
    k_file = folder / "K.txt"
    k_file.write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in K) + "\n")
    return {"images": paths, "poses": pose_file, "K": k_file}


def assert_one_line_error(result, *needles: object, alone: bool = False) -> str:
    """A CLI result (`CliRunner().invoke`) that failed as the tool should: exit code non-zero, no
    traceback, exactly one `Error:` line holding every needle (warnings may come before it, unless
    `alone`: then the output is that line and nothing else). Returns the line."""
    assert result.exit_code != 0, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    text = result.output
    assert "Traceback" not in text
    lines = [ln for ln in text.splitlines() if ln.startswith("Error")]
    assert len(lines) == 1, text
    assert not alone or text.strip() == lines[0], text
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture
def tiny_weights(tmp_path: Path) -> Path:
    """A randomly initialised small model in the project's checkpoint format."""
    import torch

    from mvdepth_cli.checkpoint import ModelSettings, save_model
    from mvdepth_cli.model import MVDepthNet

    torch.manual_seed(0)
    settings = ModelSettings(width=0.0625, net_width_px=128, net_height_px=96)
    return save_model(tmp_path / "tiny.safetensors", MVDepthNet(64, 0.0625), settings)


@pytest.fixture(params=["native", "fallback"])
def backend(request: pytest.FixtureRequest) -> str:
    """Runs a test with the compiled kernels and with the numpy / torch code they replace."""
    if request.param == "native" and not native.available():
        pytest.skip("the compiled kernels were not built")
    with native.using(request.param == "native"):
        yield request.param
