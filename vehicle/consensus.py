"""The binary consensus term of a follower (Palunko section 7.2, eq. 7.4). Pure: no I/O, no clocks.

Each follower i tracks the leader's trajectory shifted by its formation offset d_i with its own
tracking law (chi_i, eq. 7.3: PX4's cascade, or the vehicle's attitude-mode outer loop) and
adds the cooperative acceleration

    kappa_i = 1 / (sum_j a_ij + b_i) * (
        sum_j a_ij (s1 sgn(e_j) + s2 sgn(de_j)) + b_i (s1 sgn(e_0) + s2 sgn(de_0)))

with e_j = (eta_j - d_j) - (eta_i - d_i) the formation-corrected position difference to
in-neighbour j (j = 0 the leader), de_j the velocity difference, and sgn taken per axis (NED).
Palunko's conditions s1 > s2 + a_max and s2 > a_max (a_max bounds the leader's acceleration)
make the tree synchronize in finite time with the ideal sgn.

Boundary layer: sgn switches at every zero crossing, so with a 50 Hz loop, telemetry delay
and a swinging load the ideal law chatters (the acceleration jumps by 2 s1 between ticks; the
chatter shakes the loads). With ``boundary_position_m`` / ``boundary_velocity_m_s`` > 0 the
sgn is replaced by sat(e / phi): outside the layer it is the binary law unchanged, inside it
is a linear (PD) consensus with gains s1 / phi_p and s2 / phi_v. The price: finite-time
convergence becomes exponential inside the layer, and a persistent disturbance acceleration w
leaves an error of about phi * w / s1 instead of zero (the sgn rejects any w < s1). Through
PX4's cascade the layer's stiffness s1 / phi_p must also stay well below the load's pendulum
frequency (4 rad/s for 0.6 m): with the shipped four-vehicle mission the ideal sgn threw the
followers' loads to 64-83 deg, phi = 0.1 m gave 10 deg, phi = 0.5-1.0 m about the leader's
residual swing (docs/consensus.md).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from vehicle.interface import (
    ConsensusPlan,
    MessageError,
    PolynomialTrajectory,
    SampledTrajectory,
    Telemetry,
    Trajectory,
    Vector3,
    VehicleMode,
)


@dataclass(frozen=True)
class ConsensusGains:
    """Gains of eq. 7.4 [m/s^2] and the optional boundary layer (0 = the ideal sgn)."""

    s1_m_s2: float
    s2_m_s2: float
    leader_max_acceleration_m_s2: float
    boundary_position_m: float = 0.0
    boundary_velocity_m_s: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "s1_m_s2",
            "s2_m_s2",
            "leader_max_acceleration_m_s2",
            "boundary_position_m",
            "boundary_velocity_m_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        a_max = self.leader_max_acceleration_m_s2
        if not self.s2_m_s2 > a_max:
            raise ValueError(
                f"s2_m_s2 must be > leader_max_acceleration_m_s2 ({a_max}), got {self.s2_m_s2}"
            )
        if not self.s1_m_s2 > self.s2_m_s2 + a_max:
            raise ValueError(
                f"s1_m_s2 must be > s2_m_s2 + leader_max_acceleration_m_s2 "
                f"({self.s2_m_s2 + a_max}), got {self.s1_m_s2}"
            )

    @property
    def max_term_m_s2(self) -> float:
        """The largest |kappa_i| per axis."""
        return self.s1_m_s2 + self.s2_m_s2


@dataclass(frozen=True)
class NeighbourState:
    """What a follower knows of one in-neighbour (or the leader): its state in the shared NED
    frame, its formation offset, and the edge weight (a_ij, or b_i for the leader)."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    offset_ned_m: np.ndarray
    weight: float


def switch(error: np.ndarray, boundary: float) -> np.ndarray:
    """sgn(error) per axis, or sat(error / boundary) with a boundary layer."""
    if boundary > 0.0:
        return np.clip(error / boundary, -1.0, 1.0)
    return np.sign(error)


