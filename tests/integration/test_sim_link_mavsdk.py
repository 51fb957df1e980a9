"""MAVSDK 4.1.0 (asyncio API, GROUND_STATION) flies ``python -m sim_link`` as it flies PX4 SITL.

Each test starts its own sim_link process on ports unique to the session (fixture ``sim``),
connects MAVSDK with ``udpin://0.0.0.0:<offboard port>`` and, where a test needs to see the
wire, a pymavlink client on the ground-control link (fixture ``gcs``).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncGenerator, Callable
from typing import TypeVar

import pytest
from mavsdk.asyncio import Autopilot
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.offboard import (
    Attitude,
    AttitudeRate,
    OffboardAsync,
    OffboardError,
    OffboardResult,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import (
    FlightMode,
    PositionVelocityNed,
    Quaternion,
    TelemetryAsync,
)

from sim_link.mavlink_endpoint import LOAD_COMPONENT_ID, LOAD_FIELDS
from tests.helpers import SimLinkProcess, wait_until_async
from tests.integration.conftest import Aio, Mav, MavClient

pytestmark = pytest.mark.integration

G = 9.80665
# Hummingbird (0.5 kg) + 0.1 kg slung load: collective thrust / maximum total thrust at hover,
# maximum = 4 rotors * 5.57e-6 N/(rad/s)^2 * (1500 rad/s)^2.
HOVER_THRUST = (0.6 * G) / (4 * 5.57e-6 * 1500.0**2)
CABLE_LENGTH_M = 0.6

T = TypeVar("T")


async def _takeoff(aio: Aio, action: ActionAsync, tel: TelemetryAsync, altitude_m: float) -> None:
    """Health -> set takeoff altitude -> arm -> takeoff -> HOLD at altitude (settled)."""
    await aio.first_matching(
        tel.subscribe_health(),
        lambda h: h.is_local_position_ok and h.is_armable and h.is_home_position_ok,
        15,
    )
    await action.set_takeoff_altitude(altitude_m)
    await action.arm()
    await action.takeoff()
    await aio.first_matching(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 15)
    await aio.first_matching(
        tel.subscribe_position_velocity_ned(),
        lambda pv: (
            abs(-pv.position.down_m - altitude_m) < 0.1
            and math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s) < 0.1
        ),
        10,
    )


def _at_rest(samples: int = 25, speed_m_s: float = 0.05) -> Callable[[PositionVelocityNed], bool]:
    """A predicate for position/velocity samples: true at the end of ``samples`` consecutive
    ones slower than ``speed_m_s`` (0.5 s at MAVSDK's 50 Hz)."""
    run = 0

    def pred(pv: PositionVelocityNed) -> bool:
        nonlocal run
        v = pv.velocity
        run = run + 1 if math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < speed_m_s else 0
        return run >= samples

    return pred


async def _position(tel: TelemetryAsync) -> PositionVelocityNed:
    return await anext_value(tel.subscribe_position_velocity_ned())


async def anext_value(agen: AsyncGenerator[T, None]) -> T:
    try:
        return await asyncio.wait_for(agen.__anext__(), 3.0)
    finally:
        await agen.aclose()


@pytest.mark.timeout(90)
def test_connect_health_takeoff(sim: SimLinkProcess, aio: Aio) -> None:
    altitude_m = 1.5

    async def scenario() -> dict:
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            action, tel = ActionAsync(drone), TelemetryAsync(drone)
            assert await drone.autopilot_type() == Autopilot.PX4
            assert await drone.get_system_id() == 1
            await aio.first_matching(tel.subscribe_health_all_ok(), bool, 15)
            health = await aio.first_matching(tel.subscribe_health(), lambda h: h.is_armable, 10)
            # Param round trip (PARAM_SET MIS_TAKEOFF_ALT, then PARAM_REQUEST_READ).
            await action.set_takeoff_altitude(altitude_m)
            read_back = await action.get_takeoff_altitude()
            start = await _position(tel)

            modes: list[FlightMode] = []

            async def record_modes() -> None:
                async for mode in tel.subscribe_flight_mode():
                    if not modes or modes[-1] != mode:
                        modes.append(mode)

            recorder = asyncio.create_task(record_modes())
            await action.arm()
            await aio.first_matching(tel.subscribe_armed(), bool, 5)
            await action.takeoff()
            await aio.first_matching(
                tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 15
            )
            # At rest in HOLD, then read the altitude above the take-off point.
            await aio.first_matching(tel.subscribe_position_velocity_ned(), _at_rest(), 10)
            samples = await aio.collect(tel.subscribe_position_velocity_ned(), 0.5)
            recorder.cancel()
            return {
                "health": health,
                "read_back": read_back,
                "start_down": start.position.down_m,
                "altitudes": [start.position.down_m - s.position.down_m for s in samples],
                "modes": modes,
            }

    r = aio.run(scenario(), 60)
    health = r["health"]
    assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
    assert health.is_magnetometer_calibration_ok and health.is_local_position_ok
    assert health.is_global_position_ok and health.is_home_position_ok and health.is_armable
    assert r["read_back"] == pytest.approx(altitude_m)
    assert r["altitudes"], "no position telemetry in HOLD"
    print(f"takeoff: altitude {min(r['altitudes']):.3f}..{max(r['altitudes']):.3f} m, {r['modes']}")
    for altitude in r["altitudes"]:
        assert altitude == pytest.approx(altitude_m, abs=0.2)
    modes = r["modes"]
    assert FlightMode.TAKEOFF in modes, modes
    assert modes.index(FlightMode.TAKEOFF) < len(modes) - 1
    assert modes[modes.index(FlightMode.TAKEOFF) + 1] == FlightMode.HOLD, modes
    assert modes[-1] == FlightMode.HOLD


def _yaw_deg(q: Quaternion) -> float:
    return math.degrees(math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2)))


