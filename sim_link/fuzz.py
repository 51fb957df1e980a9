"""Property-based fuzzing (hypothesis) of the plant's MAVLink endpoint with random, corrupted
and well-formed-but-hostile frames, on both links of a vehicle.

The properties: no datagram makes the endpoint raise (a *crash*); every setpoint that reaches
the controller is usable (finite where used: ``nonfinite_setpoints_sent``); the plant's state
stays finite whatever arrives. Datagrams go through the endpoint's own datagram handler (the
code ``receive`` runs for each datagram read from its UDP socket), so millions fit in minutes.

``python -m sim_link.fuzz --cases N --json`` runs it at scale (``loadlift bench fuzz`` does);
the tests run a small share.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.px4 import Px4Autopilot
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.mavlink_endpoint import Home, VehicleEndpoint
from sim_link.physics import REFERENCE_SLUNG_LOAD, hummingbird

U8 = st.integers(0, 255)
U16 = st.integers(0, 65535)
TARGET = st.sampled_from([1, 1, 1, 0, 2, 255])
MASKS = st.one_of(
    st.integers(0, 65535),
    st.sampled_from([0b110111111000, 0b110111000111, 0b110000000000, 0b111111111111, 0, 7, 64]),
)
COMMANDS = st.one_of(
    st.integers(0, 65535),
    st.sampled_from(
        [
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            mavlink.MAV_CMD_NAV_TAKEOFF,
            mavlink.MAV_CMD_NAV_LAND,
            mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_INJECT_FAILURE,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ]
    ),
)


_SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, 1.0, 3.4e38, -3.4e38, 1e-45], dtype=np.float32)


def _values(draw: st.DrawFn, n: int) -> list[float]:
    """``n`` float32 field values from one drawn seed: mostly plausible, some huge, some
    special (NaN, inf); drawing each with hypothesis would cost more than the endpoint."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = rng.integers(0, 10, n)
    values = np.where(
        kind < 6,
        rng.uniform(-10.0, 10.0, n),
        np.where(kind < 8, rng.standard_cauchy(n) * 1e3, _SPECIAL[rng.integers(0, 8, n)]),
    ).astype(np.float32)
    if draw(st.booleans()):  # everything finite and small: the well-formed case
        values = rng.uniform(-5.0, 5.0, n).astype(np.float32)
    return [float(v) for v in values]


@st.composite
def messages(draw: st.DrawFn) -> mavlink.MAVLink_message:
    which = draw(st.integers(0, 10))
    if which <= 3:
        return mavlink.MAVLink_set_position_target_local_ned_message(
            draw(st.integers(0, 2**32 - 1)),
            draw(TARGET),
            draw(U8),
            draw(st.sampled_from([1, 8, 0, 7, 255])),
            draw(MASKS),
            *_values(draw, 11),
        )
    if which <= 5:
        return mavlink.MAVLink_set_attitude_target_message(
            draw(st.integers(0, 2**32 - 1)),
            draw(TARGET),
            draw(U8),
            draw(st.one_of(U8, st.sampled_from([7, 128, 64, 32, 0]))),
            *_attitude_values(draw),
        )
    if which <= 7:
        return mavlink.MAVLink_command_long_message(
            draw(TARGET), draw(st.sampled_from([1, 0, 190])), draw(COMMANDS), draw(U8),
            *_values(draw, 7),
        )  # fmt: skip
    if which == 8:
        return mavlink.MAVLink_command_int_message(
            draw(TARGET), draw(st.sampled_from([1, 0])), draw(U8), draw(COMMANDS), draw(U8),
            draw(U8), *_values(draw, 4),
            draw(st.integers(-(2**31), 2**31 - 1)), draw(st.integers(-(2**31), 2**31 - 1)),
            _values(draw, 1)[0],
        )  # fmt: skip
    if which == 9:
        name = draw(
            st.one_of(
                st.sampled_from([b"COM_OF_LOSS_T", b"SYS_FAILURE_EN", b"MIS_TAKEOFF_ALT"]),
                st.binary(max_size=16),
            )
        )
        return mavlink.MAVLink_param_set_message(draw(TARGET), 1, name, _values(draw, 1)[0], 9)
    return draw(
        st.sampled_from(
            [
                mavlink.MAVLink_param_request_list_message(1, 1),
                mavlink.MAVLink_param_request_read_message(1, 1, b"", 3),
                mavlink.MAVLink_param_request_read_message(1, 1, b"", 9999),
                mavlink.MAVLink_timesync_message(0, 123),
                mavlink.MAVLink_ping_message(1, 2, 0, 0),
                mavlink.MAVLink_mission_request_list_message(1, 1, 0),
                mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
            ]
        )
    )


