"""The mission runner's checks before anything flies."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest

from groundstation.fleet import FleetError
from groundstation.link import FleetLink
from groundstation.planning.cubic import cubic_chain
from groundstation.runner import check_limits, clock_rate, summarize
from vehicle.interface import Limits, Status, Telemetry, VehicleMode

pytestmark = pytest.mark.untimed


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


class _Record:
    def __init__(self, telemetry: Telemetry) -> None:
        self.telemetry = telemetry


class _Link:
    """What the runner reads of a FleetLink: status and telemetry history."""

    def __init__(self, statuses: dict[int, Status], history: list[Telemetry]) -> None:
        self.statuses = statuses
        self.records = [_Record(t) for t in history]

    def status(self, vehicle_id: int) -> Status | None:
        return self.statuses.get(vehicle_id)

    def history(self, vehicle_id: int) -> list[_Record]:
        return self.records


def _fleet_link(statuses: dict[int, Status], history: list[Telemetry]) -> FleetLink:
    """A ``_Link`` where the runner takes a FleetLink (it reads nothing else of one)."""
    return cast(FleetLink, _Link(statuses, history))


def _status(vehicle_id: int, rate: float) -> Status:
    return Status(vehicle_id, VehicleMode.HOVER, "", "", "", (), autopilot_clock_rate=rate)


def _sample(sample_unix_s: float, swing_rad: float) -> Telemetry:
    nan3 = (math.nan, math.nan, math.nan)
    return Telemetry(
        1, 0, 0.0, sample_unix_s, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0), (swing_rad, 0.0), (0.0, 0.0), nan3, (0.0, 0.0, -1.5), True,
        VehicleMode.HOVER, 0, True, True, 1.0, 12.0,
    )  # fmt: skip


def test_the_slowest_reported_autopilot_clock_converts_the_summary_windows() -> None:
    """The vehicles fly on their autopilots' clocks: 5 plant seconds of residual window are
    10 wall seconds at 0.5x."""
    assert clock_rate(_fleet_link({}, []), [1, 2]) == 1.0  # nothing reported: wall time
    assert clock_rate(_fleet_link({1: _status(1, math.nan)}, []), [1]) == 1.0
    assert clock_rate(_fleet_link({1: _status(1, 0.8), 2: _status(2, 0.5)}, []), [1, 2]) == 0.5
    move_end = 1000.0
    link = _fleet_link(
        {1: _status(1, 0.5)}, [_sample(move_end + 1.0, 0.01), _sample(move_end + 8.0, 0.05)]
    )
    wall = summarize(link, 1, move_end - 4.0, move_end, move_end - 20.0, move_end + 12.0)
    half = summarize(link, 1, move_end - 8.0, move_end, move_end - 20.0, move_end + 12.0, 0.5)
    assert wall["residual_swing_deg"] == pytest.approx(math.degrees(0.01), abs=1e-3)
    assert half["residual_swing_deg"] == pytest.approx(math.degrees(0.05), abs=1e-3)
    assert half["autopilot_clock_rate"] == 0.5
