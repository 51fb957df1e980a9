"""Fault injection in ``python -m sim_link`` over real UDP: link faults on the offboard link
(live through the fault port and scheduled with --fault), MAV_CMD_INJECT_FAILURE as PX4
handles it, and the event log the launcher's fault summary is built from."""

from __future__ import annotations

import json
import math
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import SimLinkProcess, free_udp_port_block, wait_until
from tests.integration.conftest import Mav, MavClient

pytestmark = pytest.mark.integration


def _from_autopilot(m: Any) -> bool:
    return m.get_srcSystem() == 1 and m.get_srcComponent() == 1


def _count(client: MavClient, kind: str, window_s: float) -> int:
    t0 = client.now()
    # A count over a window of time: nothing to await but the window's end.
    time.sleep(window_s)
    return len(client.select(kind, _from_autopilot, since=t0, until=t0 + window_s))


def _send_fault(port: int, spec: str) -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.sendto(spec.encode(), ("127.0.0.1", port))
        return sock.recv(4096).decode()


def _round_trip_s(client: MavClient, mavlink: Any) -> float:
    t = client.now()
    ack = client.command_long(
        mavlink.MAV_CMD_REQUEST_MESSAGE, [mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION], timeout_s=2
    )
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    return float(client.select("COMMAND_ACK", since=t)[0].t - t)


@pytest.mark.timeout(90)
def test_live_link_faults_loss_latency_and_clear(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
    tmp_path: Path,
) -> None:
    mavlink = mav.dialect
    port = free_udp_port_block(1)
    events = tmp_path / "events.jsonl"
    sim = sim_factory("--fault-port", str(port), "--events", str(events))
    offboard = mav_client_factory(sim.ports.offboard_remote(0), sim.ports.offboard_local(0))
    gcs = mav_client_factory(sim.ports.gcs_port, sim.ports.gcs_local(0))
    offboard.heartbeat(timeout_s=10.0, since=-math.inf)
    gcs.heartbeat(timeout_s=10.0, since=-math.inf)

    clean = _count(offboard, "ATTITUDE", 2.0)  # 100 Hz on the offboard link
    clean_gcs = _count(gcs, "ATTITUDE", 2.0)  # 20 Hz on the ground-control link
    clean_rtt = _round_trip_s(offboard, mavlink)
    assert clean > 150 and clean_gcs > 30 and clean_rtt < 0.05

    assert _send_fault(port, "link:vehicle=1,loss=50,seed=7") == "ok"
    lossy = _count(offboard, "ATTITUDE", 2.0)
    # Each ATTITUDE is its own datagram: half get through (+-4 sigma of a binomial of ~200).
    assert abs(lossy / clean - 0.5) < 4 * math.sqrt(0.25 / clean) + 0.05
    assert _count(gcs, "ATTITUDE", 2.0) >= 0.9 * clean_gcs  # the GCS link is not touched

    assert _send_fault(port, "link:vehicle=1,latency_ms=100,jitter_ms=10") == "ok"
    rtt = _round_trip_s(offboard, mavlink)
    assert 0.18 <= rtt <= 0.3  # 100 +- 10 ms each way, plus the tick

    assert _send_fault(port, "link:vehicle=1") == "ok"  # all zero: clean again
    assert _round_trip_s(offboard, mavlink) < 0.05
    reply = _send_fault(port, "link:vehicle=1,loss=150")
    assert reply.startswith("error:") and "loss must be in [0, 100]" in reply
    assert _send_fault(port, "link:vehicle=3").startswith("error:")  # one vehicle only
    assert _send_fault(port, "kill:groundstation").startswith("error:")

    stats = sim.final_stats()
    link = stats["faults"]["link"][1]
    assert link["dropped"] > 50 and link["delayed"] > 50
    lines = [json.loads(line) for line in events.read_text().splitlines()]
    faults = [e for e in lines if e["event"] == "fault"]
    assert [e["spec"] for e in faults] == [
        "link:vehicle=1,loss=50,seed=7",
        "link:vehicle=1,latency_ms=100,jitter_ms=10",
        "link:vehicle=1",
    ]
    assert any(e["event"] == "pose" for e in lines) and lines[-1]["event"] == "stop"


