"""Process, port and waiting helpers shared by every test: one copy of each.

Ports: every port a test picks comes from ``free_udp_port_block`` or ``free_tcp_port``. They
hand out ports below Linux's ephemeral range (32768-60999), so no unrelated socket is given
one, far from PX4 SITL's fixed ports (4560+i, 13030-18580), never the same port twice in a
test session, and, under pytest-xdist, each worker from its own slice of the range, so two
workers never race for one port.

Waits: a test waits on a condition (a line a process prints, a port accepting, a message or
status seen), never on a fixed delay. ``wait_until`` polls a predicate; the process classes
wait for their own lines.

Processes: ``ChildProcess`` is an OS process in its own session (nothing it starts outlives
its group), that gets SIGTERM if pytest dies, with its output collected line by line.
``stop`` sends SIGINT, waits, then SIGKILLs the whole group and records anything left in it.
``SimLinkProcess`` (``python -m sim_link``) and ``VehicleProcess`` (``python -m vehicle``) are
the two the tests start; the launcher's own children are ``groundstation.processes``.
"""

from __future__ import annotations

import ast
import asyncio
import contextlib
import ctypes
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Protocol, cast

import numpy as np

from groundstation.processes import DEFAULT_PORT_RANGE, PORT_RANGE_ENV, sim_link_port_args
from vehicle.interface import (
    SampledTrajectory,
    Status,
    Telemetry,
    Trajectory,
    TrajectorySample,
    VehicleMode,
)

if TYPE_CHECKING:
    from groundstation.link import FleetLink

REPO_ROOT = Path(__file__).resolve().parents[1]

# --- ports -------------------------------------------------------------------------------------

PORT_RANGE = DEFAULT_PORT_RANGE
_used_ports: set[int] = set()
_port_lock = threading.Lock()


def _slice(which: int) -> tuple[int, int]:
    """Slice ``which`` (0: this process's helpers, 1: the launchers it starts) of this pytest
    process's share of ``PORT_RANGE``: 2 slices without xdist, ``2 n`` for ``n`` workers."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if worker.startswith("gw") and count > 1:
        index = int(worker[2:]) % count
    else:
        index, count = 0, 1
    span = (PORT_RANGE[1] - PORT_RANGE[0]) // (2 * count)
    low = PORT_RANGE[0] + (2 * index + which) * span
    return low, low + span


def worker_port_range() -> tuple[int, int]:
    """Where this pytest process's helpers draw ports from."""
    return _slice(0)


def reserve_launcher_ports() -> None:
    """Give the launchers (``loadlift sitl``, ...) this pytest process starts a slice of ports
    of their own (``LOADLIFT_PORT_RANGE``), so their ports never race a test's or another
    worker's."""
    low, high = _slice(1)
    os.environ[PORT_RANGE_ENV] = f"{low}-{high}"


def _bindable(kind: int, port: int, hosts: Sequence[str]) -> bool:
    for host in hosts:
        sock = socket.socket(socket.AF_INET, kind)
        try:
            sock.bind((host, port))
        except OSError:
            return False
        finally:
            sock.close()
    return True


def udp_port_free(port: int) -> bool:
    return _bindable(socket.SOCK_DGRAM, port, ("0.0.0.0", "127.0.0.1"))


def tcp_port_free(port: int) -> bool:
    return _bindable(socket.SOCK_STREAM, port, ("127.0.0.1",))


def _claim(count: int, free: Callable[[int], bool], what: str) -> int:
    low, high = worker_port_range()
    rng = random.Random()
    with _port_lock:
        for _ in range(500):
            base = rng.randrange(low, high - count)
            block = range(base, base + count)
            if any(p in _used_ports for p in block):
                continue
            if all(free(p) for p in block):
                _used_ports.update(block)
                return base
    raise RuntimeError(f"no block of {count} free {what} ports in {low}-{high}")


