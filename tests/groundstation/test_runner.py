"""The mission runner's checks before anything flies."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.fleet import FleetError
from groundstation.planning.cubic import cubic_chain
from groundstation.runner import check_limits
from vehicle.interface import Limits


def test_a_plan_over_the_mission_limits_is_refused_before_take_off() -> None:
    start = np.array([0.0, 0.0, -1.5])
    # 2 m in 4 s: the cubic peaks at 0.75 m/s and 0.75 m/s^2.
    trajectory = cubic_chain(start, np.array([[2.0, 0.0, -1.5]]), 4.0)
    check_limits(trajectory, Limits(max_speed_m_s=0.8, max_acceleration_m_s2=0.8), 1)
    with pytest.raises(
        FleetError, match=r"vehicle 3: .* 0\.75 m/s at t=2\.00 s exceeds max_speed_m_s 0\.5"
    ):
        check_limits(trajectory, Limits(max_speed_m_s=0.5), 3)
    with pytest.raises(
        FleetError, match=r"0\.75 m/s\^2 at t=\S+ s exceeds max_acceleration_m_s2 0\.5"
    ):
        check_limits(trajectory, Limits(max_acceleration_m_s2=0.5), 1)
