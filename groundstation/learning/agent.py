"""The load-tracking agent of Palunko section 6.2 (figure 6.3): one online LSPI learner per
horizontal axis, each adding its action to the hovering vehicle's reference, so that the
suspended load, not the vehicle, follows a reference.

Per axis a (north, east) and step k (``step_s``, 20 Hz by default; Palunko learned at 50 Hz):

- action u [m/s^2], in [-max_acceleration, max_acceleration]: the rate of change of the
  velocity added to the hover reference, ``v_sp = v_sp (1 - dt / velocity_leak) + u dt``,
  clipped to ``max_speed``; the vehicle flies the velocity setpoint ``v_sp`` with ``u`` as
  acceleration feed-forward. The leak keeps uniform random exploration from random-walking
  the vehicle metres away before the first useful policy (it is part of the dynamics the
  learner sees: v_sp is in the state).
  Altitude and yaw keep the hover reference (position hold). Why not the velocity itself: an
  action held for one 20 ms step barely moves the load, so the learned Q-function is nearly
  flat in it and its maximum is noise (its curvature came out ~1e-3 of the reward scale, the
  greedy gains in the hundreds). An action whose effect persists until the next actions undo
  it shapes Q clearly. A velocity-like reference also keeps the problem the same wherever the
  vehicle is, so Q needs no absolute position.
- state s = [e_L, e_L', w, w', r', r'', v_sp, u_prev] on that axis: the load's tracking error
  ``e_L = x_Lref - x_L`` and its rate, the load's horizontal offset from the vehicle
  ``w = x_L - x`` (the swing, ``l sin(theta_L)``) and its rate, the reference's velocity and
  acceleration (what the load must do next), the velocity setpoint, and the action of the
  step before. The vehicle flies u as acceleration feed-forward and its tilt follows it with a
  lag, so what the last action set in motion is a state the next step depends on; without it
  (``action_in_state=False``) the transitions after an exploratory action look random, LSTD-Q
  fits a wrong Q-function, and more exploration made the learnt policy worse, not better
  (docs/learning.md, "What limits the accuracy").
- reward (6.6): ``r = -c1 |u| - c2 e_L^2 - c3 theta_L^2`` with theta_L = asin(w / l), the
  swing angle on that axis in the world frame, all after the step.

The first policy h_0 is not Palunko's zero Q-function but ``initial_theta``: steer the
velocity setpoint towards the load's error, nothing more (see there for why).

The agent talks to a ``TrackingEnvironment``: ``PlantEnvironment`` is the in-process sim_link
plant (quadrotor, slung load, PX4-like cascade) stepped as fast as it goes. A live vehicle
through the stack could implement the same protocol at its real rate; that is not written yet.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from groundstation.learning.lspi import LSPI, EpsilonDecay, QuadraticBasis
from groundstation.learning.references import LoadReference
from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, QuadrotorParams, SlungLoad, hummingbird

AXES = ("north", "east")
STATE_DIMENSION = 8
HOVER_NED_M = (0.0, 0.0, -1.5)


@dataclass(frozen=True)
class AgentConfig:
    """The learners' hyperparameters and the reward (6.6). Defaults are the CLI's."""

    # 20 Hz: at Palunko's 50 Hz one step's action shapes Q less and no seed learnt the line
    # within 800 steps (docs/learning.md).
    step_s: float = 0.05
    max_acceleration_m_s2: float = 2.0  # action bounds, +-
    max_speed_m_s: float = 1.5  # the velocity setpoint is clipped to +- this
    # The velocity setpoint decays towards zero with this time constant (inf: it does not), so
    # random exploration does not random-walk the vehicle away.
    velocity_leak_s: float = 2.0
    degree: int = 2  # Chebyshev degree in the action
    gamma: float = 0.95
    k_theta: int = 7
    # Exploration: 0.15 decaying by 1 % a step (about 15 random actions in all) and a small
    # floor. More was measured worse, not better: a uniform random action over the whole
    # interval throws the load far off, where the policy saturates and Q^h is no quadratic,
    # and the global quadratic fit then misplaces the greedy action near the reference (line,
    # 800 steps, ten seeds: initial 0.6 / 0.3 / 0.15 -> 4 / 9 / 10 seeds <= 0.05 m). The policy
    # changes every k_theta steps, which varies u against the state as well.
    epsilon: EpsilonDecay = field(default_factory=lambda: EpsilonDecay(0.15, 0.99, 0.005))
    beta: float = 1.0
    forgetting: float = 1.0
    # h_0 (see initial_theta): u_0 = k_a (k_e e_L - v_sp), and the curvature kappa of
    # Q_0 = -kappa (u_bar - u_bar_0)^2 that encodes it.
    initial_error_gain_1_s: float = 1.0  # k_e
    initial_speed_gain_1_s: float = 5.0  # k_a
    # h_0 also flies the reference's velocity and acceleration (k_r, k_rr): the kinematics of
    # the action, no model of the vehicle or the load (0, 0: steer towards the error only).
    initial_feedforward: float = 1.0  # k_r: h_0 also follows this fraction of r'
    initial_acceleration_feedforward: float = 1.0  # k_rr: and adds this fraction of r''
    initial_curvature: float = 0.2  # kappa
    # Keep only the Q-function terms even in (state, action): the plant and the reward look
    # the same mirrored along the axis (QuadraticBasis.symmetric_coupling).
    symmetric_basis: bool = True
    c_action: float = 0.01  # c1, per m/s^2
    c_error: float = 1.0  # c2, per m^2
    c_angle: float = 0.05  # c3, per rad^2
    # Typical magnitudes of [e_L, e_L', w, w', r', r'', v_sp, u_prev]
    # (m, m/s, m, m/s, m/s, m/s^2, m/s, m/s^2).
    state_scales: tuple[float, ...] = (0.2, 0.5, 0.1, 0.3, 0.5, 0.5, 0.5, 1.0)
    # u_prev in the state (the module docstring says why); False drops it (7 state functions).
    action_in_state: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_s) and 0.001 <= self.step_s <= 1.0):
            raise ValueError(f"step_s must be in [0.001, 1] s, got {self.step_s!r}")
        if not (math.isfinite(self.max_speed_m_s) and 0.0 < self.max_speed_m_s <= 5.0):
            raise ValueError(f"max_speed_m_s must be in (0, 5], got {self.max_speed_m_s!r}")
        if not (
            math.isfinite(self.max_acceleration_m_s2) and 0.0 < self.max_acceleration_m_s2 <= 10.0
        ):
            raise ValueError(
                f"max_acceleration_m_s2 must be in (0, 10], got {self.max_acceleration_m_s2!r}"
            )
        if not self.velocity_leak_s > 0.0:
            raise ValueError(f"velocity_leak_s must be > 0, got {self.velocity_leak_s!r}")
        for name in ("c_action", "c_error", "c_angle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if len(self.state_scales) != STATE_DIMENSION:
            raise ValueError(
                f"state_scales must have {STATE_DIMENSION} entries, got {len(self.state_scales)}"
            )


@dataclass(frozen=True)
class Observation:
    """What the agent measures each step (NED, SI)."""

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    load_position_ned_m: np.ndarray
    load_velocity_ned_m_s: np.ndarray


class TrackingEnvironment(Protocol):
    step_s: float
    cable_length_m: float
    hover_ned_m: tuple[float, float, float]

    def reset(self) -> Observation:
        """The vehicle hovering at ``hover_ned_m`` with the load at rest; t = 0."""
        ...

    def step(self, velocity_ne_m_s: np.ndarray, acceleration_ne_m_s2: np.ndarray) -> Observation:
        """Fly the (north, east) velocity setpoint with its acceleration feed-forward, altitude
        held, for ``step_s``."""
        ...


class PlantEnvironment:
    """``TrackingEnvironment`` on the in-process plant: hummingbird, slung load, cascade."""

    def __init__(
        self,
        params: QuadrotorParams = hummingbird,
        load: SlungLoad = REFERENCE_SLUNG_LOAD,
        step_s: float = 0.05,
        hover_ned_m: tuple[float, float, float] = HOVER_NED_M,
        controller: str = "cascade",
    ) -> None:
        self.vehicle = SimulatedVehicle(params, load, controller=controller)
        steps = step_s / self.vehicle.dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"step_s must be a multiple of {self.vehicle.dt_s} s, got {step_s}")
        self.plant_steps = round(steps)
        self.step_s = step_s
        self.cable_length_m = load.cable_length_m
        self.hover_ned_m = hover_ned_m
        self._setpoint = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)

    def reset(self) -> Observation:
        self.vehicle.reset(self.hover_ned_m)
        x = self.vehicle.plant.state_vector
        x[dyn.ROTOR0 : dyn.ROTOR0 + 4] = self.vehicle.plant.hover_rotor_speed_rad_s()
        sp = self._setpoint
        sp[:] = np.nan
        sp[ctl.SP_MODE] = float(ctl.SetpointMode.TRAJECTORY)
        sp[ctl.SP_THRUST] = 0.0
        sp[ctl.SP_YAW] = 0.0
        sp[ctl.SP_POS + 2] = self.hover_ned_m[2]
        sp[ctl.SP_VEL + 2] = 0.0
        self.vehicle.set_setpoint(sp)
        return self._observe()

    def step(self, velocity_ne_m_s: np.ndarray, acceleration_ne_m_s2: np.ndarray) -> Observation:
        sp = self._setpoint
        sp[ctl.SP_VEL : ctl.SP_VEL + 2] = velocity_ne_m_s
        sp[ctl.SP_ACC : ctl.SP_ACC + 2] = acceleration_ne_m_s2
        self.vehicle.set_setpoint(self._setpoint)
        self.vehicle.advance(self.plant_steps)
        return self._observe()

    def _observe(self) -> Observation:
        s = self.vehicle.state
        return Observation(
            s.t_s,
            np.array(s.position_ned_m),
            np.array(s.velocity_ned_m_s),
            np.array(s.load_position_ned_m),
            np.array(s.load_velocity_ned_m_s),
        )


def axis_states(
    observation: Observation,
    reference: LoadReference,
    t_s: float,
    velocity_setpoint: np.ndarray,
    previous_action: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per axis [e_L, e_L', w, w', r', r'', v_sp, u_prev] (rows north, east; u_prev is
    ``previous_action``, zero if None), the 3-D load error and the reference position."""
    r, r_dot, r_ddot = reference.sample(t_s)
    error = r - observation.load_position_ned_m
    error_rate = r_dot - observation.load_velocity_ned_m_s
    swing = observation.load_position_ned_m - observation.position_ned_m
    swing_rate = observation.load_velocity_ned_m_s - observation.velocity_ned_m_s
    states = np.column_stack(
        [
            error[:2],
            error_rate[:2],
            swing[:2],
            swing_rate[:2],
            r_dot[:2],
            r_ddot[:2],
            velocity_setpoint,
            np.zeros(2) if previous_action is None else previous_action,
        ]
    )
    return states, error, r


