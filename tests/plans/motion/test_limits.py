import numpy as np
import pytest

from plans.errors import LayupError
from plans.motion.limits import RAMP_TO_SPEED_S, MotionLimits
from plans.robot.model import IIWA14_QD_MAX_DEG_S


def test_iiwa_limits_are_the_datasheet_speeds_with_stated_ramps():
    lim = MotionLimits.iiwa14()
    assert np.allclose(np.rad2deg(lim.qd_max), IIWA14_QD_MAX_DEG_S)
    assert np.allclose(lim.qdd_max * RAMP_TO_SPEED_S, lim.qd_max)
    assert np.all(lim.qddd_max > lim.qdd_max)


def test_json_round_trip():
    lim = MotionLimits.iiwa14().scaled(0.5, 0.25)
    back = MotionLimits.from_json(lim.to_json())
    for name in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max"):
        assert np.allclose(getattr(back, name), getattr(lim, name))


@pytest.mark.parametrize("bad", [{"qd_max": -np.ones(7)}, {"qdd_max": np.ones(6)}])
def test_bad_limits_are_refused(bad):
    lim = MotionLimits.iiwa14()
    args = {k: getattr(lim, k) for k in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max")}
    with pytest.raises(LayupError):
        MotionLimits(**(args | bad))


def test_missing_key_names_it():
    d = MotionLimits.iiwa14().to_json()
    del d["max_jerk_rad_s3"]
    with pytest.raises(LayupError, match="max_jerk_rad_s3"):
        MotionLimits.from_json(d)
