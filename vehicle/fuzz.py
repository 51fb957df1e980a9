"""Property-based fuzzing (hypothesis) of the vehicle's input edge: every Zenoh message decoder,
the command decoder with the trajectory validator behind it, and the setpoint path (sample,
clamp, attitude outer loop) that ends at the autopilot.

The properties: a decoder returns a valid message or raises ``MessageError`` (a *crash* is
any other exception); a trajectory the validator accepts samples to finite setpoints within the
limits everywhere, before its start and after its end included; ``clamp_setpoint`` and
``attitude_setpoint`` never hand back a non-finite number (``nonfinite_setpoints_sent``).

``python -m vehicle.fuzz --cases N --json`` runs them at scale (``loadlift bench fuzz`` does,
next to sim_link's MAVLink fuzzing); the tests run a small share.
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    CommandReply,
    Heartbeat,
    Limits,
    MessageError,
    MessageType,
    Status,
    Telemetry,
    Trajectory,
    VehicleMode,
    message_type,
    trajectory_from_json,
)
from vehicle.safety import AttitudeGains, Setpoint, attitude_setpoint, clamp_setpoint
from vehicle.safety import validate_trajectory as validate

LIMITS = Limits()
DECODERS: dict[str, Callable[[bytes], object]] = {
    "message_type": message_type,
    "telemetry": Telemetry.decode,
    "status": Status.decode,
    "heartbeat": Heartbeat.decode,
    "reply": CommandReply.decode,
    "command": Command.decode,
}


@dataclass
class FuzzCounts:
    cases: int = 0
    crashes: int = 0
    rejected: int = 0
    accepted: int = 0
    nonfinite_setpoints_sent: int = 0
    setpoints_checked: int = 0
    per_target: dict[str, int] = field(default_factory=dict)
    crash_examples: list[str] = field(default_factory=list)

    def crash(self, target: str, data: object, error: BaseException) -> None:
        self.crashes += 1
        if len(self.crash_examples) < 5:
            tb = "".join(traceback.format_exception(error)[-3:])
            self.crash_examples.append(f"{target}: {error!r} on {data!r:.300}\n{tb}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "cases": self.cases,
            "crashes": self.crashes,
            "nonfinite_setpoints_sent": self.nonfinite_setpoints_sent,
            "rejected": self.rejected,
            "accepted": self.accepted,
            "setpoints_checked": self.setpoints_checked,
            "per_target": dict(self.per_target),
            "crash_examples": list(self.crash_examples),
        }


# --- strategies ------------------------------------------------------------------------------

ADVERSARIAL_FLOATS = st.one_of(
    st.floats(),  # NaN and +-inf included
    st.floats(min_value=-100.0, max_value=100.0),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 1e6, -1e6, 3.0, 5.0, 1e-9]),
)
NUMBERS = st.one_of(ADVERSARIAL_FLOATS, st.integers(min_value=-(2**70), max_value=2**70))
JSON_SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=16))
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5)
    ),
    max_leaves=25,
)
_VALID_ID = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)


def one_in(n: int) -> st.SearchStrategy[bool]:
    """True about once in ``n`` draws (hypothesis biases small integers towards 0, so
    ``integers(0, n - 1) == 0`` would come up far more often)."""
    return st.sampled_from([False] * (n - 1) + [True])


IDS = one_in(10).flatmap(
    lambda odd: st.text(max_size=70) if odd else _VALID_ID  # mostly well-formed ids
)


SPECIAL_VALUES = (math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0)


def _bulk(draw: st.DrawFn, shape: tuple[int, ...], scale: float) -> list[Any]:
    """An array of the given shape: smooth or rough values from a drawn seed (hypothesis
    drawing each element would cost ~20 us apiece), with a few drawn adversarial values."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if draw(st.booleans()):  # smooth, as planners produce
        values = np.cumsum(rng.normal(0.0, 0.05, shape), axis=0) * scale
    else:
        values = rng.uniform(-1.0, 1.0, shape) * scale
    flat = values.reshape(-1)
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2]))):
        if flat.size:
            flat[draw(st.integers(0, flat.size - 1))] = draw(
                st.sampled_from(SPECIAL_VALUES) | ADVERSARIAL_FLOATS
            )
    return values.tolist()


