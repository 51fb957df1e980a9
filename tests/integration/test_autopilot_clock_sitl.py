"""Autopilot-clocked trajectories end to end: ``loadlift sitl --speed 0.5`` (sim_link running
the plant at half real time behind real UDP MAVLink, the vehicle process with MAVSDK, the
ground station) flies the default mission as the 1x run does.

Tolerances. Flown on wall time, as before this change, the 0.5x run tracked with 0.67-0.69 m
RMS and left 12.1 deg of residual swing (the plant got a move twice as fast as planned), against
0.09 m and 0.07 deg at 1x. Flown on the plant's clock the two runs are the same flight up to
the scheduling noise of a shared machine: the tracking RMS must agree within 25 % (+-0.02 m at
1x's 0.09 m; a quarter of the way to a move flown 10 % too fast or slow), the residual swing
within 0.5 deg absolute (the swing-free plan's own residual is under 0.1 deg; 0.5 deg is 5 mm
of load motion on the 0.6 m cable, and 1/24 of what the wall-clocked run left).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.helpers import wait_until
from tests.integration.test_launcher import fly_sitl_together, loadlift_processes

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.integration]


def checked(summary: dict[str, Any], stderr: str) -> dict[str, Any]:
    """The one vehicle's summary of a run that flew entirely on the plant's clock."""
    assert "loadlift sitl: note" not in stderr  # nothing of it is left on wall time
    assert summary["ok"] is True, summary
    (vehicle,) = summary["vehicles"]
    assert vehicle["failsafe_events"] == 0 and vehicle["rejected_inputs"] == 0, vehicle
    return dict(vehicle)


# Alone (tests/conftest.py): the two flights share the cores with each other only, so each
# sees the same machine while the 1x run lasts.
@pytest.mark.alone
@pytest.mark.timeout(600)
def test_half_speed_plant_flies_the_default_mission_as_at_full_speed(tmp_path: Path) -> None:
    before = loadlift_processes()
    # Both at once: the 1x flight ends about halfway through the 0.5x one.
    full, half = (
        checked(summary, stderr)
        for summary, stderr in fly_sitl_together(
            [(tmp_path / "logs-1x", ()), (tmp_path / "logs-0.5x", ("--speed", "0.5"))]
        )
    )
    # The vehicle measured the plant's clock (TIMESYNC) and the ground station used it.
    assert full["autopilot_clock_rate"] == pytest.approx(1.0, abs=0.02), full
    assert half["autopilot_clock_rate"] == pytest.approx(0.5, abs=0.02), half
    assert half["tracking_rms_m"] == pytest.approx(full["tracking_rms_m"], rel=0.25), (full, half)
    assert abs(half["residual_swing_deg"] - full["residual_swing_deg"]) < 0.5, (full, half)
    assert wait_until(lambda: not (loadlift_processes() - before), 10.0), (
        loadlift_processes() - before
    )