def consensus_term(
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    offset_ned_m: np.ndarray,
    neighbours: list[NeighbourState],
    gains: ConsensusGains,
) -> np.ndarray:
    """kappa_i [m/s^2, NED] of eq. 7.4 from the follower's own state and its in-neighbours'
    (the leader among them with weight b_i). Raises ValueError without a positive weight or on
    non-finite input: the caller must not fly a term it cannot compute."""
    own_position = np.asarray(position_ned_m, dtype=float) - np.asarray(offset_ned_m, dtype=float)
    own_velocity = np.asarray(velocity_ned_m_s, dtype=float)
    if not (np.all(np.isfinite(own_position)) and np.all(np.isfinite(own_velocity))):
        raise ValueError("own state is not finite")
    total_weight = 0.0
    term = np.zeros(3)
    for neighbour in neighbours:
        if not (math.isfinite(neighbour.weight) and neighbour.weight >= 0.0):
            raise ValueError(f"weight must be finite and >= 0, got {neighbour.weight}")
        position_error = (
            np.asarray(neighbour.position_ned_m, dtype=float)
            - np.asarray(neighbour.offset_ned_m, dtype=float)
            - own_position
        )
        velocity_error = np.asarray(neighbour.velocity_ned_m_s, dtype=float) - own_velocity
        if not (np.all(np.isfinite(position_error)) and np.all(np.isfinite(velocity_error))):
            raise ValueError("neighbour state is not finite")
        term += neighbour.weight * (
            gains.s1_m_s2 * switch(position_error, gains.boundary_position_m)
            + gains.s2_m_s2 * switch(velocity_error, gains.boundary_velocity_m_s)
        )
        total_weight += neighbour.weight
    if total_weight <= 0.0:
        raise ValueError("sum of the edge weights must be > 0")
    return term / total_weight


# --- the follower's runtime: neighbour table and the plan it flies ----------------------------


@dataclass(frozen=True)
class NeighbourSample:
    """The latest telemetry of a neighbour and when it arrived (the follower's monotonic
    clock: staleness must not depend on clock sync between machines)."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    sample_unix_s: float
    tracking: bool
    received_monotonic_s: float


class NeighbourTable:
    """Latest sample per neighbour id; written from Zenoh's threads, read by the loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: dict[int, NeighbourSample] = {}
        self.rejected = 0

    def record(self, telemetry: Telemetry, received_monotonic_s: float) -> None:
        sample = NeighbourSample(
            np.array(telemetry.position_ned_m, dtype=float),
            np.array(telemetry.velocity_ned_m_s, dtype=float),
            float(telemetry.sample_unix_s),
            telemetry.mode == VehicleMode.TRACKING,
            received_monotonic_s,
        )
        with self._lock:
            self._latest[telemetry.vehicle_id] = sample

    def record_payload(
        self, key_vehicle_id: int | None, payload: bytes, received_monotonic_s: float
    ) -> bool:
        """Decode and record one sample from a neighbour's telemetry key; a malformed payload,
        or one whose vehicle id is not the key's, is counted in ``rejected`` and dropped."""
        try:
            telemetry = Telemetry.decode(payload)
        except MessageError:
            self.rejected += 1
            return False
        if telemetry.vehicle_id != key_vehicle_id:
            self.rejected += 1
            return False
        self.record(telemetry, received_monotonic_s)
        return True

    def latest(self, vehicle_id: int) -> NeighbourSample | None:
        with self._lock:
            return self._latest.get(vehicle_id)


def shift_trajectory(
    trajectory: Trajectory, offset_ned_m: Vector3, trajectory_id: str
) -> Trajectory:
    """The same trajectory moved by a constant NED offset (a formation slot)."""
    offset = np.asarray(offset_ned_m, dtype=float)
    if isinstance(trajectory, SampledTrajectory):
        return SampledTrajectory(
            trajectory_id,
            trajectory.t_s,
            trajectory.position_ned_m + offset,
            trajectory.velocity_ned_m_s,
            trajectory.acceleration_ned_m_s2,
            trajectory.yaw_rad,
        )
    coefficients = np.array(trajectory.coefficients, dtype=float)
    coefficients[:, :3, 0] += offset
    return PolynomialTrajectory(trajectory_id, trajectory.breaks_s, coefficients)


# How long after the start (or after the command) a neighbour that is not tracking counts as
# stopped, and how close to the end its stop is just the end of the trajectory.
NOT_TRACKING_GRACE_S = 0.5
END_MARGIN_S = 0.3


@dataclass(frozen=True)
class StopDecision:
    """Why the follower stops tracking, and where to hold."""

    reason: str
    hold_point_ned_m: np.ndarray
    stale: bool


