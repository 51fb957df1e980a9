"""Closed-loop eigenvalues at hover (Palunko section 4.1, figures 4.1 and 4.2).

The closed loop is linearized numerically as what it is, a sampled-data system: the map F from
(plant state, controller state) at one controller tick to the next (the law's update, then
``decimation`` RK4 steps of the plant with the rotor commands held, motor lag included). The
hover equilibrium s* = F(s*) is found by settling in simulation and polishing with Newton's
method; the Jacobian dF/ds comes from central differences. Its eigenvalues mu map to
continuous-time eigenvalues lambda = ln(mu) / T_controller, so "max Re(lambda) < 0" is the
usual stability test and the boundary is where it crosses 0.

Coordinates: position, velocity, attitude error (3, about the equilibrium quaternion), body
rates, rotor speeds, the load angles and rates with a slung load, and the controller's dynamic
states (integrators, previous samples of the derivative terms, lead-lag filters, the CoG
estimate). For adaptive-fl the estimate's z component is left out: it does not enter the hover
dynamics (r_G x e_z has no z part), so it is a pure integrator with eigenvalue 0 exactly.

``stability_grid`` sweeps the plant's CoG offset (along a direction) and its inertia (a scale
on the nominal; the controller keeps the nominal model) and reports max Re(lambda) over the
grid with the boundary where it crosses zero.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_link.analysis import scenarios
from sim_link.autopilot import controller as ctl
from sim_link.autopilot import law_common as lc
from sim_link.autopilot import laws
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import Load, LoadKind, QuadrotorParams, hummingbird

DEFAULT_INERTIA_SCALES = (0.1, 0.15, 0.2, 0.25, 0.35, 0.5, 1.0, 2.0, 3.0)


def _dynamic_controller_states(kind: ControllerKind) -> list[int]:
    """Controller-state entries that evolve (the rest are outputs or constant flags)."""
    if kind == ControllerKind.CASCADE:
        return [
            *range(ctl.CS_VEL_INT, ctl.CS_VEL_INT + 3),
            *range(ctl.CS_RATE_INT, ctl.CS_RATE_INT + 3),
            *range(ctl.CS_PREV_VEL, ctl.CS_PREV_VEL + 3),
            *range(ctl.CS_PREV_RATE, ctl.CS_PREV_RATE + 3),
        ]
    if kind == ControllerKind.LEAD_LAG:
        return list(range(lc.LS_LL_XI, lc.LS_LL_XI + 6))
    if kind == ControllerKind.ADAPTIVE_FL:
        return [lc.LS_COG_EST, lc.LS_COG_EST + 1]  # z: unobservable at hover, see module doc
    return []


@dataclass(frozen=True)
class Linearization:
    """Continuous-time eigenvalues of the closed loop at its hover equilibrium."""

    eigenvalues: np.ndarray  # complex, lambda = ln(mu) / T
    max_real_part: float
    equilibrium_residual: float  # |F(s*) - s*|, inf-norm
    equilibrium_found: bool

    @property
    def stable(self) -> bool:
        return self.equilibrium_found and self.max_real_part < 0.0


class _ClosedLoopMap:
    """F(s): one controller period of plant + law, in reduced coordinates."""

    def __init__(self, vehicle: SimulatedVehicle, x: np.ndarray, cs: np.ndarray) -> None:
        self.p = vehicle.plant.param_vector
        self.c = vehicle.controller_params
        self.sp = vehicle.setpoint.copy()
        self.dt = vehicle.dt_s
        self.decimation = vehicle.decimation
        self.slung = self.p[dyn.P_LOAD_MASS] > 0.0
        self.cs_index = np.array(_dynamic_controller_states(vehicle.controller), dtype=int)
        self.x_base = x.copy()
        self.cs_base = cs.copy()
        self.q_base = self.x_base[dyn.QW : dyn.QW + 4].copy()
        n_plant = 6 + 3 + 3 + 4 + (4 if self.slung else 0)
        self.n = n_plant + len(self.cs_index)
        # Finite-difference steps per coordinate (rotor speeds are ~10^3 rad/s).
        scale = np.full(self.n, 1e-6)
        scale[12:16] = 1e-3
        self.eps = scale

    def reduce(self, x: np.ndarray, cs: np.ndarray) -> np.ndarray:
        s = np.empty(self.n)
        s[0:6] = x[dyn.PX : dyn.VZ + 1]
        q = x[dyn.QW : dyn.QW + 4]
        qb = self.q_base
        # Attitude error: vector part of q_base^-1 (x) q, doubled (small-angle rotation vector).
        w = qb[0] * q[0] + qb[1] * q[1] + qb[2] * q[2] + qb[3] * q[3]
        vx = qb[0] * q[1] - qb[1] * q[0] - qb[2] * q[3] + qb[3] * q[2]
        vy = qb[0] * q[2] + qb[1] * q[3] - qb[2] * q[0] - qb[3] * q[1]
        vz = qb[0] * q[3] - qb[1] * q[2] + qb[2] * q[1] - qb[3] * q[0]
        sign = 1.0 if w >= 0.0 else -1.0
        s[6:9] = 2.0 * sign * np.array([vx, vy, vz])
        s[9:12] = x[dyn.WX : dyn.WZ + 1]
        s[12:16] = x[dyn.ROTOR0 : dyn.ROTOR0 + 4]
        k = 16
        if self.slung:
            s[16:20] = x[dyn.LOAD_PHI : dyn.LOAD_DTHETA + 1]
            k = 20
        s[k:] = cs[self.cs_index]
        return s

    def expand(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = self.x_base.copy()
        cs = self.cs_base.copy()
        x[dyn.PX : dyn.VZ + 1] = s[0:6]
        half = 0.5 * s[6:9]
        dq = np.array([math.sqrt(max(0.0, 1.0 - float(half @ half))), *half])
        qb = self.q_base
        x[dyn.QW] = qb[0] * dq[0] - qb[1] * dq[1] - qb[2] * dq[2] - qb[3] * dq[3]
        x[dyn.QX] = qb[0] * dq[1] + qb[1] * dq[0] + qb[2] * dq[3] - qb[3] * dq[2]
        x[dyn.QY] = qb[0] * dq[2] - qb[1] * dq[3] + qb[2] * dq[0] + qb[3] * dq[1]
        x[dyn.QZ] = qb[0] * dq[3] + qb[1] * dq[2] - qb[2] * dq[1] + qb[3] * dq[0]
        x[dyn.WX : dyn.WZ + 1] = s[9:12]
        x[dyn.ROTOR0 : dyn.ROTOR0 + 4] = s[12:16]
        k = 16
        if self.slung:
            x[dyn.LOAD_PHI : dyn.LOAD_DTHETA + 1] = s[16:20]
            k = 20
        cs[self.cs_index] = s[k:]
        return x, cs

    def __call__(self, s: np.ndarray) -> np.ndarray:
        x, cs = self.expand(s)
        laws.run_closed_loop(
            x, self.p, cs, self.c, self.sp, self.decimation, self.dt, self.decimation, 0
        )
        return self.reduce(x, cs)

    @property
    def period_s(self) -> float:
        return self.dt * self.decimation


def _jacobian(step: _ClosedLoopMap, s0: np.ndarray) -> np.ndarray:
    """dF/ds at ``s0`` by central differences."""
    jacobian = np.empty((step.n, step.n))
    for j in range(step.n):
        h = step.eps[j]
        plus = s0.copy()
        minus = s0.copy()
        plus[j] += h
        minus[j] -= h
        jacobian[:, j] = (step(plus) - step(minus)) / (2.0 * h)
    return jacobian


def _newton(step: _ClosedLoopMap) -> tuple[np.ndarray, float, np.ndarray]:
    """Equilibrium of ``step`` from its base state: Newton on F(s) - s = 0 with the
    finite-difference Jacobian. The first step from a settled state may overshoot on the slow
    modes, so the best iterate is kept, not the last. Returns (s*, residual, dF/ds at s*)."""
    s0 = step.reduce(step.x_base, step.cs_base)
    residual = float(np.max(np.abs(step(s0) - s0)))
    jacobian = _jacobian(step, s0)
    best, best_residual, best_jacobian = s0, residual, jacobian
    for _ in range(8):
        if not best_residual > 1e-12:
            break
        try:
            s0 = s0 + np.linalg.solve(jacobian - np.eye(step.n), -(step(s0) - s0))
        except np.linalg.LinAlgError:
            break
        residual = float(np.max(np.abs(step(s0) - s0)))
        if not np.isfinite(residual):
            break
        jacobian = _jacobian(step, s0)
        if residual < best_residual:
            best, best_residual, best_jacobian = s0, residual, jacobian
    return best, best_residual, best_jacobian


def linearize_hover(vehicle: SimulatedVehicle, *, settle_s: float = 4.0) -> Linearization:
    """Eigenvalues of the closed loop of ``vehicle`` about the equilibrium of its current
    setpoint. The equilibrium is polished with Newton's method from the state settled for
    ``settle_s``, or, when that diverged or oscillates (an unstable loop), from the state one
    controller tick after the start."""
    vehicle.advance(vehicle.decimation)  # prime the law (yaw hold, filters)
    fresh = (vehicle.state_vector.copy(), vehicle.controller_state.copy())
    vehicle.advance(round(settle_s / vehicle.dt_s))
    starts = [fresh]
    if np.all(np.isfinite(vehicle.state_vector)) and np.all(np.isfinite(vehicle.controller_state)):
        starts.insert(0, (vehicle.state_vector.copy(), vehicle.controller_state.copy()))
    best: tuple[_ClosedLoopMap, float, np.ndarray] | None = None
    for x, cs in starts:
        step = _ClosedLoopMap(vehicle, x, cs)
        _, residual, jacobian = _newton(step)
        if best is None or residual < best[1]:
            best = (step, residual, jacobian)
        if residual < 1e-10:
            break
    assert best is not None
    step, residual, jacobian = best
    mu = np.linalg.eigvals(jacobian).astype(complex)
    magnitude = np.maximum(np.abs(mu), 1e-12)
    lam = (np.log(magnitude) + 1j * np.angle(mu)) / step.period_s
    found = bool(np.isfinite(residual) and residual < 1e-6)
    return Linearization(
        eigenvalues=lam,
        max_real_part=float(np.max(lam.real)) if found else math.nan,
        equilibrium_residual=residual,
        equilibrium_found=found,
    )


def hover_eigenvalues(
    controller: ControllerKind | str,
    load: Load | None = None,
    *,
    params: QuadrotorParams = hummingbird,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    gains: ctl.ControllerGains | None = None,
    law_gains: LawGains | None = None,
    model_params: QuadrotorParams | None = None,
) -> Linearization:
    """Closed-loop eigenvalues of ``controller`` hovering at 1.5 m (free air)."""
    vehicle = scenarios.hovering_vehicle(
        controller,
        load,
        params=params,
        cog_offset_m=cog_offset_m,
        gains=gains,
        law_gains=law_gains,
        model_params=model_params,
    )
    return linearize_hover(vehicle)


def _crossing(values: Sequence[float], coordinates: Sequence[float]) -> float | None:
    """First coordinate where ``values`` (max real parts) go from < 0 to >= 0, interpolated."""
    for i in range(1, len(values)):
        a, b = values[i - 1], values[i]
        if not (math.isfinite(a) and math.isfinite(b)):
            continue
        if (a < 0.0) != (b < 0.0):
            fraction = a / (a - b)
            return float(coordinates[i - 1] + fraction * (coordinates[i] - coordinates[i - 1]))
    return None


def _eigen_list(lam: np.ndarray) -> list[list[float]]:
    order = np.argsort(-lam.real)
    return [[round(float(v.real), 6), round(float(v.imag), 6)] for v in lam[order]]


def stability_grid(
    controller: ControllerKind | str = ControllerKind.FL,
    *,
    load: LoadKind | str = LoadKind.NONE,
    cog_offsets_m: Sequence[float] | None = None,
    cog_direction: Sequence[float] = (1.0, 1.0, 0.0),
    inertia_scales: Sequence[float] | None = None,
    params: QuadrotorParams = hummingbird,
    gains: ctl.ControllerGains | None = None,
    law_gains: LawGains | None = None,
    plot_path: str | Path | None = None,
) -> dict[str, Any]:
    """max Re(lambda) of the hover closed loop over CoG offsets x inertia scales.

    The CoG sits at ``offset * cog_direction / |cog_direction|`` (body FRD); the plant's inertia
    (about the body origin) is ``scale * params.inertia_kg_m2`` while the controller keeps the
    nominal one. Grid points whose inertia about the CoG would not be positive definite are
    skipped (None). Returns the grid, the boundary (first CoG offset per inertia scale, and
    first inertia scale per CoG offset, where max Re crosses 0; None if it does not within the
    grid) and the nominal point's eigenvalues.
    """
    kind = ControllerKind.parse(controller)
    load_kind = scenarios.parse_load(load)
    offsets = list(cog_offsets_m) if cog_offsets_m is not None else list(np.linspace(0, 0.05, 11))
    scales = list(inertia_scales) if inertia_scales is not None else list(DEFAULT_INERTIA_SCALES)
    direction = np.asarray(cog_direction, dtype=float)
    if direction.shape != (3,) or not np.all(np.isfinite(direction)) or not direction.any():
        raise ValueError("cog_direction must be 3 finite numbers, not all zero")
    direction = direction / np.linalg.norm(direction)
    load_model = scenarios.scenario_load(load_kind)
    grid: list[list[float | None]] = []
    status: list[list[str]] = []
    eigenvalues: dict[tuple[int, int], np.ndarray] = {}
    for i, scale in enumerate(scales):
        ix, iy, iz = params.inertia_kg_m2
        plant = dataclasses.replace(params, inertia_kg_m2=(scale * ix, scale * iy, scale * iz))
        row: list[float | None] = []
        row_status: list[str] = []
        for j, offset in enumerate(offsets):
            cog = offset * direction
            inertia_g = np.diag(plant.inertia_kg_m2) - plant.mass_kg * (
                float(cog @ cog) * np.eye(3) - np.outer(cog, cog)
            )
            if np.any(np.linalg.eigvalsh(inertia_g) <= 0.0):
                row.append(None)
                row_status.append("unphysical")
                continue
            lin = hover_eigenvalues(
                kind,
                load_model,
                params=plant,
                cog_offset_m=tuple(cog),
                gains=gains,
                law_gains=law_gains,
                model_params=params,
            )
            if not lin.equilibrium_found:
                row.append(None)
                row_status.append("no_equilibrium")
                continue
            row.append(lin.max_real_part)
            row_status.append("stable" if lin.max_real_part < 0.0 else "unstable")
            eigenvalues[(i, j)] = lin.eigenvalues
        grid.append(row)
        status.append(row_status)
    nominal = hover_eigenvalues(kind, load_model, params=params, gains=gains, law_gains=law_gains)

    def clean(v: float | None) -> float:
        return math.nan if v is None else v

    result: dict[str, Any] = {
        "controller": kind.value,
        "load": load_kind.value,
        "cog_direction": [round(float(v), 6) for v in direction],
        "cog_offsets_m": [round(float(v), 6) for v in offsets],
        "inertia_scales": [round(float(v), 6) for v in scales],
        "max_real_part": [[None if v is None else round(v, 6) for v in row] for row in grid],
        "status": status,
        "boundary_cog_offset_m": [_crossing([clean(v) for v in row], offsets) for row in grid],
        "boundary_inertia_scale": [
            _crossing([clean(grid[i][j]) for i in range(len(scales))], scales)
            for j in range(len(offsets))
        ],
        "nominal": {
            "stable": nominal.stable,
            "max_real_part": round(nominal.max_real_part, 6),
            "equilibrium_residual": nominal.equilibrium_residual,
            "eigenvalues": _eigen_list(nominal.eigenvalues),
        },
    }
    if plot_path is not None:
        plot_stability(result, eigenvalues, plot_path)
        result["plot"] = str(plot_path)
    return result


def plot_stability(
    result: dict[str, Any], eigenvalues: dict[tuple[int, int], np.ndarray], path: str | Path
) -> None:
    """Eigenvalue loci over the CoG offset at nominal inertia (figure 4.1) and over the inertia
    at the slipped battery's offset (figure 4.2), and the map of max Re(lambda) with its zero
    contour."""
    from matplotlib.colors import TwoSlopeNorm

    from sim_link.analysis.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    offsets = result["cog_offsets_m"]
    scales = result["inertia_scales"]
    nominal_i = min(range(len(scales)), key=lambda i: abs(scales[i] - 1.0))
    battery = float(np.linalg.norm(scenarios.SLIPPED_BATTERY_COG_M))
    locus_j = min(range(len(offsets)), key=lambda j: abs(offsets[j] - battery))
    cmap = plt.get_cmap("viridis")
    for j, offset in enumerate(offsets):
        lam = eigenvalues.get((nominal_i, j))
        if lam is None:
            continue
        keep = lam.real > -60.0
        axes[0].scatter(
            lam.real[keep],
            lam.imag[keep],
            s=10,
            color=cmap(j / max(1, len(offsets) - 1)),
            label=f"{100 * offset:.1f} cm" if j % 2 == 0 else None,
        )
    axes[0].set_title(f"eigenvalues vs CoG offset (inertia x{scales[nominal_i]:g})")
    for i, scale in enumerate(scales):
        lam = eigenvalues.get((i, locus_j))
        if lam is None:
            continue
        keep = lam.real > -60.0
        axes[1].scatter(
            lam.real[keep],
            lam.imag[keep],
            s=10,
            color=cmap(i / max(1, len(scales) - 1)),
            label=f"x{scale:g}",
        )
    axes[1].set_title(f"eigenvalues vs inertia (CoG offset {100 * offsets[locus_j]:.1f} cm)")
    for ax in axes[:2]:
        ax.axvline(0.0, color="red", linewidth=0.8)
        ax.set_xlabel("Re [1/s]")
        ax.set_ylabel("Im [rad/s]")
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    values = np.array(
        [[math.nan if v is None else v for v in row] for row in result["max_real_part"]]
    )
    low = min(-1e-3, float(np.nanmin(values)))
    high = max(1e-3, float(np.nanmax(values)))
    mesh = axes[2].pcolormesh(
        100 * np.asarray(offsets),
        np.asarray(scales),
        values,
        shading="nearest",
        cmap="coolwarm",
        norm=TwoSlopeNorm(vmin=low, vcenter=0.0, vmax=high),
    )
    if np.nanmin(values) < 0.0 < np.nanmax(values):
        axes[2].contour(
            100 * np.asarray(offsets), np.asarray(scales), values, levels=[0.0], colors="black"
        )
    fig.colorbar(mesh, ax=axes[2], label="max Re(lambda) [1/s] (blank: no equilibrium / n/a)")
    axes[2].set_xlabel("CoG offset [cm]")
    axes[2].set_ylabel("plant inertia / nominal")
    axes[2].set_yscale("log")
    axes[2].set_title(f"{result['controller']}: max Re(lambda), boundary at 0")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
