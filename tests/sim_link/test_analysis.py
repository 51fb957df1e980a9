"""The offline analyses: the CoG-step scenarios (Palunko 4.2.1), closed-loop stability at hover
(Palunko 4.1), self-tuning (Palunko 3.3), and their CLI glue."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_link.analysis import scenarios
from sim_link.analysis.cli import add_analyze_parsers, add_tune_parser
from sim_link.analysis.cog import cog_step
from sim_link.analysis.stability import hover_eigenvalues, stability_grid
from sim_link.analysis.tuning import load_gains, tune
from sim_link.autopilot.laws import ControllerKind
from sim_link.autopilot.lead_lag import LeadLagGains
from sim_link.physics import REFERENCE_SLUNG_LOAD, hummingbird
from sim_link.physics import dynamics as dyn

pytestmark = pytest.mark.untimed

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def adaptive_runs() -> dict[str, dict[str, Any]]:
    return {load: cog_step("adaptive-fl", load) for load in ("none", "slung", "fixed")}


@pytest.mark.parametrize("load", ["none", "slung"])
def test_adaptive_fl_meets_the_cog_step_targets(
    adaptive_runs: dict[str, dict[str, Any]], load: str
) -> None:
    result = adaptive_runs[load]
    assert result["stable"]
    assert result["cog_after_m"] == pytest.approx([0.02, 0.02, 0.0])
    assert result["position_error_rms_last_5s_m"] <= 0.05
    assert result["cog_estimate_error_fraction"] <= 0.2
    assert result["cog_estimate_max_abs_m"] <= 0.05


def test_off_centre_fixed_load_is_learnt_in_the_observable_axes(
    adaptive_runs: dict[str, dict[str, Any]],
) -> None:
    result = adaptive_runs["fixed"]
    assert result["stable"] and result["position_error_rms_last_5s_m"] <= 0.05
    # The combined CoG: the slipped battery plus 0.1 kg at (3, -3, 5) cm.
    load = scenarios.OFF_CENTRE_FIXED_LOAD
    expected = (0.5 * np.array([0.02, 0.02, 0.0]) + 0.1 * np.array(load.position_frd_m)) / 0.6
    assert result["cog_after_m"] == pytest.approx(list(expected), abs=1e-6)
    assert result["cog_estimate_error_fraction_xy"] <= 0.05
    # Its height does not enter the hover dynamics: the estimate of z stays put (reported).
    assert abs(result["cog_estimate_m"][2]) < 0.002
    assert result["cog_estimate_error_fraction"] > 0.2


def test_fl_and_lead_lag_fail_where_adaptive_fl_holds(
    adaptive_runs: dict[str, dict[str, Any]],
) -> None:
    reference = adaptive_runs["none"]["position_error_rms_last_5s_m"]
    for controller in ("fl", "lead-lag"):
        for load in ("none", "slung"):
            result = cog_step(controller, load)
            assert "cog_estimate_m" not in result
            failed = (not result["stable"]) or (
                result["position_error_rms_last_5s_m"] >= 10 * reference
            )
            assert failed, (controller, load, result)
    cascade = cog_step("cascade", "slung")
    assert cascade["stable"]


def test_cog_step_plots_palunkos_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "cog.png"
    result = cog_step("adaptive-fl", "none", duration_s=8.0, plot_path=path)
    assert result["plot"] == str(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("controller", [k.value for k in ControllerKind])
def test_nominal_hover_is_stable(controller: str) -> None:
    lin = hover_eigenvalues(controller)
    assert lin.equilibrium_found and lin.equilibrium_residual < 1e-9
    assert lin.stable and lin.max_real_part < -0.1
    with_load = hover_eigenvalues(controller, REFERENCE_SLUNG_LOAD)
    assert with_load.stable


def test_linearization_predicts_the_growth_in_simulation() -> None:
    """Cross-check: an unstable point's max Re(lambda) is the rate a tiny perturbation grows."""
    ixx, iyy, izz = hummingbird.inertia_kg_m2
    plant = dataclasses.replace(hummingbird, inertia_kg_m2=(0.1 * ixx, 0.1 * iyy, 0.1 * izz))
    lin = hover_eigenvalues("lead-lag", params=plant, model_params=hummingbird)
    assert lin.max_real_part > 3.0
    vehicle = scenarios.hovering_vehicle("lead-lag", params=plant, model_params=hummingbird)
    vehicle.advance(vehicle.decimation)
    vehicle.state_vector[dyn.WX] += 1e-7
    amplitude = []
    for _ in range(300):
        vehicle.advance(vehicle.decimation)
        amplitude.append(abs(vehicle.state_vector[dyn.WX]) + abs(vehicle.state_vector[dyn.WY]))
    t = 0.004 * np.arange(1, 301)
    a = np.array(amplitude)
    early = a[(t > 0.4) & (t < 0.6)].max()
    late = a[(t > 1.0) & (t < 1.2)].max()
    assert np.log(late / early) / 0.6 == pytest.approx(lin.max_real_part, rel=0.1)


