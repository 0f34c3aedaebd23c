"""metrics: every metric against hand-computed values on small arrays."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvdepth_cli import native
from mvdepth_cli.metrics import FRAME_KEYS, SUMMARY_KEYS, depth_metrics, mean_metrics

LN2 = math.log(2.0)


pytestmark = pytest.mark.usefixtures("backend")  # every test: compiled `metric_sums` and its numpy fallback


def test_compiled_and_numpy_metrics_agree_to_float64_rounding(backend: str) -> None:
    rng = np.random.default_rng(1)
    gt = rng.uniform(0.05, 60.0, (37, 53))
    gt[rng.random(gt.shape) < 0.2] = 0.0
    gt[0, :3] = [np.nan, np.inf, 50.0]  # 50 m itself is outside (0.1, 50)
    pred = gt * rng.lognormal(0.0, 0.3, gt.shape)
    pred[rng.random(gt.shape) < 0.1] = 0.0
    pred[1, :2] = [np.inf, -1.0]
    for p, g in ((pred, gt), (pred.astype(np.float32), gt.astype(np.float32)), (pred[0], gt[0])):
        m = depth_metrics(p, g)
        with native.using(False):
            expected = depth_metrics(p, g)
        assert m["n_pixels"] == expected["n_pixels"] > 0 and m["density"] == expected["density"]
        for key in FRAME_KEYS:
            assert m[key] == pytest.approx(expected[key], rel=1e-12), key


def test_all_metrics_hand_computed() -> None:
    gt = np.array([[1.0, 2.0], [4.0, 8.0]])
    pred = np.array([[2.0, 2.0], [2.0, 4.0]])
    m = depth_metrics(pred, gt)
    assert set(m) == set(FRAME_KEYS)
    # |d-g|/g = 1, 0, 0.5, 0.5
    assert m["l1_rel"] == pytest.approx(0.5) and m["abs_rel"] == pytest.approx(0.5)
    # |1/d - 1/g| = 0.5, 0, 0.25, 0.125
    assert m["l1_inv"] == pytest.approx(0.875 / 4)
    # z = ln2, 0, -ln2, -ln2: mean z^2 = 3/4 ln2^2, mean z = -ln2/4 -> var = 11/16 ln2^2
    assert m["sc_inv"] == pytest.approx(LN2 * math.sqrt(11) / 4)
    assert m["rmse_log"] == pytest.approx(LN2 * math.sqrt(3) / 2)
    assert m["cp"] == pytest.approx(25.0)  # percent: only the exact pixel is within 10 %
    # (d-g)^2/g = 1, 0, 1, 2; (d-g)^2 = 1, 0, 4, 16
    assert m["sq_rel"] == pytest.approx(1.0)
    assert m["rmse"] == pytest.approx(math.sqrt(21 / 4))
    assert m["delta1"] == m["delta2"] == m["delta3"] == pytest.approx(0.25)  # ratios 2, 1, 2, 2
    assert m["density"] == 1.0 and m["n_pixels"] == 4


def test_sc_inv_zero_for_pure_scale_error() -> None:
    gt = np.array([[0.5, 1.0, 3.0], [7.0, 11.0, 40.0]])
    m = depth_metrics(3.0 * gt, gt)
    assert m["sc_inv"] == pytest.approx(0.0, abs=1e-7)
    assert m["rmse_log"] == pytest.approx(math.log(3.0))
    assert m["l1_rel"] == pytest.approx(2.0)
    assert m["cp"] == 0.0


def test_cp_strict_at_ten_percent_edge() -> None:
    gt = np.full(4, 10.0)
    pred = np.array([11.0, 10.99, 9.0, 9.01])  # relative errors 0.1, 0.099, 0.1, 0.099
    assert depth_metrics(pred, gt)["cp"] == pytest.approx(50.0)


def test_delta_thresholds_both_directions() -> None:
    gt = np.ones(5)
    pred = np.array([1.2, 1 / 1.5, 1.9, 2.5, 1 / 1.24])  # ratios 1.2, 1.5, 1.9, 2.5, 1.24
    m = depth_metrics(pred, gt)
    assert m["delta1"] == pytest.approx(2 / 5)
    assert m["delta2"] == pytest.approx(3 / 5)  # 1.25^2 = 1.5625
    assert m["delta3"] == pytest.approx(4 / 5)  # 1.25^3 = 1.953125


def test_delta_is_strict_at_exactly_1_25() -> None:
    # 5/4 and 4/5 are exactly 1.25 away (not counted, as max(d/g, g/d) < 1.25 says); 4.999/4 is not
    m = depth_metrics(np.array([[5.0, 4.0, 4.999]]), np.array([[4.0, 5.0, 4.0]]))
    assert m["delta1"] == pytest.approx(1 / 3) and m["delta2"] == m["delta3"] == 1.0


def test_invalid_ground_truth_excluded() -> None:
    gt = np.array([0.0, np.nan, np.inf, -1.0, 0.05, 60.0, 0.1, 50.0, 2.0])
    pred = np.full(gt.shape, 4.0)
    m = depth_metrics(pred, gt)
    assert m["n_pixels"] == 1 and m["density"] == 1.0  # only g = 2; the range is open
    assert m["l1_rel"] == pytest.approx(1.0) and m["l1_inv"] == pytest.approx(0.25)
    m = depth_metrics(pred, gt, min_depth=0.01, max_depth=100.0)
    assert m["n_pixels"] == 5  # 0.05, 60, 0.1, 50, 2


def test_invalid_predictions_lower_density_only() -> None:
    gt = np.array([2.0, 2.0, 2.0, 2.0, 2.0])
    pred = np.array([0.0, np.nan, np.inf, -3.0, 2.0])
    m = depth_metrics(pred, gt)
    assert m["density"] == pytest.approx(1 / 5) and m["n_pixels"] == 1
    assert m["l1_rel"] == 0.0 and m["cp"] == 100.0 and m["delta1"] == 1.0


def test_no_valid_pixels_gives_nan() -> None:
    m = depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert m["density"] == 0.0 and m["n_pixels"] == 0 and math.isnan(m["l1_rel"])
    m = depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))
    assert math.isnan(m["density"]) and math.isnan(m["cp"])


def test_valid_mask_replaces_range_but_not_finiteness() -> None:
    gt = np.array([60.0, 2.0, np.nan, 0.0])
    pred = np.array([30.0, 1.0, 1.0, 1.0])
    m = depth_metrics(pred, gt, valid=np.array([True, False, True, True]))
    assert m["n_pixels"] == 1 and m["l1_rel"] == pytest.approx(0.5)  # only g = 60 counts


def test_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(np.ones((2, 3)), np.ones((3, 2)))


def test_mean_metrics_over_frames() -> None:
    a = depth_metrics(np.array([2.0, 2.0]), np.array([1.0, 2.0]))  # l1_rel 0.5
    b = depth_metrics(np.array([3.0, 0.0]), np.array([1.0, 1.0]))  # l1_rel 2, density 0.5
    empty = depth_metrics(np.ones(2), np.zeros(2))
    s = mean_metrics([a, b, empty])
    assert set(s) == set(SUMMARY_KEYS)
    assert s["l1_rel"] == pytest.approx(1.25)
    assert s["cp"] == pytest.approx(25.0)  # 50 % and 0 %
    assert s["density"] == pytest.approx(0.75)
    assert s["n_frames"] == 2 and s["n_pixels"] == 3
    assert math.isnan(mean_metrics([])["l1_rel"])