@st.composite
def sampled_trajectory_json(draw: st.DrawFn) -> dict[str, Any]:
    n = draw(st.sampled_from([0, 1])) if draw(one_in(10)) else draw(st.integers(2, 60))
    step = draw(st.sampled_from([0.02, 0.1, 0.25]))
    t = (np.arange(n) * step).tolist()
    if n > 2 and draw(one_in(5)):  # not strictly increasing, or not from 0
        t[draw(st.integers(0, n - 1))] = draw(ADVERSARIAL_FLOATS)
    scale = draw(st.sampled_from([0.0, 0.01, 0.1, 1.0, 1.0, 1.0, 5.0, 50.0, 1e6, 1e300]))
    body: dict[str, Any] = {"kind": "sampled", "id": draw(IDS), "t_s": t}
    position = _bulk(draw, (n, 3), scale)
    if draw(st.booleans()):  # where a vehicle flies: 1.5 m up, inside the geofence
        position = [[row[0], row[1], row[2] - 1.5] for row in position]
    body["position_ned_m"] = position
    for name in ("velocity_ned_m_s", "acceleration_ned_m_s2"):
        if draw(st.booleans()):
            body[name] = _bulk(draw, (n, 3), scale)
    if draw(st.booleans()):
        body["yaw_rad"] = _bulk(draw, (n,), scale)
    if draw(one_in(10)):  # a wrong shape or type somewhere
        body[draw(st.sampled_from(sorted(body)))] = draw(JSON_VALUES)
    return body


@st.composite
def polynomial_trajectory_json(draw: st.DrawFn) -> dict[str, Any]:
    segments = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 0]))  # not biased towards none
    steps = draw(
        st.lists(st.floats(min_value=0.05, max_value=4.0), min_size=segments, max_size=segments)
    )
    if segments and draw(one_in(8)):  # a break that does not increase
        steps[draw(st.integers(0, segments - 1))] = draw(st.floats(-0.5, 0.0))
    breaks = [0.0, *np.cumsum(steps).tolist()]
    axes = draw(st.sampled_from([2, 5])) if draw(one_in(8)) else draw(st.sampled_from([3, 4]))
    degree = draw(st.integers(min_value=0, max_value=17))
    scale = draw(st.sampled_from([0.0, 0.1, 1.0, 10.0, 1e8, 1e300]))
    coefficients = _bulk(draw, (segments, axes, degree + 1), scale)
    if axes >= 3 and degree >= 0 and draw(st.booleans()):  # constant term 1.5 m up
        for segment in coefficients:
            segment[2][0] -= 1.5
    body: dict[str, Any] = {
        "kind": "polynomial",
        "id": draw(IDS),
        "breaks_s": breaks,
        "coefficients": coefficients,
    }
    if draw(one_in(10)):
        body[draw(st.sampled_from(sorted(body)))] = draw(JSON_VALUES)
    return body


def gentle_move_json(rng: np.random.Generator) -> dict[str, Any]:
    """A planner-like sampled move 1.5 m up, with its velocity and acceleration: a smoothstep
    of at most 1 m per axis (0.5 m up or down), short enough for its peak acceleration
    (6 d / T^2) to stay under 1 m/s^2."""
    n = int(rng.integers(10, 61))
    t = np.arange(n) * float(rng.choice([0.1, 0.25]))
    duration = t[-1]
    start = rng.uniform(-0.5, 0.5, 3) + np.array([0.0, 0.0, -1.5])
    move = rng.uniform(-1.0, 1.0, 3) * min(1.0, duration**2 / 8.0)
    move[2] *= 0.5  # 1-2 m up, +-0.5 m: inside the geofence's 0.3 m floor
    u = (t / duration)[:, None]
    return {
        "kind": "sampled",
        "id": f"gentle-{int(rng.integers(1_000_000))}",
        "t_s": t.tolist(),
        "position_ned_m": (start + move * (3.0 * u**2 - 2.0 * u**3)).tolist(),
        "velocity_ned_m_s": (move * (6.0 * u - 6.0 * u**2) / duration).tolist(),
        "acceleration_ned_m_s2": (move * (6.0 - 12.0 * u) / duration**2).tolist(),
    }


