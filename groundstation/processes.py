"""Child processes and free ports for the tools that start the system's parts
(``loadlift sitl``, ``loadlift bench link``)."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

REPO_ROOT = Path(__file__).resolve().parents[1]

# Where free_udp_block draws from, below Linux's ephemeral range (32768-60999). A test run
# under pytest-xdist gives each worker's launchers a slice of their own ("low-high").
PORT_RANGE_ENV = "LOADLIFT_PORT_RANGE"
DEFAULT_PORT_RANGE = (20000, 32000)


def port_range() -> tuple[int, int]:
    spec = os.environ.get(PORT_RANGE_ENV, "")
    if not spec:
        return DEFAULT_PORT_RANGE
    low, high = (int(part) for part in spec.split("-", 1))
    return low, high


@dataclass
class Child:
    name: str
    popen: subprocess.Popen[str]
    log_path: Path | None
    log_file: IO[str] | None

    def tail(self, lines: int = 12) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(f"    {line}" for line in text[-lines:])

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait()
        # Anything the child left in its process group goes too.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)
        if self.log_file is not None:
            self.log_file.close()


def free_udp_block(count: int) -> int:
    rng = random.Random()
    low, high = port_range()
    for _ in range(200):
        base = rng.randrange(low, high - count)
        sockets: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets.append(sock)
                sock.bind(("0.0.0.0", port))
            return base
        except OSError:
            continue
        finally:
            for sock in sockets:
                sock.close()
    raise RuntimeError(f"no free block of UDP ports in {low}-{high}")


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def spawn(name: str, args: list[str], logs: Path, *, to_terminal: bool = False) -> Child:
    """Start a child in its own session (Ctrl-C reaches only the launcher, which stops the
    children in order). Its output goes to ``logs/<name>.log``; a ``to_terminal`` child (the
    ground station) keeps the terminal's stderr for its progress line and hands its stdout
    (the JSON summary) to the launcher."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if to_terminal:
        popen = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO_ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        return Child(name, popen, None, None)
    log_path = logs / f"{name.replace(' ', '_')}.log"
    log_file = log_path.open("w")
    popen = subprocess.Popen(
        [sys.executable, *args],
        cwd=REPO_ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=log_file,
        stderr=log_file,
        text=True,
        start_new_session=True,
    )
    return Child(name, popen, log_path, log_file)


def sim_link_port_args(base: int, vehicles: int) -> list[str]:
    """``python -m sim_link`` port options for a block of ``3 * vehicles + 1`` UDP ports from
    ``base`` (``free_udp_block``): offboard remote, offboard local, GCS local, then the GCS port."""
    return [
        "--vehicles",
        str(vehicles),
        "--offboard-port-base",
        str(base),
        "--local-port-base",
        str(base + vehicles),
        "--gcs-local-port-base",
        str(base + 2 * vehicles),
        "--gcs-port",
        str(base + 3 * vehicles),
    ]


PLANT_READY_MARK = "; ready after "  # the line sim_link prints once its endpoints are up
PLANT_COMPILE_NOTE_AFTER_S = 3.0


def wait_plant_ready(child: Child, timeout_s: float) -> None:
    """Wait until the sim_link ``child`` has its plant compiled and its MAVLink endpoints up,
    so vehicle processes started next do not spend their autopilot timeout on numba's first
    compile. Raises ``RuntimeError`` when the child dies or ``timeout_s`` passes."""
    started = time.monotonic()
    noted = False
    while True:
        if child.log_path is not None and PLANT_READY_MARK in child.log_path.read_text(
            errors="replace"
        ):
            return
        if child.popen.poll() is not None:
            raise RuntimeError(
                f"{child.name} exited with code {child.popen.returncode} while starting:\n"
                f"{child.tail()}"
            )
        waited = time.monotonic() - started
        if waited > timeout_s:
            raise RuntimeError(f"{child.name} was not ready within {timeout_s:.0f} s")
        if not noted and waited > PLANT_COMPILE_NOTE_AFTER_S:
            noted = True
            print(
                f"loadlift: {child.name} is compiling the plant (the first run on this "
                "machine takes about a minute; later runs load it from the cache)",
                file=sys.stderr,
                flush=True,
            )
        time.sleep(0.1)