def free_udp_port_block(count: int) -> int:
    """A base port such that ``base .. base+count-1`` are free UDP ports now and were never
    handed out before in this session."""
    return _claim(count, udp_port_free, "UDP")


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 now and never handed out before in this session."""
    return _claim(1, tcp_port_free, "TCP")


def tcp_accepts(port: int, host: str = "127.0.0.1", timeout_s: float = 0.2) -> bool:
    """Whether something accepts a TCP connection on ``host:port`` now."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


# --- waits -------------------------------------------------------------------------------------


def wait_until(
    predicate: Callable[[], object], timeout_s: float = 5.0, poll_s: float = 0.02
) -> bool:
    """Poll ``predicate`` until it is true (True) or ``timeout_s`` passed (its last value)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


async def wait_until_async(
    predicate: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02
) -> float:
    """``wait_until`` in a coroutine; returns the seconds it took, raises AssertionError
    naming ``what`` after ``timeout_s``."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(poll_s)
    return time.monotonic() - start


def wait_tcp_accepts(
    port: int,
    timeout_s: float = 60.0,
    *,
    host: str = "127.0.0.1",
    process: subprocess.Popen[Any] | None = None,
) -> float:
    """Block until ``host:port`` accepts a TCP connection; returns the seconds waited.

    Raises AssertionError after ``timeout_s``, or as soon as ``process`` (the one that is to
    listen there) has exited."""
    started = time.monotonic()
    deadline = started + timeout_s
    while True:
        if tcp_accepts(port, host, timeout_s=1.0):
            return time.monotonic() - started
        if process is not None and process.poll() is not None:
            raise AssertionError(
                f"the process to listen on TCP {port} exited with {process.returncode} first"
            )
        if time.monotonic() >= deadline:
            raise AssertionError(f"nothing accepted on TCP {host}:{port} within {timeout_s} s")
        time.sleep(0.05)


# --- processes ---------------------------------------------------------------------------------

_prctl: Callable[..., int] | None
try:  # resolved here, not in the forked child (no dlopen between fork and exec)
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (AttributeError, OSError):  # not Linux
    _prctl = None
_PR_SET_PDEATHSIG = 1


def _terminate_with_parent() -> None:
    """In the child before exec: get SIGTERM (a clean stop for our processes) if pytest dies."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def process_group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid pgrp ...; comm may contain spaces, so split after ")".
        fields_after = stat.rsplit(")", 1)[1].split()
        if len(fields_after) > 2 and int(fields_after[2]) == pgid and fields_after[0] != "Z":
            members.append(int(entry.name))
    return members


def processes_with(text: str) -> list[int]:
    """Pids of the processes whose command line contains ``text`` (arguments joined by spaces)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text.encode() in (entry / "cmdline").read_bytes().replace(b"\0", b" "):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


class ChildProcess:
    """``args`` as an OS process in its own session, its stderr (and stdout, unless
    ``stdout=False``) collected line by line."""

    name = "process"

    def __init__(self, args: Sequence[str], *, stdout: bool = True) -> None:
        self.args = list(args)
        self.stderr_lines: list[str] = []
        self.stdout_lines: list[str] = []
        self._cond = threading.Condition()
        self.returncode: int | None = None
        self.killed = False  # it ignored SIGINT and had to be SIGKILLed
        self.leftover_processes: list[int] = []
        self.proc = subprocess.Popen(
            self.args,
            cwd=REPO_ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE if stdout else subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # own process group: nothing it starts can outlive it
            preexec_fn=_terminate_with_parent,
        )
        self.pgid = self.proc.pid
        streams = [(self.proc.stderr, self.stderr_lines)]
        if stdout:
            streams.append((self.proc.stdout, self.stdout_lines))
        self._readers = [
            threading.Thread(target=self._pump, args=stream, daemon=True) for stream in streams
        ]
        for reader in self._readers:
            reader.start()

    def _pump(self, stream: IO[str], sink: list[str]) -> None:
        for line in stream:
            with self._cond:
                sink.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def stderr(self) -> str:
        with self._cond:
            return "\n".join(self.stderr_lines)

    @property
    def output(self) -> str:  # what a failed assertion shows
        return self.stderr

    @property
    def lines(self) -> list[str]:
        with self._cond:
            return list(self.stderr_lines)

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait_for_line(self, matches: Callable[[str], bool], timeout_s: float) -> str:
        """The first stderr line ``matches`` accepts; AssertionError if the process exits or
        ``timeout_s`` passes first."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.stderr_lines:
                    if matches(line):
                        return line
                if self.proc.poll() is not None:
                    raise AssertionError(
                        f"{self.name} exited with {self.proc.returncode} first:\n{self.stderr}"
                    )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(
                        f"{self.name}: no such line in {timeout_s} s:\n{self.stderr}"
                    )
                self._cond.wait(min(remaining, 0.2))

    def kill(self) -> None:
        """Abrupt end of the whole group, as a crash or a pulled cable."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pgid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT, wait, then SIGKILL the process group. Returns the exit code (idempotent)."""
        if self.returncode is not None:
            return self.returncode
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.killed = True
                self.kill()
        self.returncode = self.proc.returncode
        # Anything left in its process group outlived it: record and kill it.
        self.leftover_processes = process_group_members(self.pgid)
        if self.leftover_processes:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGKILL)
        for reader in self._readers:
            reader.join(5)
        return self.returncode

    def assert_clean_exit(self) -> None:
        rc = self.stop()
        assert not self.killed, f"{self.name} ignored SIGINT and was killed:\n{self.stderr}"
        assert rc == 0, f"{self.name} exited with {rc} after SIGINT:\n{self.stderr}"
        assert not self.leftover_processes, (
            f"{self.name} left processes behind: {self.leftover_processes}"
        )