class ConsensusFollower:
    """One follower's consensus plan in flight: its shifted trajectory, its neighbours'
    latest telemetry, kappa_i on every tick, and the stop rules."""

    def __init__(self, plan: ConsensusPlan, accepted_unix_s: float) -> None:
        self.plan = plan
        self.gains = ConsensusGains(
            plan.s1_m_s2,
            plan.s2_m_s2,
            plan.leader_max_acceleration_m_s2,
            plan.boundary_position_m,
            plan.boundary_velocity_m_s,
        )
        self.offset = np.array(plan.offset_ned_m, dtype=float)
        self.trajectory = shift_trajectory(
            plan.leader_trajectory, plan.offset_ned_m, plan.consensus_id
        )
        self.table = NeighbourTable()
        # (id, weight, offset): the in-neighbours and, with b_i > 0, the leader (offset 0).
        self.edges: list[tuple[int, float, np.ndarray]] = [
            (n.vehicle_id, n.weight, np.array(n.offset_ned_m, dtype=float))
            for n in plan.neighbours
            if n.weight > 0.0
        ]
        if plan.leader_weight > 0.0:
            self.edges.append((plan.leader_id, plan.leader_weight, np.zeros(3)))
        self.watch_from_unix_s = max(plan.start_unix_s, accepted_unix_s) + NOT_TRACKING_GRACE_S
        self.last_term = np.zeros(3)
        self.term_failures = 0

    @property
    def neighbour_ids(self) -> list[int]:
        return [vehicle_id for vehicle_id, _, _ in self.edges]

    def missing(self, now_monotonic_s: float) -> list[int]:
        """Neighbours with no telemetry, or telemetry older than ``stale_after_s``."""
        out = []
        for vehicle_id in self.neighbour_ids:
            sample = self.table.latest(vehicle_id)
            if sample is None or now_monotonic_s - sample.received_monotonic_s > (
                self.plan.stale_after_s
            ):
                out.append(vehicle_id)
        return out

    def term(
        self,
        position_ned_m: np.ndarray,
        velocity_ned_m_s: np.ndarray,
        own_sample_unix_s: float,
        clock_rate: float = 1.0,
    ) -> np.ndarray:
        """kappa_i. Each neighbour's position is carried forward by its velocity to the
        follower's own sample time: at 1 m/s, 30 ms of telemetry delay would otherwise read
        as 3 cm of formation error. The lag is in Unix (wall) seconds; ``clock_rate`` is the
        plant's (the autopilot's) seconds per wall second, which the velocities are in."""
        neighbours = []
        limit = self.plan.stale_after_s
        for vehicle_id, weight, offset in self.edges:
            sample = self.table.latest(vehicle_id)
            if sample is None:
                raise ValueError(f"no telemetry from neighbour {vehicle_id}")
            lag = own_sample_unix_s - sample.sample_unix_s
            lag = min(max(lag, -limit), limit) * clock_rate if math.isfinite(lag) else 0.0
            neighbours.append(
                NeighbourState(
                    sample.position_ned_m + sample.velocity_ned_m_s * lag,
                    sample.velocity_ned_m_s,
                    offset,
                    weight,
                )
            )
        return consensus_term(position_ned_m, velocity_ned_m_s, self.offset, neighbours, self.gains)

    def stop_decision(
        self,
        now_monotonic_s: float,
        now_unix_s: float,
        position_ned_m: np.ndarray,
        trajectory_t_s: float | None = None,
    ) -> StopDecision | None:
        """None while the follower may keep tracking. A stale neighbour: hold where it is. A
        neighbour that stopped tracking (it holds, lost its own neighbour, landed): hold in its
        formation slot relative to that neighbour, so the subtree stays with it. Neighbours
        are watched from ``NOT_TRACKING_GRACE_S`` (wall) after the start until
        ``END_MARGIN_S`` before the trajectory's end, in ``trajectory_t_s`` (the time into the
        trajectory the follower flies, on its autopilot's clock; default: Unix seconds since
        the start)."""
        here = np.array(position_ned_m, dtype=float)
        stale = self.missing(now_monotonic_s)
        if stale:
            ages = []
            for vehicle_id in stale:
                sample = self.table.latest(vehicle_id)
                age = (
                    "none received"
                    if sample is None
                    else f"{now_monotonic_s - sample.received_monotonic_s:.2f} s old"
                )
                ages.append(f"{vehicle_id} ({age})")
            return StopDecision(
                f"neighbour telemetry stale: {', '.join(ages)}; holding", here, True
            )
        if trajectory_t_s is None:
            trajectory_t_s = now_unix_s - self.plan.start_unix_s
        end = self.trajectory.duration_s - END_MARGIN_S
        if not (now_unix_s >= self.watch_from_unix_s and trajectory_t_s <= end):
            return None
        for vehicle_id, _, offset in self.edges:
            sample = self.table.latest(vehicle_id)
            assert sample is not None  # not stale
            if not sample.tracking:
                slot = sample.position_ned_m - offset + self.offset
                if float(np.linalg.norm(slot - here)) > 1.0:
                    slot = here  # too far to move there on a hold: stay put
                return StopDecision(
                    f"neighbour {vehicle_id} stopped tracking; holding in formation with it",
                    slot,
                    False,
                )
        return None