@st.composite
def datagrams(draw: st.DrawFn) -> bytes:
    """One UDP datagram: random bytes, or 1-3 frames, each possibly corrupted or cut."""
    if draw(st.integers(0, 5)) == 0:
        return draw(st.binary(max_size=300))
    encoder = mavlink.MAVLink(None, draw(st.sampled_from([245, 250, 1])), 190)
    out = bytearray()
    for _ in range(draw(st.integers(1, 3))):
        frame = bytearray(draw(messages()).pack(encoder))
        damage = draw(st.integers(0, 4))
        if damage == 1:  # one flipped bit (caught by the CRC, unless it hits padding)
            bit = draw(st.integers(0, 8 * len(frame) - 1))
            frame[bit // 8] ^= 1 << (bit % 8)
        elif damage == 2:  # truncated
            del frame[draw(st.integers(1, len(frame) - 1)) :]
        elif damage == 3:  # garbage in front
            frame[0:0] = draw(st.binary(min_size=1, max_size=6))
        out += frame
    return bytes(out)


def _attitude_values(draw: st.DrawFn) -> tuple[list[float], float, float, float, float]:
    values = _values(draw, 8)
    if draw(st.booleans()):  # a unit quaternion and a thrust in range, as MAVSDK sends
        q = np.array(values[:4], dtype=float)
        norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
        values[:4] = (q / norm).tolist() if norm > 1e-6 else [1.0, 0.0, 0.0, 0.0]
        values[7] = abs(values[7]) % 1.0 if math.isfinite(values[7]) else 0.5
    return values[:4], values[4], values[5], values[6], values[7]


@dataclass
class PlantFuzzCounts:
    cases: int = 0
    crashes: int = 0
    nonfinite_setpoints_sent: int = 0
    setpoints_accepted: int = 0
    nonfinite_plant_states: int = 0
    bad_packets: int = 0
    rejected_setpoints: int = 0
    crash_examples: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in vars(self).items()}


def _usable(sp: np.ndarray) -> bool:
    """A setpoint the controller can fly: what it uses is finite (NaN = not controlled only
    where PX4 allows it), the mode is one the offboard link may send."""
    mode = int(sp[ctl.SP_MODE])
    if mode == ctl.SetpointMode.TRAJECTORY:
        used = sp[ctl.SP_POS : ctl.SP_YAW_RATE + 1]
        return bool(
            np.all(~np.isinf(used)) and np.any(np.isfinite(sp[ctl.SP_POS : ctl.SP_ACC + 3]))
        )
    if mode == ctl.SetpointMode.ATTITUDE:
        q = sp[ctl.SP_QUAT : ctl.SP_QUAT + 4]
        return bool(
            np.all(np.isfinite(q))
            and abs(float(np.linalg.norm(q)) - 1.0) < 1e-6
            and 0.0 <= sp[ctl.SP_THRUST] <= 1.0
        )
    if mode == ctl.SetpointMode.RATES:
        rates = sp[ctl.SP_RATES : ctl.SP_RATES + 3]
        return bool(np.all(np.isfinite(rates)) and 0.0 <= sp[ctl.SP_THRUST] <= 1.0)
    return False


