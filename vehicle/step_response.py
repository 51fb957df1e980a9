"""``python -m vehicle.step_response --autopilot URL``: offboard step responses of one
autopilot, for ``loadlift bench autopilots``.

Arms, takes off to 1.5 m, switches to offboard at the hover point, then holds a setpoint
``--north-m`` north of it for ``--record-s`` seconds and, from there, a heading ``--yaw-deg``
from the take-off heading for as long; lands. Prints one JSON line: ``{"north": [[t_s,
north_m, yaw_rad], ...], "yaw": [...]}``, positions relative to the hover point and yaw
relative to the take-off heading, t from each step.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from collections.abc import Sequence

from vehicle.autopilot import AutopilotError, AutopilotLink

TAKEOFF_ALTITUDE_M = 1.5
SETTLE_S = 3.0


def _yaw(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


async def fly_steps(
    url: str, north_m: float, yaw_rad: float, record_s: float
) -> dict[str, list[list[float]]]:
    async with AutopilotLink(url) as link:
        await link.wait_healthy(60.0)
        await link.arm()
        await link.takeoff(TAKEOFF_ALTITUDE_M)
        deadline = time.monotonic() + 40.0
        while -link.state.position_ned_m[2] < 0.9 * TAKEOFF_ALTITUDE_M:
            if time.monotonic() > deadline:
                raise AutopilotError(f"no take-off: at {link.state.position_ned_m}")
            await asyncio.sleep(0.05)
        await asyncio.sleep(2.0)  # PX4 finishes its take-off before the offboard switch
        hover = tuple(link.state.position_ned_m)
        yaw0 = _yaw(link.state.quaternion_wxyz)
        await link.start_offboard(hover, yaw0)

        async def hold(target: tuple[float, ...], yaw: float, seconds: float) -> list[list[float]]:
            trace = []
            started = time.monotonic()
            while (now := time.monotonic() - started) < seconds:
                await link.send_trajectory_setpoint(target, (0, 0, 0), (0, 0, 0), yaw)
                state = link.state
                trace.append(
                    [
                        now,
                        state.position_ned_m[0] - hover[0],
                        math.remainder(_yaw(state.quaternion_wxyz) - yaw0, 2 * math.pi),
                    ]
                )
                await asyncio.sleep(0.02)
            return trace

        await hold(hover, yaw0, SETTLE_S)
        north = (hover[0] + north_m, hover[1], hover[2])
        north_trace = await hold(north, yaw0, record_s)
        yaw_trace = await hold(north, yaw0 + yaw_rad, record_s)
        await link.land()
        return {"north": north_trace, "yaw": yaw_trace}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vehicle.step_response",
        description="FLIES THE VEHICLE: arms, takes off to 1.5 m, switches to offboard, steps "
        "north and then in heading, lands. Prints the responses as one JSON line (for "
        "`loadlift bench autopilots`). Meant for simulators; on real hardware only with room "
        "to fly and a safety pilot.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--autopilot", required=True, help="MAVSDK URL, e.g. udpin://0.0.0.0:14540")
    parser.add_argument(
        "--north-m", type=float, default=1.0, help="position step north, m (-5 to 5)"
    )
    parser.add_argument(
        "--yaw-deg", type=float, default=90.0, help="heading step, deg (-180 to 180)"
    )
    parser.add_argument(
        "--record-s", type=float, default=8.0, help="time recorded per step, s (1 to 60)"
    )
    args = parser.parse_args(argv)
    for name, value, low, high in (
        ("--north-m", args.north_m, -5.0, 5.0),
        ("--yaw-deg", args.yaw_deg, -180.0, 180.0),
        ("--record-s", args.record_s, 1.0, 60.0),
    ):
        if not (math.isfinite(value) and low <= value <= high):
            parser.error(f"{name} must be in [{low:g}, {high:g}], got {value}")
    try:
        traces = asyncio.run(
            fly_steps(args.autopilot, args.north_m, math.radians(args.yaw_deg), args.record_s)
        )
    except (AutopilotError, ValueError) as error:
        print(f"vehicle.step_response: error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(traces))
    return 0


if __name__ == "__main__":
    sys.exit(main())