def reward(config: AgentConfig, u: float, state: np.ndarray, cable_length_m: float) -> float:
    """(6.6) on one axis, from the state after the step."""
    angle = math.asin(max(-1.0, min(1.0, state[2] / cable_length_m)))
    return -config.c_action * abs(u) - config.c_error * state[0] ** 2 - config.c_angle * angle**2


class LoadTrackingAgent:
    """Two LSPI learners (north, east) with the quadratic state basis."""

    def __init__(self, config: AgentConfig | None = None, seed: int | None = None) -> None:
        self.config = config or AgentConfig()
        c = self.config
        self.dimension = STATE_DIMENSION if c.action_in_state else STATE_DIMENSION - 1
        self.basis = QuadraticBasis(c.state_scales[: self.dimension])
        seeds = np.random.SeedSequence(seed).spawn(len(AXES))
        coupling = agent_coupling(c, self.basis)
        theta0 = initial_theta(c, self.basis)
        self.learners = [
            LSPI(
                self.basis,
                (-c.max_acceleration_m_s2, c.max_acceleration_m_s2),
                degree=c.degree,
                gamma=c.gamma,
                k_theta=c.k_theta,
                epsilon=c.epsilon,
                beta=c.beta,
                forgetting=c.forgetting,
                coupling=coupling,
                initial_theta=theta0,
                seed=int(s.generate_state(1)[0]),
            )
            for s in seeds
        ]