def _euler_deg(q: Quaternion) -> tuple[float, float, float]:
    roll = math.atan2(2 * (q.w * q.x + q.y * q.z), 1 - 2 * (q.x**2 + q.y**2))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (q.w * q.y - q.z * q.x))))
    return math.degrees(roll), math.degrees(pitch), _yaw_deg(q)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class _Recorder:
    """Keeps the newest telemetry in the background (position/velocity, attitude, mode)."""

    def __init__(self, tel: TelemetryAsync) -> None:
        self.pv: list[tuple[float, PositionVelocityNed]] = []
        self.att: list[tuple[float, Quaternion]] = []
        self.modes: list[tuple[float, FlightMode]] = []
        self._tasks = [
            asyncio.create_task(self._run(tel.subscribe_position_velocity_ned(), self.pv)),
            asyncio.create_task(self._run(tel.subscribe_attitude_quaternion(), self.att)),
            asyncio.create_task(self._modes(tel.subscribe_flight_mode())),
        ]

    async def _run(self, agen: AsyncGenerator[T, None], sink: list[tuple[float, T]]) -> None:
        async for value in agen:
            sink.append((time.monotonic(), value))

    async def _modes(self, agen: AsyncGenerator[FlightMode, None]) -> None:
        async for mode in agen:
            if not self.modes or self.modes[-1][1] != mode:
                self.modes.append((time.monotonic(), mode))

    def since(self, sink: list[tuple[float, T]], t0: float, t1: float = math.inf) -> list[T]:
        return [v for t, v in sink if t0 <= t <= t1]

    def last_pv(self) -> PositionVelocityNed:
        return self.pv[-1][1]

    async def at_rest(
        self,
        timeout_s: float,
        samples: int = 25,
        speed_m_s: float = 0.05,
        moved_from: tuple[float, float, float] | None = None,
        moved_m: float = 0.0,
    ) -> float:
        """Wait for ``samples`` consecutive position/velocity samples slower than
        ``speed_m_s`` that arrived from now on (and, with ``moved_from``, after one at least
        ``moved_m`` from it: the move has happened). Returns the time of the last one."""
        since, seen, run, moved = time.monotonic(), 0, 0, moved_from is None
        deadline = since + timeout_s
        while time.monotonic() < deadline:
            fresh = [(t, pv) for t, pv in self.pv[seen:] if t >= since]
            seen = len(self.pv)
            for t, pv in fresh:
                p, v = pv.position, pv.velocity
                if moved_from is not None and not moved:
                    moved = math.dist((p.north_m, p.east_m, p.down_m), moved_from) >= moved_m
                slow = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < speed_m_s
                run = run + 1 if moved and slow else 0
                if run >= samples:
                    return t
            await asyncio.sleep(0.02)
        raise AssertionError(f"not at rest within {timeout_s} s")

    async def until(self, pred: Callable[[PositionVelocityNed], bool], timeout_s: float) -> float:
        """Wait for a position/velocity sample from now on that ``pred`` accepts; its time."""
        since, seen = time.monotonic(), 0
        deadline = since + timeout_s
        while time.monotonic() < deadline:
            for t, pv in self.pv[seen:]:
                if t >= since and pred(pv):
                    return t
            seen = len(self.pv)
            await asyncio.sleep(0.02)
        raise AssertionError(f"no matching position/velocity sample within {timeout_s} s")

    def stop(self) -> None:
        for task in self._tasks:
            task.cancel()