TRAJECTORY_JSON = st.one_of(sampled_trajectory_json(), polynomial_trajectory_json())


@st.composite
def command_body(draw: st.DrawFn) -> dict[str, Any]:
    kind = draw(
        st.one_of(st.sampled_from([k.value for k in CommandKind]), JSON_SCALARS),
    )
    body: dict[str, Any] = {"kind": kind}
    if draw(st.booleans()):
        body["altitude_m"] = draw(NUMBERS | JSON_SCALARS)
    if kind == "load_trajectory" or draw(one_in(6)):
        body["trajectory"] = draw(TRAJECTORY_JSON | JSON_VALUES)
    if draw(st.booleans()):
        body["trajectory_id"] = draw(IDS | JSON_SCALARS)
    if draw(st.booleans()):
        body["start_unix_s"] = draw(NUMBERS | JSON_SCALARS)
    if draw(one_in(6)):
        body[draw(st.text(max_size=8))] = draw(JSON_VALUES)
    return body


def _frame_json(kind: MessageType, body: object, version: int = SCHEMA_VERSION) -> bytes:
    text = json.dumps(body, allow_nan=True)  # NaN and Infinity tokens on purpose
    return MAGIC + bytes((version & 0xFF, int(kind) & 0xFF)) + text.encode()


@st.composite
def valid_encodings(draw: st.DrawFn) -> bytes:
    """A well-formed message of any type, with random (also non-finite) field values."""
    which = draw(st.integers(0, 4))
    floats = st.floats()
    if which == 0:
        values = draw(st.lists(floats, min_size=25, max_size=25))
        raw = struct.pack(
            "<BIdd3d3d4d3d2d2d3d3dBBBBBff",
            draw(st.integers(0, 255)),
            draw(st.integers(0, 2**32 - 1)),
            *values,
            draw(st.integers(0, 1)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 1)),
            draw(st.integers(0, 1)),
            *draw(st.lists(st.floats(width=32), min_size=2, max_size=2)),
        )
        return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.TELEMETRY))) + raw
    if which == 1:
        return (
            MAGIC
            + bytes((SCHEMA_VERSION, int(MessageType.HEARTBEAT)))
            + struct.pack("<dQ", draw(floats), draw(st.integers(0, 2**64 - 1)))
        )
    if which == 2:
        body = {
            "vehicle_id": draw(NUMBERS | JSON_SCALARS),
            "mode": draw(st.sampled_from([m.name for m in VehicleMode]) | JSON_SCALARS),
            "reason": draw(JSON_SCALARS),
            "failsafe": draw(JSON_SCALARS),
            "active_trajectory": draw(JSON_SCALARS),
            "loaded_trajectories": draw(JSON_VALUES),
            "counters": draw(JSON_VALUES),
            "autopilot_connected": draw(JSON_SCALARS),
            "autopilot_url": draw(JSON_SCALARS),
        }
        return _frame_json(MessageType.STATUS, body)
    if which == 3:
        body = {"accepted": draw(JSON_SCALARS), "reason": draw(JSON_VALUES), "command": "x"}
        return _frame_json(MessageType.REPLY, body)
    return _frame_json(MessageType.COMMAND, draw(command_body()))


