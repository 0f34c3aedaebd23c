"""The method objects behind `Predictor(method=...)`: names and objects give the same predictor, and
every option is checked whichever method it belongs to."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import plane_scene
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.methods import METHODS, SGM, Hybrid, Network, PlaneSweep, make_method
from mvdepth_cli.predictor import Predictor


def test_a_name_and_its_options_make_the_method_object() -> None:
    assert make_method("sgm", sgm_p1=1.0, sgm_p2=20.0, hybrid_window=3) == SGM(1.0, 20.0)
    assert make_method("hybrid", hybrid_window=3, sgm_p1=1.5, box=3) == Hybrid(window=3, p1=1.5)
    assert make_method("planesweep", box=3) == PlaneSweep(3)
    assert {make_method(name).name for name in METHODS} == set(METHODS)
    assert [make_method(name).uses_network for name in METHODS] == [True, True, False, False]
    assert isinstance(make_method("hybrid"), Network)  # the hybrid runs the network first


def test_options_are_checked_whichever_method_they_belong_to() -> None:
    with pytest.raises(MvdepthError, match="hybrid window must be an integer >= 0"):
        make_method("network", hybrid_window=-1)
    with pytest.raises(MvdepthError, match="unknown method 'wta'"):
        make_method("wta")
    with pytest.raises(TypeError, match="hybrid_windw"):
        make_method("hybrid", hybrid_windw=3)
    with pytest.raises(TypeError, match="box"):
        make_method(SGM(), box=3)


def test_a_method_object_predicts_as_its_name_and_options() -> None:
    scene = plane_scene(1.5, height=64, width=96, baseline_m=0.15)
    by_name = Predictor(method="sgm", net_size=(96, 64), sgm_p1=1.0, sgm_p2=20.0, threads=1)
    by_object = Predictor(method=SGM(p1=1.0, p2=20.0), net_size=(96, 64), threads=1)
    assert by_object.method == "sgm" and by_object.method_info() == {"sgm_p1": 1.0, "sgm_p2": 20.0, "sgm_cost": "ad"}
    assert np.array_equal(by_name.predict(*scene), by_object.predict(*scene))
    assert Predictor(method="planesweep").method_info() == {"box": 5}