@pytest.mark.timeout(120)
def test_offboard_position_velocity_attitude_rates(sim: SimLinkProcess, aio: Aio) -> None:
    async def scenario() -> dict:
        out: dict = {}
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            action, tel, off = ActionAsync(drone), TelemetryAsync(drone), OffboardAsync(drone)
            await tel.set_rate_position_velocity_ned(50.0)
            await tel.set_rate_attitude_quaternion(50.0)
            rec = _Recorder(tel)
            await _takeoff(aio, action, tel, 1.5)
            here = rec.last_pv().position

            # Position: 2 m north at 1.5 m.
            await off.set_position_ned(PositionNedYaw(here.north_m, here.east_m, -1.5, 0.0))
            await off.start()
            await aio.first_matching(
                tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3
            )
            target = (here.north_m + 2.0, here.east_m, -1.5)
            await off.set_position_ned(PositionNedYaw(*target, 0.0))
            start = (here.north_m, here.east_m, -1.5)
            await rec.at_rest(10.0, moved_from=start, moved_m=1.0)
            p = rec.last_pv().position
            out["position_error"] = math.dist((p.north_m, p.east_m, p.down_m), target)

            # Velocity: 1 m/s east for 2 s.
            t0 = time.monotonic()
            await off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
            east = (0.0, 1.0, 0.0)
            reached = await rec.until(
                lambda pv: (
                    math.dist(
                        (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s), east
                    )
                    < 0.15
                ),
                5.0,
            )
            # Then it must hold the velocity: every sample of the next 0.5 s (a window of
            # time, nothing to await but its end).
            await asyncio.sleep(max(0.0, reached + 0.5 - time.monotonic()))
            t1 = reached + 0.5
            out["velocity"] = [
                (v.velocity.north_m_s, v.velocity.east_m_s, v.velocity.down_m_s)
                for v in rec.since(rec.pv, t1 - 0.5, t1)
            ]
            p = rec.last_pv().position
            await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, -1.5, 0.0))
            await rec.at_rest(10.0)

            # Attitude: 5 degrees nose down at hover thrust -> accelerate north.
            pitch_deg = -5.0
            v0 = rec.last_pv().velocity
            t0 = time.monotonic()
            thrust = HOVER_THRUST / math.cos(math.radians(pitch_deg))
            await off.set_attitude(Attitude(0.0, pitch_deg, 0.0, thrust))
            # The velocity gained over a fixed 1.5 s of attitude: a window, nothing to await.
            await asyncio.sleep(1.5)
            t1 = time.monotonic()
            v1 = rec.last_pv().velocity
            out["attitude_dv"] = (
                v1.north_m_s - v0.north_m_s,
                v1.east_m_s - v0.east_m_s,
                v1.down_m_s - v0.down_m_s,
            )
            out["attitude"] = [_euler_deg(q) for q in rec.since(rec.att, t0 + 0.5, t1)]
            p = rec.last_pv().position
            await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, -1.5, 0.0))
            await rec.at_rest(10.0)

            # Body rates: yaw at 30 deg/s for 2 s at hover thrust.
            rate_deg_s = 30.0
            t0 = time.monotonic()
            await off.set_attitude_rate(AttitudeRate(0.0, 0.0, rate_deg_s, HOVER_THRUST))
            # The yaw turned over a fixed 2 s: a window of time, nothing to await.
            await asyncio.sleep(2.0)
            t1 = time.monotonic()
            att = [(t, q) for t, q in rec.att if t0 + 0.5 <= t <= t1]
            out["yaw_rate"] = _wrap_deg(_yaw_deg(att[-1][1]) - _yaw_deg(att[0][1])) / (
                att[-1][0] - att[0][0]
            )
            p = rec.last_pv().position
            await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, -1.5, 0.0))
            await rec.at_rest(10.0)

            await off.stop()
            await aio.first_matching(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 3)
            await action.land()
            await aio.first_matching(tel.subscribe_armed(), lambda a: not a, 20)
            out["modes"] = [m for _, m in rec.modes]
            rec.stop()
        return out

    r = aio.run(scenario(), 100)
    velocity = [sum(v[i] for v in r["velocity"]) / max(1, len(r["velocity"])) for i in range(3)]
    pitch = [a[1] for a in r["attitude"]]
    print(
        f"offboard: position error {r['position_error']:.3f} m; mean velocity {velocity}; "
        f"attitude dv {r['attitude_dv']}, pitch {min(pitch, default=0):.2f}.."
        f"{max(pitch, default=0):.2f} deg; yaw rate {r['yaw_rate']:.2f} deg/s"
    )
    # PX4's own offboard tests accept 0.3 m.
    assert r["position_error"] < 0.3, r["position_error"]
    assert r["velocity"], "no velocity telemetry"
    for vn, ve, vd in r["velocity"]:
        assert math.dist((vn, ve, vd), (0.0, 1.0, 0.0)) < 0.15, (vn, ve, vd)
        assert abs(math.degrees(math.atan2(vn, ve))) < 5.0  # heading of travel: east
    # Attitude: accelerates north (nose down), not sideways; attitude tracks within 2 degrees.
    dvn, dve, dvd = r["attitude_dv"]
    assert dvn > 0.5, r["attitude_dv"]
    assert abs(dve) < 0.2 * dvn and abs(dvd) < 0.3, r["attitude_dv"]
    assert r["attitude"]
    for roll, pitch, yaw in r["attitude"]:
        assert roll == pytest.approx(0.0, abs=2.0)
        assert pitch == pytest.approx(-5.0, abs=2.0)
        assert yaw == pytest.approx(0.0, abs=2.0)
    assert r["yaw_rate"] == pytest.approx(30.0, rel=0.1)
    modes = r["modes"]
    assert modes[modes.index(FlightMode.OFFBOARD) :][:3] == [
        FlightMode.OFFBOARD,
        FlightMode.HOLD,
        FlightMode.LAND,
    ], modes