def initial_theta(config: AgentConfig, basis: QuadraticBasis) -> np.ndarray:
    """theta_0 of the LQ-coupled features for Q_0(s, u) = -kappa (u_bar - u_bar_0(s))^2 up to
    terms without u, so h_0 = u_0 = k_a (k_e e_L + k_r r' - v_sp) + k_rr r'': steer the velocity
    setpoint towards the load's error (k_r = k_rr = 0 by default; with both 1, h_0 also flies
    the reference's velocity and, since u is the setpoint's rate, its acceleration).
    Policy iteration on a linear-quadratic problem needs a stabilizing first
    policy (from a destabilizing one the exploration data run off to where the quadratic
    Q-function no longer fits and the iteration never recovers); this one knows nothing of the
    swing, the reference's motion or the vehicle's lag: those are what is learnt."""
    c = config
    kappa = c.initial_curvature
    coupling = agent_coupling(c, basis)
    # Where each psi_j's state functions sit in theta, and which they are.
    chosen = [list(range(m)) if isinstance(m, int) else list(m) for m in coupling]
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in chosen])]).astype(int)
    theta = np.zeros(int(offsets[-1]))
    if kappa == 0.0:
        return theta

    def at(j: int, function: int) -> int:
        return int(offsets[j]) + chosen[j].index(function)

    # -kappa u_bar^2 = -kappa (psi_2 + 1) / 2; 2 kappa u_bar u_bar_0(s) on the psi_1 block,
    # whose functions include s_i = x_i / scale_i (state function 1 + i).
    scale_to_bar = 1.0 / c.max_acceleration_m_s2
    gains = {
        0: c.initial_speed_gain_1_s * c.initial_error_gain_1_s,  # e_L
        4: c.initial_speed_gain_1_s * c.initial_feedforward,  # k_r r'
        5: c.initial_acceleration_feedforward,  # k_rr r''
        6: -c.initial_speed_gain_1_s,  # v_sp
    }
    for i, gain in gains.items():
        theta[at(1, 1 + i)] = 2.0 * kappa * gain * c.state_scales[i] * scale_to_bar
    theta[at(2, 0)] = -kappa / 2.0
    return theta