@pytest.mark.timeout(60)
def test_scheduled_link_fault_applies_at_its_simulated_time(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    tmp_path: Path,
) -> None:
    events = tmp_path / "events.jsonl"
    sim = sim_factory("--fault", "link:vehicle=1,loss=100@t=1.5", "--events", str(events))
    offboard = mav_client_factory(sim.ports.offboard_remote(0), sim.ports.offboard_local(0))
    offboard.heartbeat(timeout_s=10.0, since=-math.inf)
    # The sim logs the fault as it applies it; what it sent before has arrived 0.1 s later.
    assert wait_until(lambda: events.exists() and '"fault"' in events.read_text(), 10.0)
    time.sleep(0.1)
    assert _count(offboard, "ATTITUDE", 1.0) == 0  # everything lost
    sim.stop()
    fault = next(json.loads(line) for line in events.open() if '"fault"' in line)
    assert fault["t_s"] == pytest.approx(1.5, abs=0.01)


@pytest.mark.timeout(90)
def test_inject_failure_motor_off_as_px4(sim: SimLinkProcess, gcs: MavClient, mav: Mav) -> None:
    mavlink = mav.dialect
    motor_off = [mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 1]
    ack = gcs.command_long(mavlink.MAV_CMD_INJECT_FAILURE, motor_off)
    assert ack.result == mavlink.MAV_RESULT_DENIED  # SYS_FAILURE_EN is 0, as in PX4
    assert gcs.param_set("SYS_FAILURE_EN", 1).param_value == 1
    sensor_gps = [mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OFF, 0]
    ack = gcs.command_long(mavlink.MAV_CMD_INJECT_FAILURE, sensor_gps)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED

    assert gcs.param_set("MIS_TAKEOFF_ALT", 3.0).param_value == pytest.approx(3.0)
    assert gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1]).result == 0
    t = gcs.now()
    assert gcs.command_long(mavlink.MAV_CMD_NAV_TAKEOFF).result == 0
    # The plant boots in AUTO_LOITER: a heartbeat sent before it took the command says LOITER
    # too, and the motor then failed just above the ground (seen once: no fall to 1 m/s). The
    # take-off first, then the loiter it ends in, 3 m up.
    climbing = gcs.wait_mode(mav.AUTO_TAKEOFF, 2.0, since=t)
    gcs.wait_mode(mav.AUTO_LOITER, 10.0, since=climbing.t)
    t = gcs.now()
    ack = gcs.command_long(mavlink.MAV_CMD_INJECT_FAILURE, motor_off)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_statustext("Failure injected: motor 1 off", since=t)
    # A quadrotor cannot hold attitude on three motors: it tumbles and falls (in-process the
    # plant tilts past 0.5 rad 0.18 s after the failure and falls at 1 m/s 0.2 s after it).
    # Timed on the plant's own clock (time_boot_ms), which a busy machine cannot stretch: the
    # first position sent after the ACK is no earlier than the failure.
    after = gcs.wait("LOCAL_POSITION_NED", timeout_s=3.0, since=t).msg.time_boot_ms
    fall = gcs.wait("LOCAL_POSITION_NED", lambda m: m.vz > 1.0, timeout_s=10.0, since=t)
    assert (fall.msg.time_boot_ms - after) / 1000.0 < 0.6
    tilted = gcs.wait(
        "ATTITUDE", lambda m: max(abs(m.roll), abs(m.pitch)) > 0.5, timeout_s=10.0, since=t
    )
    assert (tilted.msg.time_boot_ms - after) / 1000.0 < 0.6