@pytest.mark.timeout(90)
def test_offboard_position_yaw_step_turns_like_px4(sim: SimLinkProcess, aio: Aio) -> None:
    """Issue 16: a position setpoint with yaw 90 deg, as PX4's offboard tests send it. The yaw
    demand saturates the rotors at hover (about 12 % thrust); PX4's allocation turns with the
    yaw that fits, so the heading gets there and the position holds."""
    yaw_deg = 90.0

    async def scenario() -> dict:
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            action, tel, off = ActionAsync(drone), TelemetryAsync(drone), OffboardAsync(drone)
            await tel.set_rate_position_velocity_ned(50.0)
            await tel.set_rate_attitude_quaternion(50.0)
            rec = _Recorder(tel)
            await _takeoff(aio, action, tel, 1.5)
            here = rec.last_pv().position
            target = (here.north_m, here.east_m, -1.5)
            await off.set_position_ned(PositionNedYaw(*target, 0.0))
            await off.start()
            await aio.first_matching(
                tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3
            )
            # A second of offboard hover at the take-off heading, so the step starts from a
            # steady hold: a window of time, nothing to await.
            await asyncio.sleep(1.0)
            t0 = time.monotonic()
            await off.set_position_ned(PositionNedYaw(*target, yaw_deg))
            # The turn is watched for 10 s (it must arrive within 8 s and then stay): a window.
            await asyncio.sleep(10.0)
            t1 = time.monotonic()
            await off.stop()
            rec.stop()
            return {
                "target": target,
                "attitude": [(t - t0, _euler_deg(q)) for t, q in rec.att if t0 <= t <= t1],
                "positions": [
                    (pv.position.north_m, pv.position.east_m, pv.position.down_m)
                    for pv in rec.since(rec.pv, t0, t1)
                ],
            }

    r = aio.run(scenario(), 75)
    attitude = r["attitude"]
    assert attitude and attitude[-1][0] > 9.0, "no attitude telemetry through the turn"
    errors = [(t, abs(_wrap_deg(yaw - yaw_deg))) for t, (_roll, _pitch, yaw) in attitude]
    reached = next((t for t, error in errors if error < 5.0), math.inf)
    after = [error for t, error in errors if t >= reached]
    worst_tilt = max(max(abs(roll), abs(pitch)) for _t, (roll, pitch, _yaw) in attitude)
    drift = max(math.dist(p, r["target"]) for p in r["positions"])
    print(
        f"yaw step {yaw_deg:.0f} deg: within 5 deg after {reached:.2f} s, then at most "
        f"{max(after, default=math.nan):.2f} deg off; tilt <= {worst_tilt:.2f} deg; "
        f"position within {drift:.3f} m"
    )
    assert reached < 8.0, errors[-1]
    # Settled, not passing through: it stays there (overshoot included).
    assert max(after) < 5.0, max(after)
    # The turn is yaw only: level and on the spot (PX4's offboard tests accept 0.3 m).
    assert worst_tilt < 5.0, worst_tilt
    assert drift < 0.3, drift


