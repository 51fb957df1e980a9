"""Entry points as a user runs them: separate processes, clear errors, clean exits."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_sim_link_help_names_the_ports() -> None:
    result = run("-m", "sim_link", "--help")
    assert result.returncode == 0
    assert "14540" in result.stdout and "--vehicles" in result.stdout


def test_sim_link_rejects_bad_arguments_naming_the_field() -> None:
    result = run("-m", "sim_link", "--vehicles", "0")
    assert result.returncode == 2
    assert "vehicles must be 1..16" in result.stderr
    result = run("-m", "sim_link", "--speed", "nan")
    assert result.returncode == 2 and "speed" in result.stderr
    result = run("-m", "sim_link", "--cable-length-m", "0", "--duration-s", "1")
    assert result.returncode == 2 and "cable_length_m must be > 0" in result.stderr


def test_sim_link_runs_headless_for_a_duration_and_exits_cleanly(tmp_path: Path) -> None:
    result = run(
        "-m",
        "sim_link",
        "--duration-s",
        "0.5",
        "--speed",
        "5",
        "--offboard-port-base",
        "19540",
        "--local-port-base",
        "19580",
        "--gcs-local-port-base",
        "19570",
        "--gcs-port",
        "19550",
    )
    assert result.returncode == 0, result.stderr
    assert "stopped at t=0.50" in result.stderr


def test_sim_link_stops_on_sigint() -> None:
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_link",
            "--offboard-port-base",
            "19640",
            "--local-port-base",
            "19680",
            "--gcs-local-port-base",
            "19670",
            "--gcs-port",
            "19650",
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stderr is not None
        assert process.stderr.readline().startswith("sim_link: preparing the plant")
        ready = process.stderr.readline()
        assert ready.startswith("sim_link: 1 vehicle(s)") and "; ready after " in ready
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=10) == 0
        assert "stopped at" in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_busy_port_gives_an_actionable_error() -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(("0.0.0.0", 0))
        port = blocker.getsockname()[1]
        result = run("-m", "sim_link", "--local-port-base", str(port), "--duration-s", "0.1")
    assert result.returncode == 1
    assert f"cannot bind UDP 0.0.0.0:{port}" in result.stderr
    assert "another sim_link or PX4 SITL" in result.stderr


def test_bench_plant_prints_one_json_object() -> None:
    result = run(
        "-m", "groundstation", "bench", "plant", "--json", "--steps", "5000", "--batch", "8"
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    for key in (
        "plant_steps_per_s",
        "batch_vehicle_steps_per_s",
        "rk4_vs_dop853_max_position_error_m",
    ):
        assert key in report
    assert report["plant_steps_per_s"] > 0
    assert report["rk4_vs_dop853_max_position_error_m"] < 1e-4


def test_each_benchmark_takes_only_its_own_options() -> None:
    from groundstation.cli import build_parser

    parser = build_parser()
    soak = parser.parse_args(["bench", "soak", "--vehicles", "2", "--soak-s", "5", "--json"])
    assert (soak.target, soak.vehicles, soak.soak_s, soak.json) == ("soak", 2, 5.0, True)
    faults = parser.parse_args(["bench", "link-faults", "--loss", "10"])
    assert (faults.target, faults.loss, faults.latency_ms) == ("link-faults", 10.0, 50.0)
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "plant", "--loss", "10"])  # a link-faults option
    help_text = run("-m", "groundstation", "bench", "fuzz", "--help").stdout
    assert "--live-cases" in help_text and "--soak-s" not in help_text


def test_bench_and_run_input_errors_name_the_option_and_the_command() -> None:
    batch = run("-m", "groundstation", "bench", "plant", "--batch", "0")
    assert batch.returncode == 2
    assert "loadlift bench plant: error: --batch must be in [1, 4096], got 0" in batch.stderr
    loss = run("-m", "groundstation", "bench", "link-faults", "--loss", "150")
    assert loss.returncode == 2 and "--loss must be in [0.0, 100.0]" in loss.stderr
    wrong = run("-m", "groundstation", "bench", "plant", "--loss", "5")
    assert wrong.returncode == 2
    assert "usage: loadlift bench plant" in wrong.stderr
    assert "unrecognized arguments: --loss 5" in wrong.stderr
    nothing = run("-m", "groundstation", "run")
    assert nothing.returncode == 2 and "name one mission" in nothing.stderr
