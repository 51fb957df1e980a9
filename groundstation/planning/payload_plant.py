"""The planners' ``Plant`` for a payload shared by several vehicles (Palunko section 7.2).

N vehicles in a ring formation around the trajectory carry one payload on a cable each
(``sim_link``'s ``PayloadFleet``: the same plant as ``python -m sim_link --load shared``). Each
vehicle flies the trajectory plus its ring offset, as followers in a synchronized formation
do. The flight log's "load angles" are the payload's swing: the direction from the formation's
centroid (of the suspension points) to the payload, as angles (phi, theta) from the vertical in
Palunko's convention (e = [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)]), here in the
world frame; the logged position is that centroid's.

Every flight starts from the same settled hover (the vehicles' integrators have taken up the
payload), computed once per start point.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.planning.cubic import cubic_chain
from groundstation.planning.evaluate import FlightLog, Plant, sample_trajectory
from groundstation.planning.payload_shaping import PayloadShapingConfig, plan_shared_payload_move
from groundstation.planning.swing import PlanResult, SwingFreeProblem
from sim_link.autopilot import controller as ctl
from sim_link.autopilot.payload_fleet import PayloadFleet
from sim_link.autopilot.vehicle_sim import trajectory_setpoints
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import QuadrotorParams, hummingbird
from sim_link.physics.shared_payload import SharedPayload, ring_positions_ned_m
from vehicle.interface import Limits, Trajectory

SETTLE_S = 30.0  # the PX4-like velocity integrators need ~20 s to take up the cable pull
LEADER = -1  # RingConsensus.parents: this slot is the leader (no term of its own)
VIRTUAL = -2  # RingConsensus.parents: this slot's parent is the virtual leader (the reference)


@dataclass(frozen=True)
class RingConsensus:
    """The followers of a consensus mission (Palunko section 7.2) as their vehicle processes fly
    them: each adds kappa_i of eq. 7.4 with the boundary layer (``vehicle/consensus.py``, which
    the ground station may not import; the law is four lines) to its acceleration setpoint,
    from its own state and its parent's one sample old (the telemetry's delay), and the sum is
    clamped to the vehicle's acceleration limit as ``vehicle.safety`` does. Without it, the
    in-process fleet's cubic swings 1.7 deg where the stack's swings 1.3-1.6."""

    parents: tuple[int, ...]  # per ring slot: the parent's slot, LEADER or VIRTUAL
    s1_m_s2: float
    s2_m_s2: float
    boundary_position_m: float
    boundary_velocity_m_s: float
    max_acceleration_m_s2: float
    delay_samples: int = 1

    def __post_init__(self) -> None:
        leaders = sum(1 for p in self.parents if p == LEADER)
        if self.virtual_leader:
            if leaders:
                raise ValueError(f"a virtual leader leaves no slot as leader, got {self.parents}")
        elif leaders != 1:
            raise ValueError(f"exactly one leader (parent -1) expected, got {self.parents}")
        if any(p >= len(self.parents) or p == i or p < VIRTUAL for i, p in enumerate(self.parents)):
            raise ValueError(f"parents must name other slots, got {self.parents}")
        for start in range(len(self.parents)):  # every chain of parents reaches a leader
            seen, slot = {start}, start
            while self.parents[slot] >= 0:
                slot = self.parents[slot]
                if slot in seen:
                    raise ValueError(f"the parents form a cycle through slot {start}")
                seen.add(slot)
        if self.delay_samples < 0:
            raise ValueError(f"delay_samples must be >= 0, got {self.delay_samples}")

    @property
    def virtual_leader(self) -> bool:
        return VIRTUAL in self.parents

    def terms(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        parent_positions: np.ndarray,
        parent_velocities: np.ndarray,
        offsets: np.ndarray,
        leader_state: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """(N, 3) kappa_i; zero for the leader. ``leader_state``: the virtual leader's
        (position, velocity) as the followers last heard it."""
        kappa = np.zeros_like(positions)
        for i, parent in enumerate(self.parents):
            if parent == LEADER:
                continue
            if parent == VIRTUAL:
                if leader_state is None:
                    raise ValueError("a virtual leader's followers need leader_state")
                reference, reference_velocity = leader_state
            else:
                reference = parent_positions[parent] - offsets[parent]
                reference_velocity = parent_velocities[parent]
            position_error = reference - (positions[i] - offsets[i])
            velocity_error = reference_velocity - velocities[i]
            kappa[i] = self.s1_m_s2 * _switch(
                position_error, self.boundary_position_m
            ) + self.s2_m_s2 * _switch(velocity_error, self.boundary_velocity_m_s)
        return kappa


def _switch(error: np.ndarray, boundary: float) -> np.ndarray:
    return np.clip(error / boundary, -1.0, 1.0) if boundary > 0.0 else np.sign(error)


class SharedPayloadPlant:
    """``Plant`` (see ``evaluate``) flying a ring of ``vehicles`` with a shared payload, the
    followers with ``consensus`` if given (else every vehicle flies its shifted reference)."""

    def __init__(
        self,
        params: QuadrotorParams = hummingbird,
        payload: SharedPayload | None = None,
        vehicles: int = 4,
        ring_radius_m: float = 0.85,
        sample_period_s: float = 0.02,
        dt_s: float = 0.001,
        consensus: RingConsensus | None = None,
    ) -> None:
        if not 2 <= vehicles <= 4:
            raise ValueError(f"a shared payload is carried by 2..4 vehicles here, got {vehicles}")
        self.params = params
        self.payload = payload or SharedPayload()
        self.offsets_ned_m = ring_positions_ned_m(vehicles, ring_radius_m)
        self.sample_period_s = sample_period_s
        self.dt_s = dt_s
        steps = sample_period_s / dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"sample_period_s must be a multiple of dt_s, got {sample_period_s}")
        self.steps_per_sample = round(steps)
        if consensus is not None and len(consensus.parents) != vehicles:
            raise ValueError(f"consensus names {len(consensus.parents)} slots for {vehicles}")
        self.consensus = consensus
        self.rollouts = 0
        self._settled: dict[tuple[float, float, float], PayloadFleet] = {}

    def settled(self, start_ned_m: Sequence[float]) -> PayloadFleet:
        """A copy of the fleet hovering in formation at ``start_ned_m``, payload at rest."""
        key = (float(start_ned_m[0]), float(start_ned_m[1]), float(start_ned_m[2]))
        if key not in self._settled:
            start = np.array(key)
            fleet = PayloadFleet.create(
                self.params,
                self.payload,
                self.offsets_ned_m + start,
                payload_start_ned_m=tuple(start + (0.0, 0.0, self._hanging_depth_m())),
                dt_s=self.dt_s,
                ground_z_ned_m=None,
            )
            hold = self._references(np.tile(start, (1, 1)), np.zeros((1, 3)), np.zeros((1, 3)))
            samples = round(SETTLE_S / self.sample_period_s)
            fleet.fly(np.repeat(hold, samples, axis=1), self.steps_per_sample)
            self._settled[key] = fleet
        return copy.deepcopy(self._settled[key])

    def evaluate(self, trajectories: Sequence[Trajectory], hold_s: float) -> list[FlightLog]:
        if not (math.isfinite(hold_s) and hold_s >= 0.0):
            raise ValueError(f"hold_s must be finite and >= 0, got {hold_s!r}")
        flights = []
        dt = self.sample_period_s
        for trajectory in trajectories:
            samples = math.ceil((trajectory.duration_s + hold_s) / dt - 1e-9) + 1
            t_ref = np.arange(samples) * dt
            position, velocity, acceleration = sample_trajectory(trajectory, t_ref)
            fleet = self.settled(position[0])
            references = self._references(position, velocity, acceleration)
            if self.consensus is None:
                payload, attach = fleet.fly(references, self.steps_per_sample)
            else:
                payload, attach = self._fly_in_consensus(fleet, references, self.consensus)
            self.rollouts += 1
            centroid = attach.mean(axis=0)
            t_log = t_ref + dt  # the state after each held sample
            reference, _, _ = sample_trajectory(trajectory, t_log)
            formation = self._formation_error(attach, reference)
            angles = swing_angles_rad(payload - centroid)
            flights.append(
                FlightLog(
                    trajectory_id=trajectory.trajectory_id,
                    t_s=t_log,
                    move_end_s=trajectory.duration_s,
                    reference_position_ned_m=reference,
                    position_ned_m=centroid,
                    velocity_ned_m_s=np.gradient(centroid, dt, axis=0),
                    load_angles_rad=angles,
                    load_rates_rad_s=np.gradient(angles, dt, axis=0),
                    formation_error_ned_m=formation,
                )
            )
        return flights

    def _formation_error(self, attach: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """(K, followers, 3): each follower's position error to its slot around the leader
        (a virtual leader: around ``reference``, sampled at the same times as ``attach``)."""
        virtual = self.consensus is not None and self.consensus.virtual_leader
        if virtual:
            return (attach - reference[None] - self.offsets_ned_m[:, None, :]).transpose(1, 0, 2)
        leader = self.consensus.parents.index(LEADER) if self.consensus is not None else 0
        others = [i for i in range(len(self.offsets_ned_m)) if i != leader]
        offsets = self.offsets_ned_m - self.offsets_ned_m[leader]
        return (attach[others] - attach[leader][None] - offsets[others][:, None, :]).transpose(
            1, 0, 2
        )

    def _fly_in_consensus(
        self, fleet: PayloadFleet, references: np.ndarray, consensus: RingConsensus
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fly sample by sample, each follower's acceleration setpoint plus its kappa_i."""
        samples = references.shape[1]
        payload = np.empty((samples, 3))
        attach = np.empty((len(fleet.vehicles), samples, 3))
        history: list[tuple[np.ndarray, np.ndarray]] = []
        limit = consensus.max_acceleration_m_s2
        for k in range(samples):
            positions = np.array(
                [v.plant.state_vector[dyn.PX : dyn.PX + 3] for v in fleet.vehicles]
            )
            velocities = np.array(
                [v.plant.state_vector[dyn.VX : dyn.VX + 3] for v in fleet.vehicles]
            )
            history.append((positions, velocities))
            old_positions, old_velocities = history[max(0, k - consensus.delay_samples)]
            # The virtual leader: the reference (every slot's setpoint less its offset), not
            # delayed: the vehicles carry its telemetry forward to their own sample time, exact
            # for a kinematic point.
            leader_state = (
                references[0, k, ctl.SP_POS : ctl.SP_POS + 3] - self.offsets_ned_m[0],
                references[0, k, ctl.SP_VEL : ctl.SP_VEL + 3],
            )
            kappa = consensus.terms(
                positions,
                velocities,
                old_positions,
                old_velocities,
                self.offsets_ned_m,
                leader_state,
            )
            sample = references[:, k : k + 1, :].copy()
            acceleration = sample[:, 0, ctl.SP_ACC : ctl.SP_ACC + 3] + kappa
            norm = np.linalg.norm(acceleration, axis=1, keepdims=True)
            acceleration *= np.minimum(1.0, limit / np.maximum(norm, 1e-12))
            sample[:, 0, ctl.SP_ACC : ctl.SP_ACC + 3] = acceleration
            p, a = fleet.fly(sample, self.steps_per_sample)
            payload[k] = p[0]
            attach[:, k] = a[:, 0]
        return payload, attach

    def _references(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> np.ndarray:
        """(N, K, NSP): the trajectory shifted by each vehicle's ring offset."""
        return np.stack(
            [
                trajectory_setpoints(position + offset, velocity, acceleration)
                for offset in self.offsets_ned_m
            ]
        )

    def _hanging_depth_m(self) -> float:
        radius = float(np.linalg.norm(self.offsets_ned_m[0, :2]))
        return math.sqrt(max(self.payload.cable_length_m**2 - radius**2, 0.01))


def plan_shared_payload(
    method: str,
    problem: SwingFreeProblem,
    plant: Plant,
    trajectory_id: str,
    max_rollouts: int = 150,
    limits: Limits | None = None,
    sync_error_bound_m: float | None = None,
) -> PlanResult:
    """The leader's trajectory for a shared payload: ``cubic``, or ``nelder-mead`` learnt on
    ``plant`` (the fleet in its formation around the trajectory; the physics does not depend on
    where the formation is, so the trajectory may be the leader's or the centre's) within
    ``limits`` (``payload_shaping``)."""
    points = problem.points()
    if method == "cubic":
        return PlanResult("cubic", cubic_chain(points[0], points[1:], problem.segment_duration_s))
    if method != "nelder-mead":
        raise ValueError(f"a shared payload is planned with cubic or nelder-mead, not {method!r}")
    return plan_shared_payload_move(
        problem,
        plant,
        limits or Limits(),
        trajectory_id,
        PayloadShapingConfig(max_rollouts=max_rollouts, sync_error_bound_m=sync_error_bound_m),
    )


def swing_angles_rad(below_ned_m: np.ndarray) -> np.ndarray:
    """(K, 2) (phi, theta) of (K, 3) vectors from the suspension centroid to the payload."""
    distance = np.linalg.norm(below_ned_m, axis=1, keepdims=True)
    e = below_ned_m / np.maximum(distance, 1e-9)
    phi = -np.arcsin(np.clip(e[:, 1], -1.0, 1.0))
    theta = np.arctan2(e[:, 0], e[:, 2])
    return np.stack([phi, theta], axis=1)


__all__ = [
    "RingConsensus",
    "SharedPayloadPlant",
    "plan_shared_payload",
    "swing_angles_rad",
]
