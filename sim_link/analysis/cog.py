"""A CoG change in flight (Palunko section 4.2.1, figures 4.4-4.6): hover, let the battery slip,
measure how each controller copes.

``cog_step`` flies the slipping-battery scenario (``scenarios``) with any controller and load and
returns the numbers; ``fly_cog_step`` returns the time series, ``plot_cog_step`` draws them as
Palunko's figures (position, attitude, CoG and its estimate).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_link.analysis import scenarios
from sim_link.autopilot import law_common as lc
from sim_link.autopilot.controller import ControllerGains
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import LoadKind

STABLE_POSITION_ERROR_M = 3.0  # "sane bound": beyond this the run counts as lost
STABLE_TILT_RAD = math.radians(60.0)
DIVERGED_POSITION_ERROR_M = 20.0  # the run stops here


@dataclass(frozen=True)
class CogStepRun:
    """Time series of one CoG-step flight, sampled every ``sample_period_s``."""

    controller: ControllerKind
    load: LoadKind
    step_time_s: float
    t_s: np.ndarray  # (n,)
    position_ned_m: np.ndarray  # (n, 3)
    reference_ned_m: np.ndarray  # (3,)
    euler_rad: np.ndarray  # (n, 3) roll, pitch, yaw
    attitude_reference_rad: np.ndarray | None  # (n, 3), laws that keep one (not the cascade)
    cog_true_m: np.ndarray  # (n, 3) body FRD
    cog_estimate_m: np.ndarray | None  # (n, 3), adaptive-fl only
    diverged_at_s: float | None


def fly_cog_step(
    controller: ControllerKind | str,
    load: LoadKind | str = LoadKind.NONE,
    *,
    cog_after_m: Sequence[float] = scenarios.SLIPPED_BATTERY_COG_M,
    step_time_s: float = 5.0,
    duration_s: float = 15.0,
    altitude_m: float = scenarios.HOVER_ALTITUDE_M,
    sample_period_s: float = 0.01,
    gains: ControllerGains | None = None,
    law_gains: LawGains | None = None,
) -> CogStepRun:
    """Hover at ``altitude_m``; at ``step_time_s`` the vehicle's own CoG moves to
    ``cog_after_m`` (a slipping battery; with the fixed load the combined CoG moves)."""
    kind = ControllerKind.parse(controller)
    load_kind = scenarios.parse_load(load)
    vehicle = scenarios.hovering_vehicle(
        kind,
        scenarios.scenario_load(load_kind),
        gains=gains,
        law_gains=law_gains,
        altitude_m=altitude_m,
    )
    steps_per_sample = max(1, round(sample_period_s / vehicle.dt_s))
    samples = round(duration_s / (steps_per_sample * vehicle.dt_s))
    step_sample = round(step_time_s / (steps_per_sample * vehicle.dt_s))
    reference = np.array([0.0, 0.0, -altitude_m])
    t = np.empty(samples)
    position = np.empty((samples, 3))
    euler = np.empty((samples, 3))
    att_ref = np.empty((samples, 3))
    cog_true = np.empty((samples, 3))
    cog_est = np.empty((samples, 3))
    x = vehicle.state_vector
    cs = vehicle.controller_state
    diverged_at: float | None = None
    n = samples
    for k in range(samples):
        if k == step_sample:
            vehicle.set_cog_offset(cog_after_m)
        vehicle.advance(steps_per_sample)
        t[k] = vehicle.t_s
        position[k] = x[dyn.PX : dyn.PX + 3]
        lc.euler_zyx(x[dyn.QW : dyn.QW + 4], euler[k])
        att_ref[k] = cs[lc.LS_ATT_REF : lc.LS_ATT_REF + 3]
        cog_true[k] = vehicle.cog_offset_m
        cog_est[k] = cs[lc.LS_COG_EST : lc.LS_COG_EST + 3]
        error = float(np.linalg.norm(position[k] - reference))
        if not (np.all(np.isfinite(x)) and error < DIVERGED_POSITION_ERROR_M):
            diverged_at = float(t[k])
            n = k + 1
            break
    keeps_reference = kind != ControllerKind.CASCADE
    return CogStepRun(
        controller=kind,
        load=load_kind,
        step_time_s=step_sample * steps_per_sample * vehicle.dt_s,
        t_s=t[:n],
        position_ned_m=position[:n],
        reference_ned_m=reference,
        euler_rad=euler[:n],
        attitude_reference_rad=att_ref[:n] if keeps_reference else None,
        cog_true_m=cog_true[:n],
        cog_estimate_m=cog_est[:n] if kind == ControllerKind.ADAPTIVE_FL else None,
        diverged_at_s=diverged_at,
    )


def _round(value: float | None, digits: int = 6) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def summarize(run: CogStepRun, duration_s: float) -> dict[str, Any]:
    """The numbers of a run (see ``cog_step``)."""
    error = np.linalg.norm(run.position_ned_m - run.reference_ned_m, axis=1)
    finite = bool(np.all(np.isfinite(error)))
    after = error[run.t_s >= run.step_time_s - 1e-9]
    window = error[run.t_s >= duration_s - 5.0 - 1e-9] if run.diverged_at_s is None else error[:0]
    tilt = np.arccos(np.clip(np.cos(run.euler_rad[:, 0]) * np.cos(run.euler_rad[:, 1]), -1, 1))
    stable = (
        run.diverged_at_s is None
        and finite
        and float(np.max(error)) <= STABLE_POSITION_ERROR_M
        and float(np.max(tilt)) <= STABLE_TILT_RAD
    )
    result: dict[str, Any] = {
        "controller": run.controller.value,
        "load": run.load.value,
        "step_time_s": _round(run.step_time_s, 3),
        "duration_s": _round(duration_s, 3),
        "cog_before_m": [_round(v) for v in run.cog_true_m[0]],
        "cog_after_m": [_round(v) for v in run.cog_true_m[-1]],
        "position_error_max_after_step_m": _round(float(np.max(after))) if after.size else None,
        "position_error_rms_last_5s_m": (
            _round(float(np.sqrt(np.mean(window**2)))) if window.size else None
        ),
        "tilt_max_deg": _round(math.degrees(float(np.max(tilt))), 3),
        "stable": bool(stable),
        "diverged_at_s": _round(run.diverged_at_s, 3),
    }
    if run.cog_estimate_m is not None:
        estimate = run.cog_estimate_m[-1]
        true = run.cog_true_m[-1]
        norm = float(np.linalg.norm(true))
        norm_xy = float(np.linalg.norm(true[:2]))
        result["cog_estimate_m"] = [_round(v) for v in estimate]
        result["cog_estimate_error_fraction"] = (
            _round(float(np.linalg.norm(estimate - true)) / norm, 4) if norm > 0 else None
        )
        # r_G,z does not enter the hover torque, so only x and y are observable in hover.
        result["cog_estimate_error_fraction_xy"] = (
            _round(float(np.linalg.norm(estimate[:2] - true[:2])) / norm_xy, 4)
            if norm_xy > 0
            else None
        )
        result["cog_estimate_max_abs_m"] = _round(float(np.max(np.abs(run.cog_estimate_m))))
    return result


def cog_step(
    controller: ControllerKind | str,
    load: LoadKind | str = LoadKind.NONE,
    *,
    cog_after_m: Sequence[float] = scenarios.SLIPPED_BATTERY_COG_M,
    step_time_s: float = 5.0,
    duration_s: float = 15.0,
    altitude_m: float = scenarios.HOVER_ALTITUDE_M,
    gains: ControllerGains | None = None,
    law_gains: LawGains | None = None,
    plot_path: str | Path | None = None,
) -> dict[str, Any]:
    """The slipping-battery scenario with ``controller`` and ``load`` (none, fixed, slung).

    Returns ``position_error_max_after_step_m`` (largest distance from the hover point after the
    step), ``position_error_rms_last_5s_m`` (RMS over the last 5 s, t in [10, 15] s of the
    default 15 s run), ``stable`` (no NaN, the error stayed below 3 m and the tilt below 60
    degrees), the true CoG before and after, and for adaptive-fl the estimate at the end with
    ``cog_estimate_error_fraction`` = |estimate - true| / |true| (and the same for x, y alone).
    With ``plot_path`` it also draws Palunko's figures 4.4-4.6 there (PNG).
    """
    run = fly_cog_step(
        controller,
        load,
        cog_after_m=cog_after_m,
        step_time_s=step_time_s,
        duration_s=duration_s,
        altitude_m=altitude_m,
        gains=gains,
        law_gains=law_gains,
    )
    result = summarize(run, duration_s)
    if plot_path is not None:
        plot_cog_step(run, plot_path)
        result["plot"] = str(plot_path)
    return result


def plot_cog_step(run: CogStepRun, path: str | Path) -> None:
    """Position, attitude and CoG (true and estimated) over time, as Palunko's figures
    4.4-4.6."""
    from sim_link.analysis.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    colors = ("tab:blue", "tab:orange", "tab:green")
    for i, (name, color) in enumerate(zip(("north", "east", "down"), colors, strict=True)):
        deviation = 100 * (run.position_ned_m[:, i] - run.reference_ned_m[i])
        axes[0].plot(run.t_s, deviation, color=color, label=name)
    axes[0].set_ylabel("position - hover point, NED [cm]")
    axes[0].legend(loc="best", fontsize=8)
    for i, (name, color) in enumerate(zip(("roll", "pitch", "yaw"), colors, strict=True)):
        axes[1].plot(run.t_s, np.degrees(run.euler_rad[:, i]), color=color, label=name)
        if run.attitude_reference_rad is not None:
            axes[1].plot(
                run.t_s,
                np.degrees(run.attitude_reference_rad[:, i]),
                color=color,
                linestyle=":",
                linewidth=0.8,
            )
    axes[1].set_ylabel("attitude [deg]")
    axes[1].legend(loc="best", fontsize=8)
    for i, (name, color) in enumerate(zip(("x_G", "y_G", "z_G"), colors, strict=True)):
        axes[2].plot(
            run.t_s, 100 * run.cog_true_m[:, i], color=color, linestyle="--", label=f"{name} true"
        )
        if run.cog_estimate_m is not None:
            axes[2].plot(run.t_s, 100 * run.cog_estimate_m[:, i], color=color, label=f"{name} est.")
    axes[2].set_ylabel("CoG, body FRD [cm]")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(loc="best", fontsize=8, ncol=2)
    for ax in axes:
        ax.axvline(run.step_time_s, color="grey", linewidth=0.8)
        ax.grid(True, alpha=0.3)
    fig.suptitle(
        f"CoG step at t = {run.step_time_s:g} s: {run.controller.value}, load {run.load.value}"
    )
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