def test_stability_grid_finds_the_boundary(tmp_path: Path) -> None:
    plot = tmp_path / "stability.png"
    pytest.importorskip("matplotlib")
    result = stability_grid(
        "lead-lag",
        cog_offsets_m=[0.0, 0.02, 0.035],
        inertia_scales=[0.2, 1.0],
        plot_path=plot,
    )
    assert result["status"][1] == ["stable", "stable", "stable"]
    assert result["status"][0][0] == "stable" and result["status"][0][2] == "unstable"
    # A CoG offset destabilizes the light vehicle (fig. 4.1), more inertia restores it (4.2).
    assert 0.005 < result["boundary_cog_offset_m"][0] < 0.03
    assert result["boundary_cog_offset_m"][1] is None
    assert 0.2 < result["boundary_inertia_scale"][2] < 1.0
    assert result["nominal"]["stable"]
    assert plot.read_bytes()[:4] == b"\x89PNG"
    cascade = stability_grid("cascade", cog_offsets_m=[0.0, 0.02], inertia_scales=[1.0])
    assert cascade["nominal"]["stable"] and cascade["status"] == [["stable", "stable"]]


def test_tune_reduces_the_cost_and_keeps_the_loop_stable(tmp_path: Path) -> None:
    output = tmp_path / "gains.json"
    result = tune("lead-lag", axes=["roll", "x"], max_evaluations_per_axis=25, output_path=output)
    assert result["cost_after"] < result["cost_before"]
    assert result["stable"]
    assert [a["axis"] for a in result["axes"]] == ["roll", "x"]
    for axis in result["axes"]:
        assert axis["cost_after"] <= axis["cost_before"]
    kind, gains = load_gains(output)
    assert kind == ControllerKind.LEAD_LAG and isinstance(gains, LeadLagGains)
    assert gains.roll.pole_rad_s > gains.roll.zero_rad_s
    assert gains.pitch == LeadLagGains().pitch  # untouched axes keep their design
    assert hover_eigenvalues("lead-lag", law_gains=gains).stable  # independent of tune's check
    cascade = tune("cascade", axes=["z"], max_evaluations_per_axis=20)
    assert cascade["cost_after"] < cascade["cost_before"] and cascade["stable"]
    with pytest.raises(ValueError, match="tune supports"):
        tune("fl")
    with pytest.raises(ValueError, match="unknown axis"):
        tune("cascade", axes=["roll"])


def _parser() -> argparse.ArgumentParser:
    """The umbrella CLI's shape: ``analyze`` with kinds, and top-level commands."""
    parser = argparse.ArgumentParser(prog="loadlift")
    commands = parser.add_subparsers(dest="command", required=True)
    analyze = commands.add_parser("analyze")
    kinds = analyze.add_subparsers(dest="analyze_kind", required=True)
    add_analyze_parsers(kinds)
    add_tune_parser(commands)
    return parser


def _run(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> tuple[int, dict[str, Any] | None, str]:
    args = _parser().parse_args(argv)
    code = args.handler(args)
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    payload = json.loads(lines[-1]) if "--json" in argv and code == 0 else None
    return code, payload, captured.err


def test_cli_glue_under_an_argparse_tree(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, payload, _ = _run(["analyze", "cog", "--controller", "adaptive-fl", "--json"], capsys)
    assert code == 0 and payload is not None
    assert payload["controller"] == "adaptive-fl" and payload["load"] == "none"
    assert payload["cog_estimate_error_fraction"] <= 0.2
    gains = tmp_path / "tuned.json"
    code, payload, _ = _run(
        [
            "tune",
            "--controller",
            "cascade",
            "--axes",
            "z",
            "--max-evaluations",
            "8",
            "--json",
            "--output",
            str(gains),
        ],
        capsys,
    )
    assert code == 0 and payload is not None and payload["output"] == str(gains)
    assert json.loads(gains.read_text())["controller"] == "cascade"
    code, _, err = _run(["tune", "--controller", "lead-lag", "--axes", "bogus"], capsys)
    assert code == 2 and "unknown axis bogus" in err
    with pytest.raises(SystemExit):
        _parser().parse_args(["analyze", "cog", "--controller", "pid"])


def test_stability_cli_prints_the_grid_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, payload, _ = _run(["analyze", "stability", "--controller", "cascade", "--json"], capsys)
    assert code == 0 and payload is not None
    assert payload["nominal"]["stable"]
    assert len(payload["max_real_part"]) == len(payload["inertia_scales"])


@pytest.mark.integration  # the module as a process
def test_module_entry_point_runs_headless() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sim_link.analysis", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0
    assert "cog" in result.stdout and "stability" in result.stdout and "tune" in result.stdout