@pytest.mark.timeout(60)
def test_offboard_refused_without_setpoints(
    sim: SimLinkProcess, gcs: MavClient, aio: Aio, mav: Mav
) -> None:
    mavlink = mav.dialect
    rejected = mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    async def scenario() -> None:
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            off, tel = OffboardAsync(drone), TelemetryAsync(drone)
            # MAVSDK refuses locally (nothing goes on the wire) before any set_*().
            with pytest.raises(OffboardError) as error:
                await off.start()
            assert error.value.result == OffboardResult.NO_SETPOINT_SET

            # On the wire: DO_SET_MODE OFFBOARD with no setpoint ever streamed.
            t = gcs.now()
            ack = await asyncio.to_thread(gcs.set_mode, *mav.OFFBOARD)
            assert ack.result == rejected, ack
            text = await asyncio.to_thread(gcs.wait_statustext, "Offboard", 3.0, t)
            assert text.severity <= mavlink.MAV_SEVERITY_WARNING
            hb = await asyncio.to_thread(gcs.heartbeat, 1, 3.0)
            assert mav.decode_custom_mode(hb.custom_mode) != mav.OFFBOARD
            assert await tel.flight_mode() != FlightMode.OFFBOARD

            # One setpoint makes the switch possible; once it is stale it is refused again.
            setpoint_sent = gcs.send(mav.position_target(0.0, 0.0, -1.0))
            ack = await asyncio.to_thread(gcs.set_mode, *mav.OFFBOARD)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
            await asyncio.to_thread(gcs.wait_mode, mav.OFFBOARD, 3.0)
            ack = await asyncio.to_thread(gcs.set_mode, *mav.AUTO_LOITER)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
            # > COM_OF_LOSS_T since that setpoint, on the sim's clock (where it is timed).
            await asyncio.to_thread(gcs.wait_sim_clock, setpoint_sent, 1.2)
            ack = await asyncio.to_thread(gcs.set_mode, *mav.OFFBOARD)
            assert ack.result == rejected, ack

    aio.run(scenario(), 45)


