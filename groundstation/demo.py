"""``loadlift demo`` (``make demo``): the reference maneuver flown on the built-in plant through
MAVSDK, exactly as a script would fly PX4 SITL.

Starts ``python -m sim_link`` as its own process, takes off to 1.5 m, flies 2 m north in 4 s on
a cubic trajectory in offboard (position + velocity + acceleration setpoints at 50 Hz), holds
5 s, lands, and reports the load's residual swing. The ground station will replace this with
full missions; until then this is the end-to-end check a new user can run.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from rich.console import Console

from sim_link.mavlink_endpoint import LOAD_COMPONENT_ID, LOAD_FIELDS

T = TypeVar("T")

TAKEOFF_ALTITUDE_M = 1.5
MOVE_NORTH_M = 2.0
MOVE_DURATION_S = 4.0
HOLD_DURATION_S = 5.0
SETPOINT_RATE_HZ = 50.0


@dataclass
class FlightLog:
    load_samples: list[tuple[float, float, float]] = field(default_factory=list)  # t, phi, theta
    tracking_errors_m: list[float] = field(default_factory=list)


def cubic(t_s: float) -> tuple[float, float, float]:
    """Position, velocity, acceleration along the move at time t (zero speed at both ends)."""
    s = min(max(t_s / MOVE_DURATION_S, 0.0), 1.0)
    d, T_ = MOVE_NORTH_M, MOVE_DURATION_S
    inside = 0.0 < t_s < T_
    return (
        d * (3 * s * s - 2 * s**3),
        d * (6 * s - 6 * s * s) / T_ if inside else 0.0,
        d * (6 - 12 * s) / T_**2 if inside else 0.0,
    )


async def _first(
    stream: AsyncIterator[T], predicate: Callable[[T], bool], timeout_s: float, what: str
) -> T:
    async def scan() -> T:
        async for item in stream:
            if predicate(item):
                return item
        raise RuntimeError(f"stream ended while waiting for {what}")

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except TimeoutError:
        raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}") from None
    finally:
        aclose = getattr(stream, "aclose", None)
        if aclose is not None:
            await aclose()


async def fly(console: Console, speed: float) -> dict[str, Any]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.offboard import (
        AccelerationNed,
        OffboardAsync,
        PositionNedYaw,
        VelocityNedYaw,
    )
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
    from mavsdk.logging import LogLevel, log_subscribe

    # MAVSDK prints its debug chatter to stdout; keep warnings and errors only.
    log_subscribe(lambda level, *_: level in (LogLevel.DEBUG, LogLevel.INFO))
    log = FlightLog()
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection("udpin://0.0.0.0:14540")
        console.log("waiting for the autopilot on udp 14540")
        drone = await sdk.first_autopilot(timeout_s=60.0)
        if drone is None:
            raise RuntimeError("no autopilot heartbeat on udp 14540 within 60 s")
        action, offboard = ActionAsync(drone), OffboardAsync(drone)
        telemetry, direct = TelemetryAsync(drone), MavlinkDirectAsync(drone)
        await _first(
            telemetry.subscribe_health(),
            lambda h: h.is_local_position_ok and h.is_armable,
            30,
            "health checks",
        )
        console.log("health OK; taking off")
        await action.set_takeoff_altitude(TAKEOFF_ALTITUDE_M)
        await action.arm()
        await action.takeoff()
        await _first(
            telemetry.subscribe_flight_mode(),
            lambda m: m == FlightMode.HOLD,
            30 / speed,
            "take-off to finish",
        )
        await asyncio.sleep(1.0 / speed)

        latest: dict[str, float] = {}

        async def record_load() -> None:
            async for message in direct.subscribe_message("DEBUG_FLOAT_ARRAY"):
                if message.component_id != LOAD_COMPONENT_ID:
                    continue
                data = json.loads(message.fields_json)["data"]
                values = dict(zip(LOAD_FIELDS, data, strict=False))
                log.load_samples.append(
                    (time.monotonic(), values["phi_rad"] or 0.0, values["theta_rad"] or 0.0)
                )

        async def record_position() -> None:
            async for pv in telemetry.subscribe_position_velocity_ned():
                latest["north"] = pv.position.north_m
                latest["east"] = pv.position.east_m
                latest["down"] = pv.position.down_m

        recorders = [asyncio.create_task(record_load()), asyncio.create_task(record_position())]
        try:
            down = -TAKEOFF_ALTITUDE_M
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, down, 0.0))
            await offboard.start()
            console.log("offboard: cubic trajectory 2 m north in 4 s")
            start = time.monotonic()
            move_end = start + MOVE_DURATION_S / speed
            period = 1.0 / SETPOINT_RATE_HZ / speed
            next_tick = start
            while (now := time.monotonic()) < move_end + HOLD_DURATION_S / speed:
                t_s = (now - start) * speed
                north, v_north, a_north = cubic(t_s)
                await offboard.set_position_velocity_acceleration_ned(
                    PositionNedYaw(north, 0.0, down, 0.0),
                    VelocityNedYaw(v_north, 0.0, 0.0, 0.0),
                    AccelerationNed(a_north, 0.0, 0.0),
                )
                if "north" in latest:
                    log.tracking_errors_m.append(
                        math.dist(
                            (latest["north"], latest["east"], latest["down"]), (north, 0.0, down)
                        )
                    )
                next_tick += period
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            final = dict(latest)
            await offboard.stop()
        finally:
            for task in recorders:
                task.cancel()
            await asyncio.gather(*recorders, return_exceptions=True)
        console.log("landing")
        await action.land()
        await _first(
            telemetry.subscribe_armed(), lambda armed: not armed, 60 / speed, "landing and disarm"
        )

    swing = [max(abs(phi), abs(theta)) for t, phi, theta in log.load_samples if t >= move_end]
    errors = log.tracking_errors_m
    return {
        "ok": True,
        "mission": "reference maneuver (cubic, 2 m north in 4 s at 1.5 m)",
        "residual_swing_deg": round(math.degrees(max(swing)), 3) if swing else None,
        "tracking_rms_m": round(math.sqrt(sum(e * e for e in errors) / len(errors)), 4)
        if errors
        else None,
        "final_position_error_m": round(
            math.dist(
                (
                    final.get("north", math.nan),
                    final.get("east", math.nan),
                    final.get("down", math.nan),
                ),
                (MOVE_NORTH_M, 0.0, -TAKEOFF_ALTITUDE_M),
            ),
            4,
        ),
        "load_samples": len(log.load_samples),
    }


def run_demo(json_output: bool = False, speed: float = 1.0) -> int:
    console = Console(stderr=True)
    env = dict(os.environ)
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_link", "--speed", str(speed)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    summary: dict[str, Any]
    try:
        with console.status("flying the reference maneuver on sim_link"):
            summary = asyncio.run(fly(console, speed))
    except (RuntimeError, OSError) as error:
        summary = {"ok": False, "error": str(error)}
        console.print(f"[red]demo failed:[/red] {error}")
    except KeyboardInterrupt:
        summary = {"ok": False, "error": "interrupted"}
    finally:
        with contextlib.suppress(ProcessLookupError):
            sim.send_signal(signal.SIGINT)
        try:
            _, sim_stderr = sim.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            _, sim_stderr = sim.communicate()
        if sim.returncode not in (0, -signal.SIGINT) and "error" in (sim_stderr or ""):
            console.print(sim_stderr.strip())
    if json_output:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            console.print(f"{key:24s} {value}")
    return 0 if summary.get("ok") else 1