@dataclass(frozen=True)
class SimPorts:
    """Ports of a SimLink run; instance i uses ``*_base + i`` (PX4 SITL's 14540+i convention,
    shifted), and every GCS link sends to the one ``gcs_port``: one block of ``3 * vehicles +
    1`` ports, laid out as ``groundstation.processes.sim_link_port_args`` lays them out."""

    offboard_remote_base: int  # the sim sends its offboard link here (MAVSDK listens)
    offboard_local_base: int  # the sim's offboard socket
    gcs_local_base: int  # the sim's ground-control socket
    gcs_port: int  # the sim sends its ground-control link here
    vehicles: int = 1

    @classmethod
    def at(cls, base: int, vehicles: int = 1) -> SimPorts:
        return cls(base, base + vehicles, base + 2 * vehicles, base + 3 * vehicles, vehicles)

    @classmethod
    def allocate(cls, vehicles: int) -> SimPorts:
        return cls.at(free_udp_port_block(3 * vehicles + 1), vehicles)

    def offboard_remote(self, instance: int = 0) -> int:
        return self.offboard_remote_base + instance

    def offboard_local(self, instance: int = 0) -> int:
        return self.offboard_local_base + instance

    def gcs_local(self, instance: int = 0) -> int:
        return self.gcs_local_base + instance

    def cli_args(self) -> list[str]:
        """``--vehicles N`` and the four port options."""
        return sim_link_port_args(self.offboard_remote_base, self.vehicles)


class SimLinkProcess(ChildProcess):
    """``python -m sim_link`` at real-time speed on ports of its own (or ``ports``)."""

    name = "sim_link"
    START_PREFIX = "sim_link: "
    STOP_PREFIX = "sim_link: stopped at"

    def __init__(
        self, extra_args: Sequence[str] = (), vehicles: int = 1, ports: SimPorts | None = None
    ) -> None:
        self.vehicles = vehicles
        self.ports = ports or SimPorts.allocate(vehicles)
        assert self.ports.vehicles == vehicles
        super().__init__(
            [sys.executable, "-m", "sim_link", "--speed", "1", *self.ports.cli_args(), *extra_args]
        )

    def wait_for_start(self, timeout_s: float = 60.0) -> str:
        """Block until the "sim_link: N vehicle(s) ..." line; fail if the process dies first."""
        return self.wait_for_line(
            lambda line: line.startswith(self.START_PREFIX) and "vehicle(s)" in line, timeout_s
        )

    def final_stats(self) -> dict[str, Any]:
        """The stats dict printed at SIGINT ("sim_link: stopped at t=... s; {...}")."""
        self.stop()
        for line in self.lines:
            if line.startswith(self.STOP_PREFIX):
                return ast.literal_eval(line.split("; ", 1)[1])
        raise AssertionError(f"no stats line on stderr:\n{self.stderr}")


