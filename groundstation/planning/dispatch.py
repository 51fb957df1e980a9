"""One entry point for every planner, by name, as missions and the CLI choose them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from groundstation.planning.swing import PlanResult, SwingFreeProblem, TrackingModel
from sim_link.physics.params import Load, QuadrotorParams
from vehicle.interface import PolynomialTrajectory, SampledTrajectory, Trajectory

METHODS = ("cubic", "zv", "zvd", "dp", "nelder-mead")
DP_MODELS = ("kinematic", "closed-loop")


def plan_trajectory(
    method: str,
    start_ned_m: Sequence[float] | np.ndarray,
    waypoints_ned_m: Sequence[Sequence[float]] | np.ndarray,
    segment_duration_s: float,
    params: QuadrotorParams,
    load: Load | None,
    *,
    dp_model: str = "closed-loop",
    max_rollouts: int = 300,
    trajectory_id: str | None = None,
    tracking: TrackingModel | None = None,
) -> PlanResult:
    """Plan rest-to-rest through the waypoints with ``method`` for a vehicle ``params`` with
    ``load``. The trajectory ends at the last waypoint; the vehicle holds there. ``tracking``:
    the closed-loop DP's model of how the autopilot tracks (an identified one, see
    ``identify``; default: the stand-in's gains)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if dp_model not in DP_MODELS:
        raise ValueError(f"dp_model must be one of {', '.join(DP_MODELS)}, got {dp_model!r}")
    start = tuple(float(v) for v in start_ned_m)
    waypoints = tuple(tuple(float(v) for v in w) for w in waypoints_ned_m)
    problem = SwingFreeProblem(start, waypoints, segment_duration_s)  # type: ignore[arg-type]
    if method == "cubic":
        from groundstation.planning.cubic import cubic_chain

        result = PlanResult("cubic", cubic_chain(start, waypoints, segment_duration_s))
    elif load is None:
        raise ValueError(f"method {method} plans for a slung load; the mission has none")
    elif method in ("zv", "zvd"):
        from groundstation.planning.shaping import ShaperKind, plan_shaped
        from groundstation.planning.swing import LoadSwingModel

        model = LoadSwingModel.from_plant(params, load)
        result = plan_shaped(problem, model, ShaperKind(method))
    elif method == "dp" and dp_model == "closed-loop":
        from groundstation.planning.dp import plan_dp_closed_loop

        closed_loop = tracking or TrackingModel.from_plant(params, load)
        result = plan_dp_closed_loop(problem, closed_loop)
    elif method == "dp":
        from groundstation.planning.dp import plan_dp
        from groundstation.planning.swing import LoadSwingModel

        result = plan_dp(problem, LoadSwingModel.from_plant(params, load))
    else:
        from groundstation.planning.evaluate import InProcessPlant
        from groundstation.planning.nelder_mead import NelderMeadConfig, plan_nelder_mead

        result = plan_nelder_mead(
            problem, InProcessPlant(params, load), NelderMeadConfig(max_rollouts=max_rollouts)
        )
    if trajectory_id is not None:
        result = _renamed(result, trajectory_id)
    return result


def shifted(trajectory: Trajectory, offset_ned_m: Sequence[float] | np.ndarray) -> Trajectory:
    """The same trajectory translated by ``offset_ned_m`` (planners are translation invariant,
    so a plan made before take-off fits the point the vehicle actually reached)."""
    offset = np.asarray(offset_ned_m, dtype=float)
    if isinstance(trajectory, SampledTrajectory):
        return SampledTrajectory(
            trajectory.trajectory_id,
            trajectory.t_s,
            trajectory.position_ned_m + offset,
            trajectory.velocity_ned_m_s,
            trajectory.acceleration_ned_m_s2,
            trajectory.yaw_rad,
        )
    coefficients = np.array(trajectory.coefficients)
    coefficients[:, :3, 0] += offset
    return PolynomialTrajectory(trajectory.trajectory_id, trajectory.breaks_s, coefficients)


def _renamed(result: PlanResult, trajectory_id: str) -> PlanResult:
    from dataclasses import replace

    t = result.trajectory
    if isinstance(t, SampledTrajectory):
        renamed: SampledTrajectory | PolynomialTrajectory = SampledTrajectory(
            trajectory_id,
            t.t_s,
            t.position_ned_m,
            t.velocity_ned_m_s,
            t.acceleration_ned_m_s2,
            t.yaw_rad,
        )
    else:
        renamed = PolynomialTrajectory(trajectory_id, t.breaks_s, t.coefficients)
    return replace(result, trajectory=renamed)
