"""N closed-loop vehicles carrying one shared payload (``physics.shared_payload``).

Each vehicle is a ``SimulatedVehicle`` with no load of its own; its cable reaches it as an
external force added to whatever other external force acts on it (a gust), step by step, so
the coupling is resolved at the plant's own time step. Each vehicle's controller counts its
share of the payload in its mass model, as PX4's hover thrust estimate would after lifting it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from sim_link.autopilot import controller as ctl
from sim_link.autopilot import laws
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import QuadrotorParams
from sim_link.physics.shared_payload import CableSample, PayloadBody, SharedPayload


class PayloadFleet:
    """``vehicles`` (placed already, no slung load of their own) joined to one payload."""

    def __init__(
        self,
        vehicles: Sequence[SimulatedVehicle],
        payload: SharedPayload,
        payload_start_ned_m: Sequence[float] | None = None,
    ) -> None:
        if not vehicles:
            raise ValueError("a payload fleet needs at least one vehicle")
        dt = vehicles[0].dt_s
        if any(v.dt_s != dt or v.decimation != vehicles[0].decimation for v in vehicles):
            raise ValueError("every vehicle of a payload fleet must share dt_s and the law rate")
        if any(v.plant.param_vector[dyn.P_LOAD_MASS] > 0.0 for v in vehicles):
            raise ValueError("vehicles carrying a shared payload cannot carry a slung load too")
        self.vehicles = list(vehicles)
        self.payload = payload
        self.dt_s = dt
        count = len(self.vehicles)
        starts = np.array([v.plant.state_vector[dyn.PX : dyn.PX + 3] for v in self.vehicles])
        ground = self.vehicles[0].plant.param_vector
        ground_z = float(ground[dyn.P_GROUND_Z]) if ground[dyn.P_GROUND_ON] > 0.5 else None
        if payload_start_ned_m is None:
            center = starts.mean(axis=0)
            payload_start_ned_m = (center[0], center[1], 0.0 if ground_z is None else ground_z)
        self.body = PayloadBody(payload, count, payload_start_ned_m, ground_z_ned_m=ground_z)
        self._cable_forces = np.zeros((count, 3))
        self._attach = np.zeros((count, 3))
        self._attach_velocity = np.zeros((count, 3))
        self._last_sample_t = math.nan

    @classmethod
    def create(
        cls,
        params: QuadrotorParams,
        payload: SharedPayload,
        start_positions_ned_m: np.ndarray,
        *,
        payload_start_ned_m: Sequence[float] | None = None,
        gains: ctl.ControllerGains | None = None,
        dt_s: float = 0.001,
        ground_z_ned_m: float | None = 0.0,
        controller: ControllerKind | str = ControllerKind.CASCADE,
        law_gains: LawGains | None = None,
    ) -> PayloadFleet:
        """Vehicles at ``start_positions_ned_m`` (N, 3), each counting 1/N of the payload in its
        mass model, and the payload at ``payload_start_ned_m`` (on the ground below their
        centroid by default)."""
        starts = np.asarray(start_positions_ned_m, dtype=float)
        if starts.ndim != 2 or starts.shape[1] != 3 or not np.all(np.isfinite(starts)):
            raise ValueError("start_positions_ned_m must be (N, 3) finite positions")
        vehicles = []
        for start in starts:
            vehicle = SimulatedVehicle(
                params,
                None,
                gains=gains,
                dt_s=dt_s,
                ground_z_ned_m=ground_z_ned_m,
                controller=controller,
                law_gains=law_gains,
                carried_mass_kg=payload.mass_kg / len(starts),
            )
            vehicle.reset(start)
            vehicles.append(vehicle)
        return cls(vehicles, payload, payload_start_ned_m)

    @property
    def t_s(self) -> float:
        return self.body.t_s

    def attachment_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) suspension points and their velocities, NED."""
        point = np.empty(3)
        for i, vehicle in enumerate(self.vehicles):
            x = vehicle.plant.state_vector
            p = vehicle.plant.param_vector
            dyn.suspension_point_ned(x, p, point)
            self._attach[i] = point
            rotation = np.empty((3, 3))
            dyn.rotation_matrix(x[dyn.QW : dyn.QW + 4], rotation)
            offset_frd = p[dyn.P_SUSPENSION : dyn.P_SUSPENSION + 3]
            spin = np.cross(x[dyn.WX : dyn.WX + 3], offset_frd)
            self._attach_velocity[i] = x[dyn.VX : dyn.VX + 3] + rotation @ spin
        return self._attach, self._attach_velocity

    def advance(self, n_steps: int) -> None:
        """``n_steps`` plant steps of every vehicle and the payload, coupled at each step."""
        self._run(np.stack([v.setpoint for v in self.vehicles])[:, None, :], int(n_steps))

    def advance_motors(self, rotor_commands_rad_s: np.ndarray, n_steps: int) -> None:
        """``n_steps`` coupled steps with the vehicles' rotor speeds commanded from outside
        (N, 4), rad/s: an external flight controller (PX4 over ``sim_link.hil``) flies them,
        not their own laws."""
        commands = np.asarray(rotor_commands_rad_s, dtype=float)
        if commands.shape != (len(self.vehicles), 4) or not np.all(np.isfinite(commands)):
            raise ValueError(f"rotor_commands_rad_s must be ({len(self.vehicles)}, 4) finite")
        for vehicle, command in zip(self.vehicles, commands, strict=True):
            vehicle.controller_state[ctl.CS_WCMD : ctl.CS_WCMD + 4] = command
        self._run(
            np.stack([v.setpoint for v in self.vehicles])[:, None, :],
            int(n_steps),
            external_motors=True,
        )

    def fly(self, references: np.ndarray, steps_per_sample: int) -> tuple[np.ndarray, np.ndarray]:
        """Fly (N, K, NSP) setpoints, each held ``steps_per_sample`` steps; returns the payload
        positions (K, 3) and the vehicles' suspension points (N, K, 3) after each sample."""
        refs = np.ascontiguousarray(references, dtype=float)
        if refs.ndim != 3 or refs.shape[0] != len(self.vehicles) or refs.shape[2] != ctl.NSP:
            raise ValueError(
                f"references must be ({len(self.vehicles)}, samples, {ctl.NSP}), got {refs.shape}"
            )
        return self._run(refs, int(steps_per_sample))

    def _run(
        self, references: np.ndarray, steps_per_sample: int, *, external_motors: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        vehicles = self.vehicles
        xs = np.stack([v.plant.state_vector for v in vehicles])
        ps = np.stack([v.plant.param_vector for v in vehicles])
        css = np.stack([v.controller_state for v in vehicles])
        cps = np.stack([v.controller_params for v in vehicles])
        body = self.body
        state = np.concatenate([body.position_ned_m, body.velocity_ned_m_s])
        ground = body.ground_z_ned_m
        constants = np.array(
            [
                self.payload.mass_kg,
                self.payload.cable_length_m,
                self.payload.cable_stiffness_n_m,
                self.payload.cable_damping_n_s_m,
                body.gravity_m_s2,
                0.0 if ground is None else ground,
                0.0 if ground is None else 1.0,
            ]
        )
        samples = references.shape[1]
        payload_log = np.empty((samples, 3))
        attach_log = np.empty((len(vehicles), samples, 3))
        step_index = _fly_coupled(
            xs,
            ps,
            css,
            cps,
            references,
            steps_per_sample,
            self.dt_s,
            vehicles[0].decimation,
            vehicles[0]._step_index,
            state,
            constants,
            self._cable_forces,
            body.tensions_n,
            payload_log,
            attach_log,
            external_motors,
        )
        steps = samples * steps_per_sample
        for i, vehicle in enumerate(vehicles):
            vehicle.plant.state_vector[:] = xs[i]
            vehicle.plant.param_vector[:] = ps[i]
            vehicle.controller_state[:] = css[i]
            vehicle.setpoint[:] = references[i, -1]
            vehicle._step_index = step_index
            vehicle.plant.t_s += steps * self.dt_s
        body.position_ned_m[:] = state[:3]
        body.velocity_ned_m_s[:] = state[3:]
        body.t_s += steps * self.dt_s
        return payload_log, attach_log

    def cable_samples(self) -> list[CableSample]:
        attach, _ = self.attachment_points()
        rotations = []
        for vehicle in self.vehicles:
            rotation = np.empty((3, 3))
            dyn.rotation_matrix(vehicle.plant.state_vector[dyn.QW : dyn.QW + 4], rotation)
            rotations.append(rotation)
        dt = self.t_s - self._last_sample_t if math.isfinite(self._last_sample_t) else 0.0
        self._last_sample_t = self.t_s
        samples = self.body.cable_samples(attach, rotations, dt)
        for vehicle, sample in zip(self.vehicles, samples, strict=True):
            vehicle.cable_sample = sample
        return samples

    def swing_angle_rad(self) -> float:
        attach, _ = self.attachment_points()
        return self.body.swing_angle_rad(attach)


@njit(cache=True)
def _fly_coupled(
    xs: np.ndarray,
    ps: np.ndarray,
    css: np.ndarray,
    cps: np.ndarray,
    references: np.ndarray,
    steps_per_sample: int,
    dt: float,
    decimation: int,
    step_index: int,
    body: np.ndarray,
    constants: np.ndarray,
    cable_forces: np.ndarray,
    tensions: np.ndarray,
    payload_log: np.ndarray,
    attach_log: np.ndarray,
    external_motors: bool,
) -> int:
    point = np.empty(3)
    for k in range(references.shape[1]):
        step_index = _advance_coupled(
            xs,
            ps,
            css,
            cps,
            references[:, k, :],
            steps_per_sample,
            dt,
            decimation,
            step_index,
            body,
            constants,
            cable_forces,
            tensions,
            external_motors,
        )
        for a in range(3):
            payload_log[k, a] = body[a]
        for i in range(xs.shape[0]):
            dyn.suspension_point_ned(xs[i], ps[i], point)
            for a in range(3):
                attach_log[i, k, a] = point[a]
    return step_index


# Payload constants vector layout (the compiled coupling takes flat arrays).
_MASS, _LENGTH, _STIFFNESS, _DAMPING, _GRAVITY, _GROUND_Z, _GROUND_ON = range(7)


@njit(cache=True)
def _advance_coupled(
    xs: np.ndarray,
    ps: np.ndarray,
    css: np.ndarray,
    cps: np.ndarray,
    sps: np.ndarray,
    n_steps: int,
    dt: float,
    decimation: int,
    step_index: int,
    body: np.ndarray,
    constants: np.ndarray,
    cable_forces: np.ndarray,
    tensions: np.ndarray,
    external_motors: bool,
) -> int:
    """The coupled step of ``PayloadFleet.advance`` on flat arrays (see ``shared_payload``):
    cable forces from the states at the start of each step, then every vehicle (law and RK4
    with its cable force held) and the payload (semi-implicit Euler) advance one step. With
    ``external_motors`` the laws do not run: the rotor commands already in ``css`` fly."""
    n = xs.shape[0]
    rotation = np.empty((3, 3))
    wcmd = np.empty(4)
    mass = constants[_MASS]
    length = constants[_LENGTH]
    stiffness = constants[_STIFFNESS]
    damping = constants[_DAMPING]
    for k in range(n_steps):
        fx = 0.0
        fy = 0.0
        fz = 0.0
        for i in range(n):
            x = xs[i]
            p = ps[i]
            dyn.rotation_matrix(x[dyn.QW : dyn.QW + 4], rotation)
            rx = p[dyn.P_SUSPENSION]
            ry = p[dyn.P_SUSPENSION + 1]
            rz = p[dyn.P_SUSPENSION + 2]
            wx = x[dyn.WX]
            wy = x[dyn.WY]
            wz = x[dyn.WZ]
            spin = (wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx)
            d = np.empty(3)
            rel_v = np.empty(3)
            for a in range(3):
                offset = rotation[a, 0] * rx + rotation[a, 1] * ry + rotation[a, 2] * rz
                turn = (
                    rotation[a, 0] * spin[0] + rotation[a, 1] * spin[1] + rotation[a, 2] * spin[2]
                )
                d[a] = x[dyn.PX + a] + offset - body[a]
                rel_v[a] = x[dyn.VX + a] + turn - body[3 + a]
            distance = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            tension = 0.0
            if distance > length and distance > 1e-9:
                rate = (rel_v[0] * d[0] + rel_v[1] * d[1] + rel_v[2] * d[2]) / distance
                tension = max(0.0, stiffness * (distance - length) + damping * rate)
            tensions[i] = tension
            for a in range(3):
                force = -tension * d[a] / distance if tension > 0.0 else 0.0
                # Replace last step's cable force, keep any other external force (a gust).
                p[dyn.P_EXT_FORCE + a] += force - cable_forces[i, a]
                cable_forces[i, a] = force
            fx -= cable_forces[i, 0]
            fy -= cable_forces[i, 1]
            fz -= cable_forces[i, 2]
        for i in range(n):
            if not external_motors and (step_index + k) % decimation == 0:
                laws.update(xs[i], css[i], cps[i], sps[i], dt * decimation)
            for r in range(4):
                wcmd[r] = css[i, ctl.CS_WCMD + r]
            dyn.rk4_step(xs[i], ps[i], dyn.INPUT_MOTORS, wcmd, dt)
        body[3] += fx / mass * dt
        body[4] += fy / mass * dt
        body[5] += (fz / mass + constants[_GRAVITY]) * dt
        on_ground = constants[_GROUND_ON] > 0.5
        ground = constants[_GROUND_Z]
        if on_ground and body[2] >= ground - 1e-9 and body[5] > 0.0:
            body[3] = body[4] = body[5] = 0.0  # resting: no slide, no bounce
        for a in range(3):
            body[a] += body[3 + a] * dt
        if on_ground and body[2] > ground:
            body[2] = ground
            body[3] = body[4] = body[5] = 0.0
    return step_index + n_steps


__all__ = ["PayloadFleet"]