@st.composite
def mutated(draw: st.DrawFn, base: st.SearchStrategy[bytes]) -> bytes:
    data = bytearray(draw(base))
    for _ in range(draw(st.integers(0, 4))):
        operation = draw(st.integers(0, 3))
        if operation == 0 and data:  # flip a bit
            bit = draw(st.integers(0, 8 * len(data) - 1))
            data[bit // 8] ^= 1 << (bit % 8)
        elif operation == 1 and data:  # truncate
            del data[draw(st.integers(0, len(data) - 1)) :]
        elif operation == 2:  # insert bytes
            at = draw(st.integers(0, len(data)))
            data[at:at] = draw(st.binary(max_size=8))
        elif data:  # overwrite a byte
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    return bytes(data)


PAYLOADS = st.one_of(
    st.binary(max_size=300),
    st.binary(max_size=40).map(lambda b: MAGIC + bytes((SCHEMA_VERSION,)) + b),
    valid_encodings(),
    mutated(valid_encodings()),
    st.builds(
        _frame_json,
        st.sampled_from(list(MessageType)),
        JSON_VALUES,
        st.sampled_from(
            [SCHEMA_VERSION, SCHEMA_VERSION, 0, SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, 255]
        ),
    ),
)

SETPOINT_VALUES = st.one_of(
    st.floats(min_value=-1e6, max_value=1e6),
    st.floats(),
    st.sampled_from([1e308, -1e308, 0.0]),
)


# --- the properties ---------------------------------------------------------------------------


class Fuzzer:
    """Runs every property with a budget of cases, counting instead of stopping on a crash."""

    def __init__(self, limits: Limits = LIMITS, *, derandomize: bool = False) -> None:
        self.limits = limits
        self.derandomize = derandomize  # tests: the same cases every run
        self.counts = FuzzCounts()
        self.gains = AttitudeGains()

    def _case(self, target: str) -> None:
        self.counts.cases += 1
        self.counts.per_target[target] = self.counts.per_target.get(target, 0) + 1

    def decode_payload(self, data: bytes) -> None:
        """Every decoder on one payload: a message or MessageError, nothing else."""
        for name, decode in DECODERS.items():
            self._case(f"decode.{name}")
            try:
                message = decode(data)
            except MessageError:
                self.counts.rejected += 1
                continue
            except Exception as error:
                self.counts.crash(f"decode.{name}", data, error)
                continue
            self.counts.accepted += 1
            if isinstance(message, Command) and message.trajectory is not None:
                self._check_trajectory(message.trajectory, data)

    def trajectory_body(self, body: object) -> None:
        self._case("trajectory")
        try:
            trajectory = trajectory_from_json(body)
        except MessageError:
            self.counts.rejected += 1
            return
        except Exception as error:
            self.counts.crash("trajectory_from_json", body, error)
            return
        self._check_trajectory(trajectory, body)

    def _check_trajectory(self, trajectory: Trajectory, source: object) -> None:
        """The validator, and behind an acceptance the setpoints the vehicle would send."""
        try:
            validate(trajectory, self.limits)
        except MessageError:
            self.counts.rejected += 1
            return
        except Exception as error:
            self.counts.crash("validate_trajectory", source, error)
            return
        self.counts.accepted += 1
        self.counts.per_target["trajectory.accepted"] = (
            self.counts.per_target.get("trajectory.accepted", 0) + 1
        )
        duration = trajectory.duration_s
        for t in np.linspace(-1.0, duration + 1.0, 25):
            sample = trajectory.sample(float(t))
            setpoint = Setpoint(
                sample.position_ned_m,
                sample.velocity_ned_m_s,
                sample.acceleration_ned_m_s2,
                sample.yaw_rad,
            )
            self._check_setpoint(setpoint, source, accepted_trajectory=True)

    def _check_setpoint(
        self, setpoint: Setpoint, source: object, accepted_trajectory: bool = False
    ) -> None:
        """What the offboard loop does with a setpoint: clamp it, and in attitude mode run the
        outer loop; whatever comes out goes to the autopilot, so it must be finite."""
        self.counts.setpoints_checked += 1
        try:
            clamped, _ = clamp_setpoint(setpoint, self.limits)
        except ValueError:
            if accepted_trajectory:  # an accepted trajectory must never need this rejection
                self.counts.nonfinite_setpoints_sent += 1
            else:
                self.counts.rejected += 1
            return
        except Exception as error:
            self.counts.crash("clamp_setpoint", source, error)
            return
        values = np.concatenate(
            [
                clamped.position_ned_m,
                clamped.velocity_ned_m_s,
                clamped.acceleration_ned_m_s2,
                [clamped.yaw_rad],
            ]
        )
        if not np.all(np.isfinite(values)):
            self.counts.nonfinite_setpoints_sent += 1
            return
        state_position = clamped.position_ned_m + np.array([0.5, -0.5, 0.2])
        try:
            roll, pitch, yaw, thrust = attitude_setpoint(
                clamped, state_position, np.zeros(3), self.gains, self.limits
            )
        except Exception as error:
            self.counts.crash("attitude_setpoint", source, error)
            return
        attitude = (roll, pitch, yaw, thrust)
        tilt_ok = max(abs(roll), abs(pitch)) <= self.limits.max_tilt_rad + 1e-9
        if not (all(math.isfinite(v) for v in attitude) and 0.0 <= thrust <= 1.0 and tilt_ok):
            self.counts.nonfinite_setpoints_sent += 1

    def setpoint(self, values: list[float]) -> None:
        self._case("setpoint")
        setpoint = Setpoint(
            np.array(values[0:3]), np.array(values[3:6]), np.array(values[6:9]), values[9]
        )
        self._check_setpoint(setpoint, values)

    # --- running ------------------------------------------------------------------------

    def run(self, cases: int, progress: Callable[[int], None] | None = None) -> FuzzCounts:
        """About ``cases`` cases, shared out over the properties (a payload counts once per
        decoder it is fed to)."""
        with np.errstate(all="ignore"):  # overflow on adversarial numbers is expected
            return self._run_all(cases, progress)

    def _run_all(self, cases: int, progress: Callable[[int], None] | None) -> FuzzCounts:
        per_payload = len(DECODERS)
        shares = (
            (self.decode_payload, PAYLOADS, 0.6 / per_payload),
            (self.trajectory_body, TRAJECTORY_JSON, 0.2),
            (self.setpoint, st.lists(SETPOINT_VALUES, min_size=10, max_size=10), 0.2),
        )
        for prop, strategy, share in shares:
            examples = max(1, round(cases * share))
            self._run_property(prop, strategy, examples, progress)
        self.gentle_moves(max(1, round(cases * 0.02)))
        return self.counts

    def gentle_moves(self, count: int, seed: int = 0) -> None:
        """Planner-like moves from a seeded generator, outside hypothesis: the validator must
        accept every one, so the setpoint path behind an acceptance is fuzzed whatever
        hypothesis chose (its hostile shapes pass rarely, and how rarely varies with what
        else the process imported)."""
        rng = np.random.default_rng(seed)
        for _ in range(count):
            before = self.counts.accepted
            self.trajectory_body(gentle_move_json(rng))
            for key, add in (("trajectory.gentle", 1), ("trajectory.gentle_accepted", 0)):
                self.counts.per_target[key] = self.counts.per_target.get(key, 0) + add
            if self.counts.accepted > before:
                self.counts.per_target["trajectory.gentle_accepted"] += 1

    def _run_property(
        self,
        prop: Callable[[Any], None],
        strategy: st.SearchStrategy[Any],
        examples: int,
        progress: Callable[[int], None] | None,
    ) -> None:
        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            phases=[Phase.generate],  # at scale: no shrinking, no replay
            suppress_health_check=list(HealthCheck),
            derandomize=self.derandomize,
        )
        @given(strategy)
        def property_(value: Any) -> None:
            prop(value)
            if progress is not None:
                progress(self.counts.cases)

        property_()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vehicle.fuzz",
        description="Fuzz the vehicle's decoders, trajectory validator and setpoint path.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--cases", type=int, default=10_000, help="about this many cases")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.cases < 1:
        print("vehicle.fuzz: --cases must be >= 1", file=sys.stderr)
        return 2
    start = time.perf_counter()
    counts = Fuzzer().run(args.cases)
    result = counts.as_dict() | {"wall_s": round(time.perf_counter() - start, 2)}
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
