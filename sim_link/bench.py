"""``loadlift bench plant``: how fast the plant runs, with the controller in the loop."""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np
from scipy.integrate import solve_ivp

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import BatchRollout, SimulatedVehicle, trajectory_setpoints
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird
from sim_link.physics.plant import Plant


def reference_maneuver_positions(
    sample_period_s: float, hold_s: float = 5.0, distance_m: float = 2.0, duration_s: float = 4.0
) -> np.ndarray:
    """(samples, 3) positions of the reference maneuver: 1.5 m up, a cubic 2 m north in 4 s,
    then hold."""
    t = np.arange(0.0, duration_s + hold_s, sample_period_s)
    s = np.clip(t / duration_s, 0.0, 1.0)
    north = distance_m * (3 * s**2 - 2 * s**3)
    return np.column_stack([north, np.zeros_like(t), np.full_like(t, -1.5)])


def bench_plant(steps: int = 120_000, batch: int = 256, repeats: int = 3) -> dict[str, object]:
    """Measure single-vehicle and batched closed-loop step rates (best of ``repeats``)."""
    vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
    vehicle.reset((0.0, 0.0, -1.5))
    setpoint = trajectory_setpoints(np.array([2.0, 0.0, -1.5]))
    vehicle.set_setpoint(setpoint)
    vehicle.advance(1000)  # compile (or load the cache) outside the timing

    single = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        vehicle.advance(steps)
        single = max(single, steps / (time.perf_counter() - start))

    # As the world runs it: one 4 ms chunk per tick, Python in between.
    chunk = vehicle.decimation
    ticks = steps // chunk // 4
    start = time.perf_counter()
    for _ in range(ticks):
        vehicle.advance(chunk)
    chunked = ticks * chunk / (time.perf_counter() - start)

    plant = Plant(hummingbird, REFERENCE_SLUNG_LOAD)
    plant.reset((0.0, 0.0, -1.5))
    hover = [plant.hover_rotor_speed_rad_s()] * 4
    python_steps = 20_000
    start = time.perf_counter()
    for _ in range(python_steps):
        plant.step_motors(hover)
    python_api = python_steps / (time.perf_counter() - start)

    rollout = BatchRollout(hummingbird, REFERENCE_SLUNG_LOAD, sample_period_s=0.02)
    positions = reference_maneuver_positions(0.02)
    references = np.broadcast_to(
        trajectory_setpoints(positions), (batch, *positions.shape[:1], ctl.NSP)
    )
    rollout.fly(references[:2].copy())  # compile
    batched = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        log = rollout.fly(references.copy())
        elapsed = time.perf_counter() - start
        batched = max(batched, batch * positions.shape[0] * rollout.steps_per_sample / elapsed)
    residual = float(
        np.degrees(np.max(np.abs(log[0, -250:, ctl.LOG_LOAD_ANGLES : ctl.LOG_LOAD_ANGLES + 2])))
    )

    return {
        "benchmark": "plant",
        "plant_steps_per_s": round(single),
        "world_chunked_steps_per_s": round(chunked),
        "python_api_steps_per_s": round(python_api),
        "batch_vehicle_steps_per_s": round(batched),
        "batch_rollouts": batch,
        "dt_s": vehicle.dt_s,
        "controller_rate_hz": 1.0 / (vehicle.dt_s * vehicle.decimation),
        "reference_maneuver_residual_swing_deg": round(residual, 3),
        "rk4_vs_dop853_max_position_error_m": _accuracy_check(),
        "targets": {"plant_steps_per_s": 60_000, "batch_vehicle_steps_per_s": 500_000},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }


def _accuracy_check(duration_s: float = 2.0) -> float:
    """Max position error (vehicle and load) of the plant's RK4 at 1 ms against DOP853 at
    rtol 1e-10 on the same equations, under a time-varying wrench."""
    plant = Plant(hummingbird, REFERENCE_SLUNG_LOAD, ground_z_ned_m=None)
    plant.reset((0.0, 0.0, -10.0), load_angles_rad=(0.2, -0.1))
    x0 = plant.state_vector.copy()
    p = plant.param_vector
    hover = (p[dyn.P_MASS] + p[dyn.P_LOAD_MASS]) * p[dyn.P_GRAVITY]

    def wrench(t: float) -> np.ndarray:
        return np.array(
            [
                hover * (1.0 + 0.2 * math.sin(3.0 * t)),
                2e-3 * math.sin(5.0 * t),
                1e-3 * math.cos(4.0 * t),
                0.0,
            ]
        )

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        out = np.empty(dyn.NX)
        dyn.derivative(x, p, dyn.INPUT_WRENCH, wrench(t), out)
        return out

    steps = round(duration_s / plant.dt_s)
    error = 0.0
    reference = solve_ivp(
        rhs, (0.0, duration_s), x0, method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True
    )
    pos = np.empty(3)
    vel = np.empty(3)
    ref_pos = np.empty(3)
    for k in range(steps):
        t = k * plant.dt_s
        # The wrench is sampled at the step start: a zero-order hold, like a controller.
        u = wrench(t + 0.5 * plant.dt_s)
        plant.step_wrench(float(u[0]), (float(u[1]), float(u[2]), float(u[3])))
    x_ref = reference.sol(duration_s)
    dyn.load_kinematics(plant.state_vector, p, pos, vel)
    dyn.load_kinematics(x_ref, p, ref_pos, vel)
    error = max(
        float(np.max(np.abs(plant.state_vector[:3] - x_ref[:3]))),
        float(np.max(np.abs(pos - ref_pos))),
    )
    return error
