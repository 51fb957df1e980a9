"""``vehicle.autopilot.AutopilotLink`` against a real ``python -m sim_link`` process through the
real MAVSDK: a full flight with the load message, discovery failure, and a link loss followed
by MAVSDK's reconnection (offboard must not resume by itself).

Every sim_link started here (``tests.helpers.SimLinkProcess``) is ended at teardown: SIGINT,
wait, then SIGKILL of its process group. pytest-asyncio is not used: each test runs its
scenario with ``asyncio.run``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Coroutine, Iterator
from typing import Any

import pytest

CABLE_LENGTH_M = 0.6  # sim_link's default slung load (docs/conventions.md reference scenario)
HOVER_ALTITUDE_M = 1.5
TARGET_NED_M = (1.0, 0.0, -HOVER_ALTITUDE_M)

pytest.importorskip("mavsdk")

from tests.helpers import (  # noqa: E402
    SimLinkProcess,
    SimPorts,
    free_udp_port_block,
    udp_port_free,
    wait_until_async,
)
from vehicle import autopilot as ap  # noqa: E402
from vehicle.autopilot import AutopilotError, AutopilotLink  # noqa: E402

# --- helpers -----------------------------------------------------------------------------------


@pytest.fixture
def sims() -> Iterator[Callable[..., SimLinkProcess]]:
    """``start(ports, *sim_link_args)`` -> a started one-vehicle SimLinkProcess on ``ports``
    (the same ports again for a restart); all are stopped at teardown."""
    started: list[SimLinkProcess] = []

    def start(ports: SimPorts, *extra_args: str) -> SimLinkProcess:
        sim = SimLinkProcess(extra_args, ports=ports)
        started.append(sim)
        sim.wait_for_start()
        return sim

    yield start
    for sim in started:
        sim.stop()


def run(coro: Coroutine[Any, Any, Any], timeout_s: float) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


def url(port: int) -> str:
    return f"udpin://127.0.0.1:{port}"


def distance(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.dist(a, b)


async def take_off(link: AutopilotLink, *, check_refusals: bool = False) -> None:
    await link.wait_healthy(20.0)
    if check_refusals:
        with pytest.raises(AutopilotError, match="takeoff rejected by the autopilot: COMMAND_"):
            await link.takeoff(HOVER_ALTITUDE_M)  # disarmed
    await link.arm()
    await link.takeoff(HOVER_ALTITUDE_M)
    await wait_until_async(
        lambda: (
            link.state.flight_mode_name == "HOLD"
            and abs(link.state.position_ned_m[2] + HOVER_ALTITUDE_M) < 0.1
            and link.state.in_air
        ),
        20.0,
        "the take-off to 1.5 m to complete (HOLD)",
    )


async def at_rest(
    link: AutopilotLink, samples: int = 25, speed_m_s: float = 0.05, timeout_s: float = 10.0
) -> None:
    """Until ``samples`` consecutive position samples from now on (0.5 s at 50 Hz) are all
    slower than ``speed_m_s``."""
    run, last = 0, link.state.position_received_monotonic_s

    def rested() -> bool:
        nonlocal run, last
        if link.state.position_received_monotonic_s != last:
            last = link.state.position_received_monotonic_s
            slow = math.hypot(*link.state.velocity_ned_m_s) < speed_m_s
            run = run + 1 if slow else 0
        return run >= samples

    await wait_until_async(rested, timeout_s, "the vehicle at rest", poll_s=0.005)


async def stream_smooth_move(
    link: AutopilotLink, start: tuple[float, ...], goal: tuple[float, ...], duration_s: float
) -> None:
    """50 Hz setpoints: a cubic from ``start`` to ``goal`` in 2.5 s, then ``goal``."""
    move_s = 2.5
    t0 = time.monotonic()
    next_t = t0
    while (t := time.monotonic() - t0) < duration_s:
        u = min(t / move_s, 1.0)
        s = 3 * u**2 - 2 * u**3
        ds = (6 * u - 6 * u**2) / move_s
        dds = (6 - 12 * u) / move_s**2 if u < 1.0 else 0.0
        delta = [g - s0 for g, s0 in zip(goal, start, strict=True)]
        await link.send_trajectory_setpoint(
            [s0 + s * d for s0, d in zip(start, delta, strict=True)],
            [ds * d for d in delta],
            [dds * d for d in delta],
            0.0,
        )
        next_t += 0.02
        await asyncio.sleep(max(0.0, next_t - time.monotonic()))


def check_hanging_load(link: AutopilotLink) -> None:
    load = link.state.load
    assert load is not None, "no load message received"
    assert load.taut
    assert all(math.isfinite(a) for a in (*load.angles_rad, *load.rates_rad_s))
    assert all(abs(a) < 0.2 for a in load.angles_rad)
    assert time.monotonic() - load.received_monotonic_s < 0.2
    relative = [
        lp - vp for lp, vp in zip(load.position_ned_m, link.state.position_ned_m, strict=True)
    ]
    assert math.hypot(*relative) == pytest.approx(CABLE_LENGTH_M, abs=0.05)
    assert relative[2] == pytest.approx(CABLE_LENGTH_M, abs=0.05)  # below the vehicle
    # The position sample is stamped with the load message's Unix time (it is fresh).
    assert abs(time.time() - link.state.position_sample_unix_s) < 0.2
    assert abs(load.sample_unix_s - link.state.position_sample_unix_s) < 0.1


# --- tests -------------------------------------------------------------------------------------


def test_load_message_contract_matches_sim_link() -> None:
    from sim_link import mavlink_endpoint as endpoint

    assert ap.LOAD_FIELDS == endpoint.LOAD_FIELDS
    assert ap.LOAD_COMPONENT_ID == endpoint.LOAD_COMPONENT_ID
    assert ap.LOAD_ARRAY_NAME.encode() == endpoint.LOAD_ARRAY_NAME


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_flight_with_load(sims: Callable[..., SimLinkProcess]) -> None:
    sim = sims(SimPorts.allocate(1))

    async def scenario() -> dict[str, Any]:
        async with AutopilotLink(
            url(sim.ports.offboard_remote()), discovery_timeout_s=20.0
        ) as link:
            assert link.state.connected
            await take_off(link, check_refusals=True)
            with pytest.raises(AutopilotError, match="disarm rejected by the autopilot: COMMAND_"):
                await link.disarm()  # in the air
            # The take-off has ended (the landed state moved on) and the vehicle is at rest.
            await wait_until_async(
                lambda: link.state.landed_state_name != "TAKING_OFF", 10.0, "the landed state"
            )
            await at_rest(link)
            check_hanging_load(link)
            assert link.state.armed and link.state.landed_state_name == "IN_AIR"
            assert 0.0 < link.state.battery_remaining <= 1.0
            assert link.state.battery_voltage_v > 5.0
            assert all(math.isfinite(q) for q in link.state.quaternion_wxyz)
            assert all(math.isfinite(w) for w in link.state.rates_frd_rad_s)

            hover = link.state.position_ned_m
            await link.start_offboard(hover, 0.0)
            assert link.offboard_active
            with pytest.raises(ValueError, match="position_ned_m must be finite"):
                await link.send_trajectory_setpoint((math.nan, 0, -1), (0, 0, 0), (0, 0, 0), 0.0)
            with pytest.raises(ValueError, match="thrust"):
                await link.send_attitude_setpoint(0.0, 0.0, 0.0, 1.5)
            assert link.state.setpoints_rejected == 2
            # 50 Hz setpoints, timed: they must be cheap.
            t0 = time.perf_counter()
            await stream_smooth_move(link, hover, TARGET_NED_M, 4.0)
            streaming_s = time.perf_counter() - t0
            assert link.state.flight_mode_name == "OFFBOARD"
            assert link.offboard_active
            assert distance(link.state.position_ned_m, TARGET_NED_M) < 0.3
            assert time.monotonic() - link.state.position_received_monotonic_s < 0.1
            check_hanging_load(link)

            await link.stop_offboard()
            assert not link.offboard_active
            await wait_until_async(lambda: link.state.flight_mode_name == "HOLD", 3.0, "HOLD")
            # Outside OFFBOARD a setpoint only keeps the signal alive; it must be accepted.
            await link.send_attitude_setpoint(0.0, 0.0, 0.0, 0.5)
            await link.land()
            await wait_until_async(lambda: not link.state.armed, 25.0, "disarm after landing")
            assert not link.state.in_air
            assert link.state.position_ned_m[2] > -0.1
            return {"streaming_s": streaming_s, "messages": link.state.messages_received}

    result = run(scenario(), 120.0)
    assert result["streaming_s"] < 4.5
    assert result["messages"] > 500
    stats = sim.final_stats()
    counters = stats["vehicles"][0]["counters"]
    assert counters["offboard_setpoints"] >= 150  # ours at 50 Hz for 4 s, plus MAVSDK's
    assert counters["offboard_rejected"] == 0


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_no_autopilot_raises_within_discovery_timeout() -> None:
    port = free_udp_port_block(1)
    timeout_s = 1.5

    async def scenario() -> tuple[float, str]:
        start = time.monotonic()
        with pytest.raises(AutopilotError) as error:
            async with AutopilotLink(url(port), discovery_timeout_s=timeout_s):
                pass
        return time.monotonic() - start, str(error.value)

    elapsed, message = run(scenario(), 30.0)
    assert elapsed < timeout_s + 1.5
    assert url(port) in message
    assert "no autopilot" in message
    # MAVSDK let go of the port.
    assert udp_port_free(port)


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_link_loss_and_reconnect_without_resuming_offboard(
    sims: Callable[..., SimLinkProcess],
) -> None:
    ports = SimPorts.allocate(1)
    first = sims(ports)

    async def scenario() -> dict[str, Any]:
        async with AutopilotLink(
            url(first.ports.offboard_remote()), discovery_timeout_s=20.0
        ) as link:
            await take_off(link)
            await link.start_offboard(link.state.position_ned_m, 0.0)
            refused: list[str] = []
            streamed = [0]

            async def offboard_loop() -> None:
                # As the vehicle's loop does: stream while offboard is active.
                while link.offboard_active:
                    try:
                        await link.send_trajectory_setpoint(
                            (0.0, 0.0, -HOVER_ALTITUDE_M), (0, 0, 0), (0, 0, 0), 0.0
                        )
                    except AutopilotError as error:
                        refused.append(str(error))
                    streamed[0] += 1
                    await asyncio.sleep(0.02)

            loop_task = asyncio.create_task(offboard_loop())
            await wait_until_async(
                lambda: link.state.flight_mode_name == "OFFBOARD", 3.0, "OFFBOARD"
            )
            in_offboard = streamed[0]  # then streaming in OFFBOARD, as the vehicle's loop does
            await wait_until_async(lambda: streamed[0] >= in_offboard + 25, 3.0, "25 setpoints")

            killed_at = time.monotonic()
            await asyncio.to_thread(first.kill)
            await wait_until_async(
                lambda: not link.state.connected, 6.0, "state.connected to become False"
            )
            lost_after_s = time.monotonic() - killed_at
            assert not link.offboard_active
            await asyncio.wait_for(loop_task, 1.0)  # the loop saw offboard end
            assert not await link.wait_connected(0.1)
            with pytest.raises(AutopilotError, match="no link"):
                await link.send_trajectory_setpoint((0, 0, -1), (0, 0, 0), (0, 0, 0), 0.0)

            second = await asyncio.to_thread(sims, ports)  # same ports
            assert await link.wait_connected(15.0)
            reconnected_at = time.monotonic()
            # Telemetry flows again from the new (landed, disarmed) vehicle; no offboard.
            await wait_until_async(
                lambda: (
                    link.state.position_received_monotonic_s > reconnected_at
                    and link.state.flight_mode_name != "OFFBOARD"
                    and not link.state.armed
                ),
                5.0,
                "fresh telemetry from the restarted sim",
            )
            modes = set()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                modes.add(link.state.flight_mode_name)
                assert not link.offboard_active
                await asyncio.sleep(0.05)
            assert "OFFBOARD" not in modes
            assert link.state.position_ned_m[2] > -0.1  # a new vehicle, on the ground
            return {"lost_after_s": lost_after_s, "second": second, "refused": refused}

    result = run(scenario(), 150.0)
    assert result["lost_after_s"] < 4.5
    # MAVSDK's own 20 Hz re-streaming was stopped at the loss: nothing reached the new sim.
    counters = result["second"].final_stats()["vehicles"][0]["counters"]
    assert counters["offboard_setpoints"] == 0


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_link_latency_is_measured_with_timesync(sims: Callable[..., SimLinkProcess]) -> None:
    """Half the TIMESYNC round trip: ~0 on loopback, the injected 40 ms with a link fault that
    delays every datagram of the offboard link both ways (sim_link's clock, not ours)."""
    clean = sims(SimPorts.allocate(1))
    slow = sims(SimPorts.allocate(1), "--fault", "link:vehicle=1,latency_ms=40")

    async def measure(sim: SimLinkProcess) -> tuple[float, int]:
        async with AutopilotLink(
            f"udpin://0.0.0.0:{sim.ports.offboard_remote()}", discovery_timeout_s=60.0
        ) as link:
            deadline = time.monotonic() + 15.0
            while link.latency.answered < 10 and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            return link.state.link_latency_s, link.latency.answered

    latency, answered = run(measure(clean), 60.0)
    assert answered >= 10 and 0.0 <= latency < 0.01, (latency, answered)
    latency, answered = run(measure(slow), 60.0)
    assert answered >= 10 and latency == pytest.approx(0.040, abs=0.008), (latency, answered)