class EndpointFuzzer:
    """One simulated vehicle behind a real endpoint; hostile datagrams on both links."""

    def __init__(self, *, derandomize: bool = False) -> None:
        self.derandomize = derandomize  # tests: the same cases every run
        self.counts = PlantFuzzCounts()
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        self.sink_address = self.sink.getsockname()
        ports = _free_udp_ports(3)
        vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
        vehicle.reset((0.0, 0.0, 0.0))
        self.autopilot = Px4Autopilot(vehicle)
        self.endpoint = VehicleEndpoint(
            0,
            self.autopilot,
            Home(),
            bind_host="127.0.0.1",
            offboard_local_port=ports[0],
            offboard_remote_port=self.sink_address[1],
            gcs_local_port=ports[1],
            gcs_remote_port=self.sink_address[1],
        )
        self.t_s = 0.0
        original = self.autopilot.offboard_setpoint

        def checked(setpoint: np.ndarray, t_s: float) -> None:
            # A spy on the one door setpoints take into the controller.
            self.counts.setpoints_accepted += 1
            if not _usable(setpoint):
                self.counts.nonfinite_setpoints_sent += 1
            original(setpoint, t_s)

        self.autopilot.offboard_setpoint = checked  # type: ignore[method-assign]

    def close(self) -> None:
        self.endpoint.close()
        self.sink.close()

    def feed(self, data: bytes, link_index: int) -> None:
        self.counts.cases += 1
        link = self.endpoint.links[link_index]
        try:
            self.endpoint._handle_datagram(link, data, self.sink_address, self.t_s)
        except Exception as error:
            self.counts.crashes += 1
            if len(self.counts.crash_examples) < 5:
                tail = "".join(traceback.format_exception(error)[-3:])
                self.counts.crash_examples.append(f"{error!r} on {data!r:.300}\n{tail}")
        if self.counts.cases % 8 == 0:
            self._step()

    def _step(self) -> None:
        """Let the plant fly a tick with whatever got through; drain what it sent."""
        try:
            self.autopilot.update(self.t_s)
            self.autopilot.vehicle.advance(4)
            self.t_s += 0.004
            self.endpoint.publish(self.t_s)
        except Exception as error:
            self.counts.crashes += 1
            if len(self.counts.crash_examples) < 5:
                self.counts.crash_examples.append(f"plant step: {error!r}")
        if not np.all(np.isfinite(self.autopilot.vehicle.state_vector)):
            self.counts.nonfinite_plant_states += 1
            self.autopilot.vehicle.reset((0.0, 0.0, 0.0))
        while True:
            try:
                self.sink.recv(65535)
            except OSError:
                break

    def run(self, cases: int) -> PlantFuzzCounts:
        @settings(
            max_examples=cases,
            deadline=None,
            database=None,
            phases=[Phase.generate],
            suppress_health_check=list(HealthCheck),
            derandomize=self.derandomize,
        )
        @given(datagrams(), st.integers(0, 1))
        def property_(data: bytes, link_index: int) -> None:
            self.feed(data, link_index)

        with np.errstate(all="ignore"):
            property_()
        for link in self.endpoint.links:
            self.counts.bad_packets += link.stats.bad_packets
            self.counts.rejected_setpoints += link.stats.rejected_setpoints
        return self.counts


def _free_udp_ports(count: int) -> list[int]:
    sockets = []
    try:
        for _ in range(count):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sockets.append(sock)
        return [int(s.getsockname()[1]) for s in sockets]
    finally:
        for sock in sockets:
            sock.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_link.fuzz",
        description="Fuzz the plant's MAVLink endpoint with random and corrupted frames.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--cases", type=int, default=10_000, help="datagrams to send")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.cases < 1:
        print("sim_link.fuzz: --cases must be >= 1", file=sys.stderr)
        return 2
    start = time.perf_counter()
    fuzzer = EndpointFuzzer()
    try:
        counts = fuzzer.run(args.cases)
    finally:
        fuzzer.close()
    result = counts.as_dict() | {"wall_s": round(time.perf_counter() - start, 2)}
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
