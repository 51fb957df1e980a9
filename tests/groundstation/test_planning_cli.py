"""``plan swing-free`` and ``analyze psd`` through their argparse front ends."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.analysis.psd import LoadAngleLog, load_angle_power, read_log, write_log
from groundstation.planning.cli_plan import add_analyze_parser, add_plan_parser

pytestmark = pytest.mark.untimed


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="loadlift")
    commands = parser.add_subparsers(dest="command", required=True)
    add_plan_parser(commands)
    add_analyze_parser(commands)
    args = parser.parse_args(argv)
    return int(args.handler(args))


def last_json(capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    lines = capsys.readouterr().out.strip().splitlines()
    return json.loads(lines[-1])


def test_plan_swing_free_reports_the_residual_against_the_cubic(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert (
        run(["plan", "swing-free", "--method", "zvd", "--json", "--save-logs", str(tmp_path)]) == 0
    )
    summary = last_json(capsys)
    for key in (
        "residual_swing_deg",
        "cubic_residual_swing_deg",
        "residual_ratio",
        "plan_time_s",
        "iterations",
        "rollouts",
    ):
        assert key in summary
    assert summary["method"] == "zvd"
    assert 0.0 < float(summary["residual_ratio"]) < 0.5
    assert summary["residual_ratio"] == pytest.approx(
        float(summary["residual_swing_deg"]) / float(summary["cubic_residual_swing_deg"]),
        rel=1e-3,
    )
    # The saved logs feed `analyze psd`: the shaped move leaves less swing power after it ends.
    assert (
        run(
            [
                "analyze",
                "psd",
                str(tmp_path / "cubic.csv"),
                str(tmp_path / "zvd.csv"),
                "--start-s",
                "5.5",
                "--json",
            ]
        )
        == 0
    )
    psd = last_json(capsys)
    assert float(psd["theta_power_ratio"]) < 0.1


def test_plan_with_a_wrong_cable_length_and_the_cubic_itself(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert run(["plan", "swing-free", "--method", "cubic", "--json"]) == 0
    assert last_json(capsys)["residual_ratio"] == 1.0
    assert (
        run(["plan", "swing-free", "--method", "zv", "--cable-length-error", "0.2", "--json"]) == 0
    )
    summary = last_json(capsys)
    assert summary["cable_length_error"] == 0.2
    assert float(summary["residual_ratio"]) < 1.0


@pytest.mark.parametrize(
    "argv",
    [
        ["--duration-s", "0"],
        ["--distance-m", "nan"],
        ["--cable-length-error", "-1"],
        ["--max-rollouts", "3"],
    ],
)
def test_plan_rejects_bad_input(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    assert run(["plan", "swing-free", "--method", "zv", *argv]) == 2
    assert "error" in capsys.readouterr().err


def test_plan_plot_writes_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "plan.png"
    assert run(["plan", "swing-free", "--method", "dp", "--plot", str(path)]) == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "residual_ratio" in capsys.readouterr().out


def test_total_power_of_a_sinusoid_is_half_its_squared_amplitude() -> None:
    t = np.arange(0.0, 60.0, 0.01)
    amplitude_deg = 3.0
    log = LoadAngleLog(
        t,
        np.radians(1.0) * np.sin(2 * math.pi * 0.3 * t),
        np.radians(amplitude_deg) * np.sin(2 * math.pi * 0.7 * t),
    )
    phi, theta = load_angle_power(log)
    assert phi.total_power_deg2 == pytest.approx(0.5, rel=0.02)
    assert theta.total_power_deg2 == pytest.approx(amplitude_deg**2 / 2, rel=0.02)
    assert theta.peak_frequency_hz == pytest.approx(0.7, abs=0.1)


def test_logs_round_trip_as_csv_and_npz(tmp_path: Path) -> None:
    t = np.linspace(0.0, 2.0, 101)
    phi, theta = 0.01 * np.sin(t), 0.02 * np.cos(t)
    write_log(tmp_path / "a.csv", t, phi, theta)
    np.savez(tmp_path / "a.npz", t=t, phi=phi, theta=theta)
    for name in ("a.csv", "a.npz"):
        log = read_log(tmp_path / name)
        np.testing.assert_allclose(log.theta_rad, theta, rtol=1e-8)
        assert len(log.between(0.5, 1.5).t_s) == 51


def test_analyze_rejects_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("time,roll\n0,1\n")
    assert run(["analyze", "psd", str(bad)]) == 2
    assert "t,phi,theta" in capsys.readouterr().err
    words = tmp_path / "words.csv"
    words.write_text("t,phi,theta\n" + "0,a,b\n" * 10)
    assert run(["analyze", "psd", str(words)]) == 2
    assert run(["analyze", "psd", str(tmp_path / "missing.csv")]) == 2


def test_shared_payload_nelder_mead_beats_the_cubic(capsys: pytest.CaptureFixture[str]) -> None:
    # A short learning budget: the full one (150 rollouts) is the benchmark figure.
    argv = ["plan", "swing-free", "--payload", "shared", "--vehicles", "3"]
    assert run([*argv, "--method", "nelder-mead", "--max-rollouts", "40", "--json"]) == 0
    summary = last_json(capsys)
    assert summary["payload"] == "shared" and summary["vehicles"] == 3
    assert summary["rollouts"] <= 40
    assert 0.0 < float(summary["residual_ratio"]) < 0.2  # 0.067
    assert float(summary["cubic_residual_swing_deg"]) > 0.5


def test_shared_payload_refuses_the_model_based_planners(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert run(["plan", "swing-free", "--payload", "shared", "--method", "dp"]) == 2
    assert "--payload shared takes --method cubic or nelder-mead" in capsys.readouterr().err
