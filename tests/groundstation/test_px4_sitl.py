"""Finding and laying out real PX4 for ``loadlift sitl --autopilot px4``: what is refused
before anything starts, and the instance slots. (Real PX4 flies in
tests/integration/test_px4_hil.py.)"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation import px4_sitl

ROOT = Path(__file__).resolve().parents[2]


def _sitl(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    environment = {k: v for k, v in os.environ.items() if k != px4_sitl.PX4_DIR_ENV}
    return subprocess.run(
        [sys.executable, "-m", "groundstation", "sitl", *args],
        cwd=ROOT,
        env={**environment, **(env or {})},
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_no_px4_build_given_says_where_to_point() -> None:
    result = _sitl("--autopilot", "px4")
    assert result.returncode == 2
    assert "--px4-dir" in result.stderr and "LOADLIFT_PX4_DIR" in result.stderr
    assert "bin/px4" in result.stderr


def test_a_folder_that_is_not_a_px4_build_is_refused(tmp_path: Path) -> None:
    result = _sitl("--autopilot", "px4-sih", "--px4-dir", str(tmp_path))
    assert result.returncode == 2
    assert "is not a PX4 SITL build" in result.stderr and "bin/px4" in result.stderr
    from_env = _sitl("--autopilot", "px4", env={px4_sitl.PX4_DIR_ENV: str(tmp_path)})
    assert from_env.returncode == 2 and "$LOADLIFT_PX4_DIR" in from_env.stderr


def _fake_build(folder: Path) -> Path:
    (folder / "bin").mkdir()
    (folder / "etc" / "init.d-posix").mkdir(parents=True)
    (folder / "etc" / "init.d-posix" / "rcS").write_text("")
    px4 = folder / "bin" / "px4"
    px4.write_text("#!/bin/sh\nexit 1\n")
    px4.chmod(0o755)
    return folder


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["--autopilot", "px4", "--fault", "motor:vehicle=1,index=0@t=5"], "sim_link"),
        (["--autopilot", "px4", "--mavlink-signing"], "sim_link"),
        (["--autopilot", "px4-sih", "--mission", "consensus-payload"], "SIH flies no load"),
        (["--autopilot", "px4-sih", "--sensor-noise", "0"], "--autopilot px4"),
        (["--autopilot", "px4", "--sensor-noise", "-1"], "--sensor-noise must be in [0, 100]"),
        (["--autopilot", "sim_link"], "--px4-dir is for --autopilot px4"),
    ],
)
def test_what_the_backend_cannot_do_is_refused_before_anything_starts(
    tmp_path: Path, args: list[str], reason: str
) -> None:
    build = _fake_build(tmp_path)
    result = _sitl("--px4-dir", str(build), *args)
    assert result.returncode == 2, result.stderr
    assert reason in result.stderr, result.stderr


def test_find_px4_dir_accepts_a_build_layout(tmp_path: Path) -> None:
    build = _fake_build(tmp_path)
    assert px4_sitl.find_px4_dir(build) == build.resolve()
    (build / "bin" / "px4").chmod(0o644)
    with pytest.raises(px4_sitl.Px4Error, match="not executable"):
        px4_sitl.find_px4_dir(build)


def test_instance_slots_skip_busy_ports() -> None:
    # The port is bound inside this test's own reservation: no other run's PX4 is on it.
    with px4_sitl.reserve_instances(2) as ours:
        base = ours.base
        holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            holder.bind(("0.0.0.0", px4_sitl.OFFBOARD_PORT_BASE + base))
            moved = px4_sitl.free_instance_base(2)  # the ports alone: another run's locks aside
            assert base not in (moved, moved + 1)
            ports = [p for i in range(moved, moved + 2) for _, _, p in px4_sitl.instance_ports(i)]
            assert px4_sitl.OFFBOARD_PORT_BASE + base not in ports
        finally:
            holder.close()
    with pytest.raises(px4_sitl.Px4Error, match="not 11"):
        px4_sitl.free_instance_base(11)


def test_slots_held_by_another_process_are_skipped_until_it_ends() -> None:
    """Two runs choosing at once: PX4 binds its ports seconds after the start, so only the
    slot locks keep the second run off the first one's instances."""
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from groundstation import px4_sitl; "
            "slots = px4_sitl.reserve_instances(2); print(slots.base, flush=True); "
            "sys.stdin.read()",
        ],
        cwd=px4_sitl.REPO_ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdin is not None
        held = int(holder.stdout.readline())
        assert px4_sitl.free_instance_base(2) <= held  # its ports are still free
        with px4_sitl.reserve_instances(2) as ours:
            assert {ours.base, ours.base + 1}.isdisjoint({held, held + 1})
            with pytest.raises(px4_sitl.Px4Error, match="held by another loadlift run"):
                px4_sitl.reserve_instances(px4_sitl.MAX_INSTANCES)
    finally:
        if holder.stdin is not None:
            holder.stdin.close()
        holder.wait(timeout=10)
    assert holder.returncode == 0


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["--seed", "3"], "--seed applies only with --hil"),
        (["--sensor-noise", "0"], "--sensor-noise applies only with --hil"),
        (["--hil", "--seed", "-3"], "seed must be a whole number >= 0"),
        (["--hil", "--vehicles", "11"], "1..10 with --hil"),
        (["--hil", "--controller", "fl"], "--controller does not apply with --hil"),
        (["--hil", "--frames", "shared"], "--frames does not apply with --hil"),
    ],
)
def test_sim_link_hil_options_are_checked(args: list[str], reason: str) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sim_link", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert reason in result.stderr, result.stderr
