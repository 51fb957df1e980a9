"""``loadlift learn lspi|nelder-mead``: the command-line edge of the load-tracking learners
(Palunko chapter 6). Both learn in-process against the full sim_link plant (quadrotor, 0.1 kg load
on 0.6 m, PX4-like cascade) from hover 1.5 m up; the load's reference is centred under the
hover point. The last stdout line is one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

HOVER_NED_M = (0.0, 0.0, -1.5)
DEFAULT_STEPS = {"line": 800, "lissajous": 10_000}


def add_learn_parser(subparsers: Any) -> None:
    """Register ``learn lspi`` and ``learn nelder-mead`` on an ``argparse`` subparsers object."""
    learn = subparsers.add_parser(
        "learn", help="learn load trajectory tracking (Palunko chapter 6: LSPI, Nelder-Mead)"
    )
    kinds = learn.add_subparsers(dest="learn_kind", required=True, metavar="METHOD")

    lspi = kinds.add_parser(
        "lspi",
        help="online least-squares policy iteration, one learner per axis (Algorithm 1)",
        description=(
            "Learn online, in-process against the plant as fast as it runs: one LSPI learner "
            "per horizontal axis adds its action to the hovering vehicle's reference so that "
            "the load follows REFERENCE. Prints the load's RMS and peak error over the last "
            "20% of the steps and the learner's time per step."
        ),
    )
    lspi.add_argument("--reference", choices=["line", "lissajous"], default="line")
    lspi.add_argument(
        "--steps",
        type=int,
        default=None,
        help="learning steps of --step-s (line 800, lissajous 10000)",
    )
    lspi.add_argument("--seed", type=int, default=0, help="the learners' random generator")
    lspi.add_argument(
        "--gamma", type=float, default=None, help="discount factor (AgentConfig: 0.95)"
    )
    lspi.add_argument("--k-theta", type=int, default=7, help="policy improvement interval")
    lspi.add_argument(
        "--beta", type=float, default=None, help="beta_Gamma, the prior's weight (AgentConfig: 1)"
    )
    lspi.add_argument(
        "--epsilon",
        type=float,
        nargs=3,
        default=None,
        metavar=("INITIAL", "DECAY", "FLOOR"),
        help="exploration max(FLOOR, INITIAL * DECAY^k) (AgentConfig: 0.15 0.99 0.005)",
    )
    lspi.add_argument(
        "--max-acceleration",
        type=float,
        default=None,
        help="action bounds +- this, m/s^2 (AgentConfig: 2)",
    )
    lspi.add_argument(
        "--h0-feedforward",
        type=float,
        default=None,
        help="the first policy also flies this fraction of the load reference's velocity and "
        "acceleration (AgentConfig: 1; 0 is a naive h_0 that only steers towards the error)",
    )
    lspi.add_argument(
        "--basis",
        choices=["symmetric", "lq"],
        default=None,
        help="Q-function terms: those of a linear-quadratic Q even in (state, action) "
        "(AgentConfig: symmetric; the plant and reward mirror onto themselves), or all of "
        "them (lq)",
    )
    lspi.add_argument(
        "--no-action-in-state",
        action="store_true",
        help="leave the previous action out of each axis's state (AgentConfig: in it; the "
        "vehicle's tilt lags the action, so without it the learnt Q-function is biased)",
    )
    lspi.add_argument(
        "--step-s",
        type=float,
        default=None,
        help="learner step (AgentConfig: 0.05 s; Palunko's 50 Hz is 0.02)",
    )
    lspi.add_argument("--plot", type=Path, default=None, metavar="PATH.png")
    lspi.add_argument(
        "--save-policy", type=Path, default=None, metavar="PATH.npz", help="both learners"
    )
    lspi.add_argument(
        "--save-trajectory",
        type=Path,
        default=None,
        metavar="PATH.json",
        help="fly the learnt greedy policy once more and save the vehicle's trajectory "
        "(positions relative to hover) for `loadlift sitl --trajectory`",
    )
    lspi.add_argument(
        "--trajectory-s",
        type=float,
        default=None,
        help="length of the saved trajectory (one period)",
    )
    lspi.add_argument(
        "--online",
        action="store_true",
        help="learn through the running stack instead: sim_link and a vehicle process of "
        "their own, the learner streaming one setpoint offset per step to the hovering vehicle "
        "at the vehicle's real rate (--step-s defaults to 0.02 s, 50 Hz)",
    )
    lspi.add_argument(
        "--logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --online: where the processes' logs go (default: a new temporary folder)",
    )
    lspi.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    lspi.set_defaults(handler=run_learn_lspi)

    nm = kinds.add_parser(
        "nelder-mead",
        help="unconstrained Nelder-Mead over the vehicle trajectory's Taylor coefficients (6.1)",
        description=(
            "Learn a 10th-order polynomial vehicle trajectory along the reference line that "
            "minimizes the time-weighted load tracking error (6.1) over one period, each "
            "candidate flown on the plant."
        ),
    )
    nm.add_argument("--reference", choices=["line"], default="line")
    nm.add_argument("--max-rollouts", type=int, default=300, help="plant flights allowed")
    nm.add_argument("--plot", type=Path, default=None, metavar="PATH.png")
    nm.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    nm.set_defaults(handler=run_learn_nelder_mead)


def _progress(description: str, total: int, enabled: bool) -> Any:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn(description),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=True,
    )


ONLINE_STEP_S = 0.02  # the vehicle's offboard rate, 50 Hz (Palunko learned at 50 Hz)


def run_learn_lspi(args: argparse.Namespace) -> int:
    if getattr(args, "online", False):
        if args.save_trajectory is not None:
            print(
                "loadlift learn lspi: error: --save-trajectory replays the policy on the "
                "in-process plant; drop --online to use it",
                file=sys.stderr,
            )
            return 2
        from groundstation.learning.online import OnlineError, OnlineStack

        try:
            with OnlineStack(args.logs) as stack:
                return _learn_lspi(args, stack)
        except OnlineError as failure:
            print(f"loadlift learn lspi --online: {failure}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("loadlift learn lspi --online: interrupted", file=sys.stderr)
            return 130
    return _learn_lspi(args, None)


def _learn_lspi(args: argparse.Namespace, stack: Any) -> int:
    import numpy as np
    from rich.console import Console

    from groundstation.learning.agent import (
        AgentConfig,
        LoadTrackingAgent,
        PlantEnvironment,
        run_agent,
    )
    from groundstation.learning.lspi import EpsilonDecay
    from groundstation.learning.references import make_reference

    steps = args.steps if args.steps is not None else DEFAULT_STEPS[args.reference]
    try:
        if not 10 <= steps <= 1_000_000:
            raise ValueError(f"--steps must be in [10, 1000000], got {steps}")
        overrides: dict[str, Any] = {"k_theta": args.k_theta}
        if args.gamma is not None:
            overrides["gamma"] = args.gamma
        if getattr(args, "beta", None) is not None:
            overrides["beta"] = args.beta
        if getattr(args, "epsilon", None) is not None:
            overrides["epsilon"] = EpsilonDecay(*args.epsilon)
        if getattr(args, "max_acceleration", None) is not None:
            overrides["max_acceleration_m_s2"] = args.max_acceleration
        if getattr(args, "basis", None) is not None:
            overrides["symmetric_basis"] = args.basis == "symmetric"
        if getattr(args, "no_action_in_state", False):
            overrides["action_in_state"] = False
        if getattr(args, "h0_feedforward", None) is not None:
            overrides["initial_feedforward"] = args.h0_feedforward
            overrides["initial_acceleration_feedforward"] = args.h0_feedforward
        if args.step_s is not None:
            overrides["step_s"] = args.step_s
        elif stack is not None:
            overrides["step_s"] = ONLINE_STEP_S
        config = AgentConfig(**overrides)
        agent = LoadTrackingAgent(config, seed=args.seed)
    except ValueError as failure:
        print(f"loadlift learn lspi: error: {failure}", file=sys.stderr)
        return 2
    environment: Any
    if stack is None:
        environment = PlantEnvironment(step_s=config.step_s, hover_ned_m=HOVER_NED_M)
        hover = HOVER_NED_M
    else:
        from groundstation.learning.online import VEHICLE_ID, StackEnvironment
        from sim_link.physics.params import REFERENCE_SLUNG_LOAD

        try:
            environment = StackEnvironment(
                stack.link,
                VEHICLE_ID,
                config.step_s,
                REFERENCE_SLUNG_LOAD.cable_length_m,
                check_alive=stack.check_children,
            )
        except ValueError as failure:
            print(f"loadlift learn lspi --online: error: {failure}", file=sys.stderr)
            return 2
        Console(stderr=True).print(
            f"online: sim_link and vehicle {VEHICLE_ID} started, taking off (logs: {stack.logs})"
        )
        stack.take_off()
        hover = environment.prepare()
    # The load's reference is centred under the hover point.
    center = (hover[0], hover[1], hover[2] + environment.cable_length_m)
    reference = make_reference(args.reference, center)

    console = Console(stderr=True)
    update_every = max(1, steps // 200)
    started = time.perf_counter()
    with _progress("learning (LSPI)", steps, console.is_terminal) as progress:
        task = progress.add_task("learn", total=steps, status="")

        def on_step(k: int) -> None:
            if (k + 1) % update_every == 0 or k + 1 == steps:
                eps = agent.learners[0].exploration_probability()
                progress.update(task, completed=k + 1, status=f"epsilon {eps:.3f}")

        try:
            log = run_agent(environment, reference, agent, steps, on_step=on_step)
        except ValueError as failure:  # the plant left the learnable region (non-finite)
            print(f"loadlift learn lspi: learning failed: {failure}", file=sys.stderr)
            return 1
        finally:
            if stack is not None:
                environment.stop()
    wall_s = time.perf_counter() - started

    learner_ms = log.learner_step_s * 1e3
    window = max(1, steps // 40)
    curve_t, curve_rms = log.learning_curve(window)
    summary: dict[str, Any] = {
        "method": "lspi",
        "reference": args.reference,
        "steps": steps,
        "seed": args.seed,
        "step_s": config.step_s,
        "beta": config.beta,
        "epsilon": [config.epsilon.initial, config.epsilon.decay, config.epsilon.floor],
        "max_acceleration_m_s2": config.max_acceleration_m_s2,
        "h0_feedforward": [config.initial_feedforward, config.initial_acceleration_feedforward],
        "basis": "symmetric" if config.symmetric_basis else "lq",
        "action_in_state": config.action_in_state,
        "load_rms_error_m": round(log.load_rms_error_m(), 4),
        "load_peak_error_m": round(log.load_peak_error_m(), 4),
        "learner_step_ms": round(float(np.mean(learner_ms)), 4),
        "learner_step_ms_p99": round(float(np.percentile(learner_ms, 99)), 4),
        "learner_step_cpu_ms": round(float(np.mean(log.learner_cpu_s)) * 1e3, 4),
        "first_window_rms_error_m": round(float(curve_rms[0]), 4),
        "improvements": agent.learners[0].improvements,
        "final_epsilon": round(agent.learners[0].exploration_probability(), 6),
        "wall_s": round(wall_s, 2),
        "online": stack is not None,
        "learning_curve_rms_m": [round(float(v), 4) for v in curve_rms],
        "learning_curve_window_steps": window,
    }
    if stack is None:
        # The learnt greedy policy alone, from hover: one period to settle, then as long as
        # the learning's last 20 % -- what learning left, without the exploration in that tail.
        measured = len(log.t_s[log.tail()])
        settle = round(reference.period_s / config.step_s)
        greedy = run_agent(environment, reference, agent, settle + measured, learn=False)
        fraction = measured / (settle + measured)
        summary["greedy_load_rms_error_m"] = round(greedy.load_rms_error_m(fraction), 4)
        summary["greedy_load_peak_error_m"] = round(greedy.load_peak_error_m(fraction), 4)
    else:
        summary.update(_online_summary(environment, stack, steps, wall_s))
    if args.save_policy is not None:
        try:
            policy_files = _save_policy(args.save_policy, agent, args.reference)
        except OSError as failure:
            print(
                f"loadlift learn lspi: cannot write {args.save_policy}: {failure}", file=sys.stderr
            )
            return 1
        summary["policy"] = policy_files
    if args.save_trajectory is not None:
        seconds = args.trajectory_s if args.trajectory_s is not None else reference.period_s
        if not (math.isfinite(seconds) and 1.0 <= seconds <= 600.0):
            print(
                f"loadlift learn lspi: --trajectory-s must be in [1, 600], got {seconds}",
                file=sys.stderr,
            )
            return 2
        from groundstation.learning.flown import greedy_trajectory, save_trajectory

        replay = run_agent(
            environment, reference, agent, round(seconds / config.step_s), learn=False
        )
        learned = greedy_trajectory(replay, f"lspi-{args.reference}")
        try:
            save_trajectory(args.save_trajectory, learned, replay, args.reference)
        except OSError as failure:
            print(
                f"loadlift learn lspi: cannot write {args.save_trajectory}: {failure}",
                file=sys.stderr,
            )
            return 1
        summary["trajectory"] = str(args.save_trajectory)
        summary["trajectory_load_rms_error_m"] = round(replay.load_rms_error_m(1.0), 4)
        summary["trajectory_resimulated_max_deviation_m"] = round(
            resimulated_deviation_m(learned), 4
        )
        summary["trajectory_limits_error"] = _limits_error(learned)
    if args.plot is not None:
        try:
            plot_lspi(args.plot, log, curve_t, curve_rms, args.reference)
        except OSError as failure:
            print(f"loadlift learn lspi: cannot write {args.plot}: {failure}", file=sys.stderr)
            return 1
        summary["plot"] = str(args.plot)
    _print(summary, args.json)
    return 0


def _online_summary(environment: Any, stack: Any, steps: int, wall_s: float) -> dict[str, Any]:
    """What the live run adds: its real rate, missed ticks, and the vehicle's own counts of
    the offsets it took and refused during this run."""
    from groundstation.learning.online import VEHICLE_ID

    status = stack.link.status(VEHICLE_ID)
    totals = status.counters if status is not None else {}
    before = environment.counters_at_start
    counters = {name: totals.get(name, 0) - before.get(name, 0) for name in totals}
    return {
        "rate_hz": round(steps / wall_s, 2) if wall_s > 0 else None,
        "late_steps": environment.late_steps,
        "repeated_telemetry_samples": environment.repeated_samples,
        "hover_ned_m": [round(v, 3) for v in environment.hover_ned_m],
        "vehicle_offsets_accepted": counters.get("offsets_accepted", 0),
        "vehicle_offsets_rejected": counters.get("offsets_rejected", 0),
        "vehicle_offsets_late": counters.get("offsets_late", 0),
        "vehicle_mode_after": status.mode.name if status is not None else None,
        "vehicle_offsets_state": status.offsets if status is not None else "",
        "logs": str(stack.logs),
    }


def resimulated_deviation_m(trajectory: Any) -> float:
    """Fly the saved trajectory on the in-process plant as the vehicle process flies one
    (position, velocity, acceleration setpoints) and return the largest distance from the
    path it predicts: what `loadlift sitl --trajectory` should reproduce."""
    import numpy as np

    from groundstation.planning.evaluate import InProcessPlant
    from vehicle.interface import SampledTrajectory

    moved = SampledTrajectory(
        trajectory.trajectory_id,
        trajectory.t_s,
        trajectory.position_ned_m + np.array(HOVER_NED_M),
        trajectory.velocity_ned_m_s,
        trajectory.acceleration_ned_m_s2,
    )
    (flight,) = InProcessPlant().evaluate([moved], hold_s=0.0)
    moving = flight.t_s <= moved.duration_s
    predicted = np.array([moved.sample(float(t)).position_ned_m for t in flight.t_s[moving]])
    return float(np.max(np.linalg.norm(flight.position_ned_m[moving] - predicted, axis=1)))


def _limits_error(trajectory: Any) -> str | None:
    """Why a vehicle with the default limits would refuse the trajectory (None: it would not)."""
    from groundstation.planning.evaluate import limits_violation
    from vehicle.interface import Limits

    return limits_violation(trajectory, Limits())


def _save_policy(path: Path, agent: Any, reference: str) -> list[str]:
    """One file per axis learner (PATH.north.npz, PATH.east.npz); returns their paths."""
    from groundstation.learning.agent import AXES

    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for axis, learner in zip(AXES, agent.learners, strict=True):
        target = path.with_name(f"{path.stem}.{axis}{path.suffix or '.npz'}")
        learner.save(target, metadata={"axis": axis, "reference": reference})
        written.append(str(target))
    return written


def run_learn_nelder_mead(args: argparse.Namespace) -> int:
    from rich.console import Console

    from groundstation.learning.nelder_mead_tracking import LineTrackingProblem, learn_line_tracking
    from groundstation.learning.references import make_reference
    from sim_link.physics.params import REFERENCE_SLUNG_LOAD

    if not 20 <= args.max_rollouts <= 100_000:
        print(
            f"loadlift learn nelder-mead: error: --max-rollouts must be in [20, 100000], "
            f"got {args.max_rollouts}",
            file=sys.stderr,
        )
        return 2
    center = (HOVER_NED_M[0], HOVER_NED_M[1], HOVER_NED_M[2] + REFERENCE_SLUNG_LOAD.cable_length_m)
    problem = LineTrackingProblem(make_reference(args.reference, center), HOVER_NED_M)
    console = Console(stderr=True)
    started = time.perf_counter()
    with _progress("learning (Nelder-Mead)", args.max_rollouts, console.is_terminal) as progress:
        task = progress.add_task("learn", total=args.max_rollouts, status="")

        def on_rollout(count: int, best: float) -> None:
            progress.update(task, completed=count, status=f"V {best:.2e} m^2")

        result = learn_line_tracking(problem, args.max_rollouts, on_rollout=on_rollout)
    summary: dict[str, Any] = {
        "method": "nelder-mead",
        "reference": args.reference,
        "load_rms_error_m": round(result.load_rms_error_m, 4),
        "initial_load_rms_error_m": round(result.initial_load_rms_error_m, 4),
        "load_rms_error_last_20pct_m": round(result.load_rms_error_last_fifth_m, 4),
        "cost_m2": result.cost,
        "initial_cost_m2": result.initial_cost,
        "iterations": result.iterations,
        "rollouts": result.rollouts,
        "taylor_coefficients": [float(f"{v:.6g}") for v in result.taylor_coefficients],
        "period_s": problem.period_s,
        "wall_s": round(time.perf_counter() - started, 2),
    }
    if args.plot is not None:
        try:
            plot_nelder_mead(args.plot, result)
        except OSError as failure:
            print(
                f"loadlift learn nelder-mead: cannot write {args.plot}: {failure}", file=sys.stderr
            )
            return 1
        summary["plot"] = str(args.plot)
    _print(summary, args.json)
    return 0


def _print(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    for key, value in summary.items():
        print(f"{key:32s} {value}")


def plot_lspi(path: Path, log: Any, curve_t: Any, curve_rms: Any, reference: str) -> None:
    """Learning curve, load error, and the load against its reference in the plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(11, 8))
    curve, error, plane, vehicle = axes.ravel()
    curve.plot(curve_t, curve_rms, "o-", ms=3)
    curve.set_xlabel("time [s]")
    curve.set_ylabel("RMS load error per window [m]")
    curve.set_title("learning curve")
    curve.grid(alpha=0.3)
    error.plot(log.t_s, log.load_error_m, lw=0.8)
    tail = log.tail()
    error.axvspan(log.t_s[tail][0], log.t_s[-1], color="tab:green", alpha=0.1, label="last 20%")
    error.set_xlabel("time [s]")
    error.set_ylabel("|e_L| [m]")
    error.legend()
    error.grid(alpha=0.3)
    plane.plot(log.reference_ned_m[tail, 1], log.reference_ned_m[tail, 0], "k--", label="reference")
    plane.plot(log.load_position_ned_m[tail, 1], log.load_position_ned_m[tail, 0], label="load")
    plane.set_xlabel("east [m]")
    plane.set_ylabel("north [m]")
    plane.set_title("load, last 20%")
    plane.axis("equal")
    plane.legend()
    plane.grid(alpha=0.3)
    vehicle.plot(log.position_ned_m[tail, 1], log.position_ned_m[tail, 0], color="tab:orange")
    vehicle.set_xlabel("east [m]")
    vehicle.set_ylabel("north [m]")
    vehicle.set_title("vehicle, last 20%")
    vehicle.axis("equal")
    vehicle.grid(alpha=0.3)
    figure.suptitle(f"Online LSPI load tracking: {reference}")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_nelder_mead(path: Path, result: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(9, 6.5))
    d = result.direction_ned
    top.plot(result.t_s, result.reference_ned_m @ d, "k--", label="load reference")
    top.plot(result.t_s, result.load_position_ned_m @ d, label="load")
    top.plot(result.t_s, result.vehicle_position_ned_m @ d, label="vehicle")
    top.set_ylabel("along the line [m]")
    top.legend()
    top.grid(alpha=0.3)
    bottom.plot(
        result.t_s, result.initial_load_error_m, color="tab:gray", label="start (reference)"
    )
    bottom.plot(result.t_s, result.load_error_m, label="learned")
    bottom.set_ylabel("|e_L| [m]")
    bottom.set_xlabel("time [s]")
    bottom.legend()
    bottom.grid(alpha=0.3)
    figure.suptitle("Nelder-Mead load tracking (Palunko 6.1)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