class VehicleProcess(ChildProcess):
    """``python -m vehicle`` flying the autopilot on UDP ``autopilot_port``, connected to the
    Zenoh ``zenoh_endpoint``."""

    name = "vehicle"

    def __init__(
        self,
        vehicle_id: int,
        autopilot_port: int,
        zenoh_endpoint: str,
        extra_args: Sequence[str] = (),
    ) -> None:
        super().__init__(
            [
                sys.executable,
                "-m",
                "vehicle",
                "--id",
                str(vehicle_id),
                "--autopilot",
                f"udpin://0.0.0.0:{autopilot_port}",
                "--zenoh-connect",
                zenoh_endpoint,
                *extra_args,
            ],
            stdout=False,
        )


def latest_telemetry(link: FleetLink, vehicle_id: int) -> Telemetry:
    """The newest telemetry of ``vehicle_id`` that reached ``link``; AssertionError if none."""
    record = link.latest(vehicle_id)
    assert record is not None, f"no telemetry from vehicle {vehicle_id}"
    return record.telemetry


def status_of(link: FleetLink, vehicle_id: int) -> Status:
    """The newest status of ``vehicle_id`` that reached ``link``; AssertionError if none."""
    status = link.status(vehicle_id)
    assert status is not None, f"no status from vehicle {vehicle_id}"
    return status


def mode_is(link: FleetLink, vehicle_id: int, mode: VehicleMode) -> bool:
    """Whether the newest status of ``vehicle_id`` (if any yet) reports ``mode``."""
    status = link.status(vehicle_id)
    return status is not None and status.mode == mode


def telemetry_at_rest(
    link: FleetLink,
    vehicle_id: int,
    timeout_s: float = 10.0,
    samples: int = 25,
    speed_m_s: float = 0.05,
) -> bool:
    """Whether ``samples`` consecutive telemetry samples of ``vehicle_id`` that reach the
    ground station's ``link`` (a ``FleetLink``) from now on (0.5 s at 50 Hz) are all slower
    than ``speed_m_s``, within ``timeout_s``."""
    seen = len(link.history(vehicle_id))

    def rested() -> bool:
        tail = link.history(vehicle_id)[seen:][-samples:]
        return len(tail) == samples and all(
            math.hypot(*r.telemetry.velocity_ned_m_s) < speed_m_s for r in tail
        )

    return wait_until(rested, timeout_s)


# --- trajectories ------------------------------------------------------------------------------


class FullySampled(Protocol):
    """A ``SampledTrajectory`` known to carry velocities and accelerations (what the planners
    produce), so tests index them without a None check each time."""

    trajectory_id: str
    t_s: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray

    @property
    def duration_s(self) -> float: ...

    def sample(self, t_s: float) -> TrajectorySample: ...


def fully_sampled(trajectory: Trajectory) -> FullySampled:
    """``trajectory``, asserted to be sampled with velocities and accelerations."""
    assert isinstance(trajectory, SampledTrajectory), type(trajectory)
    assert trajectory.velocity_ned_m_s is not None, "no velocities"
    assert trajectory.acceleration_ned_m_s2 is not None, "no accelerations"
    return cast(FullySampled, trajectory)


def px4_dir() -> Path:
    """The PX4 SITL build the real-PX4 tests use: $LOADLIFT_PX4_DIR, else ../shared/px4-sitl."""
    from groundstation import px4_sitl

    return Path(os.environ.get(px4_sitl.PX4_DIR_ENV) or px4_sitl.default_px4_dir())


def needs_px4() -> Any:
    """Skip, saying where it looked, when no real PX4 SITL build is there."""
    import pytest

    where = px4_dir()
    return pytest.mark.skipif(
        not (where / "bin" / "px4").is_file(),
        reason=f"no real PX4 SITL build at {where} (set LOADLIFT_PX4_DIR to one)",
    )