@pytest.mark.timeout(90)
def test_offboard_loss_failsafe_hold_then_land(
    sim: SimLinkProcess, gcs: MavClient, aio: Aio, mav: Mav
) -> None:
    """The setpoint stream stops abruptly: OFFBOARD -> AUTO_LOITER after COM_OF_LOSS_T, the
    position holds, AUTO_LAND after COM_OBL_LAND_T, then it lands and disarms."""
    mavlink = mav.dialect
    loss_s, land_after_s = 1.0, 2.0

    async def scenario() -> dict:
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            action, tel, param = ActionAsync(drone), TelemetryAsync(drone), ParamAsync(drone)
            await param.set_param_float("COM_OBL_LAND_T", land_after_s)  # PARAM_SET
            assert await param.get_param_float("COM_OBL_LAND_T") == pytest.approx(land_after_s)
            assert await param.get_param_float("COM_OF_LOSS_T") == pytest.approx(loss_s)
            await _takeoff(aio, action, tel, 1.5)
            n, e, _ = await asyncio.to_thread(gcs.position)

            # Stream setpoints ourselves (20 Hz, like MAVSDK) and switch to offboard.
            streamer = gcs.stream(lambda: mav.position_target(n, e, -1.5), 20.0)
            await wait_until_async(lambda: streamer.count >= 3, 2.0, "setpoints sent")
            ack = await asyncio.to_thread(gcs.set_mode, *mav.OFFBOARD)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
            await aio.first_matching(
                tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3
            )
            await asyncio.to_thread(gcs.wait_settled, gcs.now())  # at rest in offboard
            at_loss = await asyncio.to_thread(gcs.position)
            last_setpoint = streamer.stop()

            hold = await asyncio.to_thread(gcs.wait_mode, mav.AUTO_LOITER, 3.0, last_setpoint)
            land = await asyncio.to_thread(gcs.wait_mode, mav.AUTO_LAND, 5.0, hold.t)
            disarmed = await asyncio.to_thread(gcs.wait_armed, False, 15.0, land.t)
            # Every heartbeat between the last setpoint and the hold one still said OFFBOARD.
            between = gcs.select(
                "HEARTBEAT", lambda m: m.get_srcComponent() == 1, last_setpoint, hold.t - 1e-6
            )
            texts = [r.msg.text for r in gcs.select("STATUSTEXT", since=last_setpoint)]
            positions = [
                (r.msg.x, r.msg.y, r.msg.z)
                for r in gcs.select("LOCAL_POSITION_NED", since=hold.t, until=land.t)
            ]
            mavsdk_mode = await tel.flight_mode()
            return {
                "loss_delay": hold.t - last_setpoint,
                "land_delay": land.t - hold.t,
                "disarm_delay": disarmed.t - land.t,
                "between": [mav.decode_custom_mode(m.msg.custom_mode) for m in between],
                "hold_hb": hold.msg,
                "at_loss": at_loss,
                "positions": positions,
                "texts": texts,
                "final_z": (await asyncio.to_thread(gcs.position))[2],
                "mavsdk_mode": mavsdk_mode,
                "armed": await tel.armed(),
            }

    r = aio.run(scenario(), 75)
    print(
        f"offboard loss: left OFFBOARD {r['loss_delay']:.3f} s after the last setpoint, "
        f"AUTO_LAND {r['land_delay']:.3f} s later, disarmed {r['disarm_delay']:.2f} s after that"
    )
    # Leaves OFFBOARD once no setpoint arrived for COM_OF_LOSS_T; it reports the new mode in the
    # next tick (4 ms of simulated time), not at the next 1 Hz heartbeat.
    assert loss_s - 0.02 <= r["loss_delay"] <= loss_s + 0.5, r["loss_delay"]
    assert all(mode == mav.OFFBOARD for mode in r["between"]), r["between"]
    assert r["hold_hb"].system_status == mavlink.MAV_STATE_CRITICAL  # failsafe active
    assert any("offboard" in t.lower() for t in r["texts"]), r["texts"]
    assert r["positions"], "no LOCAL_POSITION_NED during the hold"
    for p in r["positions"]:
        assert math.dist(p, r["at_loss"]) < 0.5, (p, r["at_loss"])
    assert land_after_s - 0.05 <= r["land_delay"] <= land_after_s + 0.5, r["land_delay"]
    assert r["final_z"] > -0.1  # on the ground
    assert not r["armed"]


