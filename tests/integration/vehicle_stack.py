"""The vehicle process as its own OS process, next to a sim_link process and a ground-side
Zenoh client (the ground station's FleetLink), for integration tests and the link benchmark."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class VehicleProcess:
    """``python -m vehicle`` in its own process group, stderr collected."""

    def __init__(
        self,
        vehicle_id: int,
        autopilot_port: int,
        zenoh_endpoint: str,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.args = [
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
        ]
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            self.args,
            cwd=REPO_ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT, then SIGKILL of the whole group; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # anything it left behind
        self._reader.join(timeout=2.0)
        return int(self.proc.returncode)


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())
