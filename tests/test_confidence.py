"""Confidence: high where the cost volume clearly supports the estimate, 0 where it says nothing or
disagrees; on generated scenes it ranks the errors (the most confident half has much smaller ones)."""
from __future__ import annotations

import numpy as np
import pytest

from mvdepth_cli.confidence import (confidence_codes, confidence_from_codes, confidence_map, confident,
                                    masked_inverse_depth, read_confidence_png, write_confidence_png)
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.geometry import inverse_depth_planes
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.synthetic import SceneGenerator

PLANES = inverse_depth_planes(64)


def _volume(h: int = 24, w: int = 32, best: int = 20) -> np.ndarray:
    """Costs rising away from plane `best` on the left half, flat (no texture) on the right."""
    d = np.arange(64, dtype=np.float32)[:, None, None]
    cost = np.broadcast_to(np.abs(d - best) * 0.5 + 1.0, (64, h, w)).copy()
    cost[:, :, w // 2:] = 5.0
    return cost


def test_confidence_is_high_where_the_estimate_is_the_clear_minimum_and_zero_elsewhere() -> None:
    cost = _volume()
    at_best = np.full((24, 32), PLANES[20], np.float32)
    conf = confidence_map(cost, PLANES, at_best)
    assert conf.dtype == np.float32 and conf.shape == (24, 32)
    assert conf[:, 4:12].min() > 0.8  # sharp minimum, smooth estimate
    assert conf[:, 20:].max() == 0.0  # flat costs say nothing
    wrong = np.full((24, 32), PLANES[40], np.float32)
    assert confidence_map(cost, PLANES, wrong)[:, 4:12].max() < 0.05  # the images prefer another depth
    noisy = at_best * np.where(np.indices((24, 32)).sum(0) % 2, 1.3, 0.7).astype(np.float32)
    assert confidence_map(cost, PLANES, noisy)[:, 4:12].max() < 0.1  # a jagged estimate
    invalid = at_best.copy()
    invalid[0, 0], invalid[1, 1] = np.nan, 0.0
    conf = confidence_map(cost, PLANES, invalid)
    assert conf[0, 0] == 0.0 and conf[1, 1] == 0.0
    # any estimate resolution of the volume's aspect ratio; a planes-last view as the network's
    planes_last = np.ascontiguousarray(np.moveaxis(cost, 0, -1))
    big = confidence_map(np.moveaxis(planes_last, -1, 0), PLANES, np.full((48, 64), PLANES[20], np.float32))
    assert big.shape == (48, 64) and big[:, 8:24].min() > 0.8


def test_codes_and_masking_follow_the_written_png(tmp_path) -> None:
    conf = np.array([[0.0, 0.2, 0.5], [0.7, 1.0, np.nan]], np.float32)
    codes = write_confidence_png(tmp_path / "s.confidence.png", conf)
    assert np.array_equal(read_confidence_png(tmp_path / "s.confidence.png"), codes)
    assert np.array_equal(codes, [[0, 51, 128], [178, 255, 0]]) and np.array_equal(confidence_codes(conf), codes)
    np.testing.assert_allclose(confidence_from_codes(codes), np.nan_to_num(conf), atol=0.5 / 255)
    assert np.array_equal(confident(codes, 0.5), [[False, False, True], [True, True, False]])
    inv = np.full((2, 3), 0.5, np.float32)
    masked = masked_inverse_depth(inv, codes, 0.5)
    assert np.array_equal(masked > 0, confident(codes, 0.5)) and masked_inverse_depth(inv, codes, 0.0) is inv
    (tmp_path / "rgb.png").write_bytes((tmp_path / "s.confidence.png").read_bytes()[:20])
    with pytest.raises(MvdepthError, match="rgb.png"):
        read_confidence_png(tmp_path / "rgb.png")


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a, kind="stable")), np.argsort(np.argsort(b, kind="stable"))
    return float(np.corrcoef(ra, rb)[0, 1])


@pytest.mark.parametrize("method, seeds", [("sgm", (50_900_001, 50_900_002)), ("hybrid", (50_900_001,))])
def test_confidence_ranks_the_errors_on_generated_scenes(method: str, seeds: tuple[int, ...]) -> None:
    # seeds of the confidence benchmark's range (50,000,000 on), past the benchmark's own scenes
    generator = SceneGenerator(height=128, width=160, n_meas=(2, 2), clean=True)
    predictor = Predictor(method=method)
    for seed in seeds:
        s = generator.sample(seed)
        inv, conf, timings = predictor.predict_with_confidence(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref,
                                                               s.world_T_meas)
        assert np.array_equal(inv, predictor.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas))
        assert conf.shape == inv.shape and 0.0 <= conf.min() and conf.max() <= 1.0 and timings["confidence_ms"] > 0
        valid = (s.depth_m > 0.1) & (s.depth_m < 50)
        rel = np.abs(1.0 / np.maximum(inv[valid], 1e-6) - s.depth_m[valid]) / s.depth_m[valid]
        c = conf[valid]
        top_half = np.argsort(-c, kind="stable")[: rel.size // 2]
        assert rel[top_half].mean() < 0.75 * rel.mean(), (method, seed)  # measured 0.18-0.48
        assert _spearman(c, rel) < -0.3, (method, seed)  # measured -0.44 to -0.60