@pytest.mark.timeout(90)
def test_load_state_debug_float_array(sim: SimLinkProcess, aio: Aio) -> None:
    index = {name: i for i, name in enumerate(LOAD_FIELDS)}

    async def scenario() -> dict:
        async with aio.drone(sim.ports.offboard_remote()) as (_sdk, drone):
            action, tel = ActionAsync(drone), TelemetryAsync(drone)
            off, direct = OffboardAsync(drone), MavlinkDirectAsync(drone)
            # One subscription to every message keeps their order on the wire: the vehicle's
            # LOCAL_POSITION_NED of a tick follows that tick's load message (both 50 Hz here).
            stream: list[tuple[str, dict]] = []
            loads: list[tuple[int, dict]] = []  # (index in stream, fields)
            load_meta: set[tuple[int, int]] = set()

            async def record() -> None:
                async for m in direct.subscribe_message(""):
                    if m.message_name == "DEBUG_FLOAT_ARRAY":
                        load_meta.add((m.system_id, m.component_id))
                        loads.append((len(stream), json.loads(m.fields_json)))
                        stream.append(("LOAD", loads[-1][1]))
                    elif m.message_name == "LOCAL_POSITION_NED" and m.component_id == 1:
                        stream.append(("POSITION", json.loads(m.fields_json)))

            tasks = [asyncio.create_task(record())]
            await _takeoff(aio, action, tel, 1.5)
            # The swing of the take-off has died down: 25 load samples (0.5 s) under 2 deg.
            calm = math.radians(2)
            await wait_until_async(
                lambda: (
                    len(loads) >= 25
                    and all(
                        abs(d["data"][index["phi_rad"]]) < calm
                        and abs(d["data"][index["theta_rad"]]) < calm
                        for _, d in loads[-25:]
                    )
                ),
                10.0,
                "the load at rest",
            )
            hover_from = len(loads)
            # Then 1 s of hover samples, each checked: a window of time, nothing to await.
            await asyncio.sleep(1.0)
            hover = loads[hover_from:]
            p = (await _position(tel)).position
            await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, -1.5, 0.0))
            await off.start()
            step_from = len(loads)
            await off.set_position_ned(PositionNedYaw(p.north_m + 2.0, p.east_m, -1.5, 0.0))
            # The swing over the first 3 s of a 2 m step: a window of time, nothing to await.
            await asyncio.sleep(3.0)
            step = loads[step_from:]
            for task in tasks:
                task.cancel()
            await off.stop()
            return {"meta": load_meta, "hover": hover, "step": step, "stream": stream}

    r = aio.run(scenario(), 75)
    assert r["meta"], "no DEBUG_FLOAT_ARRAY received"
    assert r["meta"] == {(1, LOAD_COMPONENT_ID)}
    stream = r["stream"]

    def relative(at: int, load: dict) -> tuple[float, ...] | None:
        """Load position minus the vehicle position sent right after it (same tick)."""
        following = stream[at + 1] if at + 1 < len(stream) else None
        if following is None or following[0] != "POSITION":
            return None
        vehicle = (following[1]["x"], following[1]["y"], following[1]["z"])
        data = load["data"]
        keys = ("north_m", "east_m", "down_m")
        return tuple(data[index[k]] - v for k, v in zip(keys, vehicle, strict=True))

    assert r["hover"] and r["step"]
    matched = 0
    for at, load in r["hover"] + r["step"]:
        assert load["name"] == "LOAD" and load["array_id"] == 1
        data = load["data"]
        assert all(v is not None for v in data), data  # NaN would arrive as null
        assert data[index["cable_length_m"]] == pytest.approx(CABLE_LENGTH_M)
        assert data[index["mass_kg"]] == pytest.approx(0.1)
        assert data[index["taut"]] == pytest.approx(1.0)
        rel = relative(at, load)
        if rel is not None:
            matched += 1
            assert math.hypot(*rel) == pytest.approx(CABLE_LENGTH_M, abs=0.05), rel
    assert matched > 0.5 * len(r["hover"] + r["step"]), matched
    for at, load in r["hover"]:
        rel = relative(at, load)
        if rel is not None:
            assert math.dist(rel, (0.0, 0.0, CABLE_LENGTH_M)) < 0.05, rel
        assert abs(load["data"][index["phi_rad"]]) < math.radians(2)
        assert abs(load["data"][index["theta_rad"]]) < math.radians(2)
    swing = max(
        max(abs(d["data"][index["phi_rad"]]), abs(d["data"][index["theta_rad"]]))
        for _, d in r["step"]
    )
    print(
        f"load: {matched}/{len(r['hover'] + r['step'])} paired, swing {math.degrees(swing):.1f} deg"
    )
    assert swing > math.radians(5), math.degrees(swing)