def agent_coupling(config: AgentConfig, basis: QuadraticBasis) -> tuple[int | tuple[int, ...], ...]:
    if config.symmetric_basis:
        return basis.symmetric_coupling(config.degree)
    return basis.lq_coupling(config.degree)


@dataclass
class TrackingLog:
    """One run, one row per step (after the step)."""

    t_s: np.ndarray
    reference_ned_m: np.ndarray  # (K, 3) load reference
    load_position_ned_m: np.ndarray  # (K, 3)
    position_ned_m: np.ndarray  # (K, 3) vehicle
    velocity_ned_m_s: np.ndarray  # (K, 3) vehicle
    actions_m_s2: np.ndarray  # (K, 2) the learners' actions
    velocity_setpoint_m_s: np.ndarray  # (K, 2) what the vehicle was told
    rewards: np.ndarray  # (K, 2)
    learner_step_s: np.ndarray  # (K, 2) act + observe time of each learner (wall clock)
    learner_cpu_s: np.ndarray  # (K, 2) the same in the thread's CPU time (immune to a busy host)
    initial_position_ned_m: np.ndarray  # (3,) vehicle at t = 0

    @property
    def load_error_m(self) -> np.ndarray:
        return np.linalg.norm(self.reference_ned_m - self.load_position_ned_m, axis=1)

    def tail(self, fraction: float = 0.2) -> slice:
        steps = len(self.t_s)
        return slice(steps - max(1, round(fraction * steps)), steps)

    def load_rms_error_m(self, fraction: float = 0.2) -> float:
        return float(np.sqrt(np.mean(self.load_error_m[self.tail(fraction)] ** 2)))

    def load_peak_error_m(self, fraction: float = 0.2) -> float:
        return float(np.max(self.load_error_m[self.tail(fraction)]))

    def learning_curve(self, window_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(window end times, RMS load error in each window)."""
        error = self.load_error_m
        n = len(error) // window_steps
        if n == 0:
            return np.array([self.t_s[-1]]), np.array([np.sqrt(np.mean(error**2))])
        blocks = error[: n * window_steps].reshape(n, window_steps)
        ends = self.t_s[window_steps - 1 :: window_steps][:n]
        return ends, np.sqrt(np.mean(blocks**2, axis=1))


def run_agent(
    environment: TrackingEnvironment,
    reference: LoadReference,
    agent: LoadTrackingAgent,
    steps: int,
    *,
    learn: bool = True,
    on_step: Callable[[int], None] | None = None,
) -> TrackingLog:
    """Fly ``steps`` steps from hover. ``learn``: Algorithm 1 (explore, observe, improve);
    else the greedy policy alone, nothing learnt (a replay of what was learnt)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    config = agent.config
    observation = environment.reset()
    initial = observation.position_ned_m.copy()
    t0 = observation.t_s
    log = _empty_log(steps, initial)
    u = np.zeros(2)
    v_sp = np.zeros(2)
    states, _, _ = axis_states(observation, reference, 0.0, v_sp)
    states = states[:, : agent.dimension]
    dt = environment.step_s
    leak = max(0.0, 1.0 - dt / config.velocity_leak_s)
    clock = time.perf_counter
    cpu_clock = time.thread_time
    for k in range(steps):
        for a, learner in enumerate(agent.learners):
            started, cpu_started = clock(), cpu_clock()
            u[a] = learner.act(states[a]) if learn else learner.greedy(states[a])
            log.learner_step_s[k, a] = clock() - started
            log.learner_cpu_s[k, a] = cpu_clock() - cpu_started
        v_sp = np.clip(v_sp * leak + u * dt, -config.max_speed_m_s, config.max_speed_m_s)
        observation = environment.step(v_sp, u)
        t = observation.t_s - t0
        next_states, _, r_position = axis_states(observation, reference, t, v_sp, u)
        next_states = next_states[:, : agent.dimension]
        for a, learner in enumerate(agent.learners):
            r = reward(config, float(u[a]), next_states[a], environment.cable_length_m)
            log.rewards[k, a] = r
            if learn:
                started, cpu_started = clock(), cpu_clock()
                learner.observe(states[a], float(u[a]), r, next_states[a])
                log.learner_step_s[k, a] += clock() - started
                log.learner_cpu_s[k, a] += cpu_clock() - cpu_started
        log.t_s[k] = t
        log.reference_ned_m[k] = r_position
        log.load_position_ned_m[k] = observation.load_position_ned_m
        log.position_ned_m[k] = observation.position_ned_m
        log.velocity_ned_m_s[k] = observation.velocity_ned_m_s
        log.actions_m_s2[k] = u
        log.velocity_setpoint_m_s[k] = v_sp
        states = next_states
        if on_step is not None:
            on_step(k)
    return log


def _empty_log(steps: int, initial: np.ndarray) -> TrackingLog:
    return TrackingLog(
        t_s=np.zeros(steps),
        reference_ned_m=np.zeros((steps, 3)),
        load_position_ned_m=np.zeros((steps, 3)),
        position_ned_m=np.zeros((steps, 3)),
        velocity_ned_m_s=np.zeros((steps, 3)),
        actions_m_s2=np.zeros((steps, 2)),
        velocity_setpoint_m_s=np.zeros((steps, 2)),
        rewards=np.zeros((steps, 2)),
        learner_step_s=np.zeros((steps, 2)),
        learner_cpu_s=np.zeros((steps, 2)),
        initial_position_ned_m=initial,
    )
