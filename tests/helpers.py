"""Process, port and waiting helpers shared by the tests."""

from __future__ import annotations

import socket
import subprocess
import time


def wait_tcp_accepts(
    port: int,
    timeout_s: float = 60.0,
    *,
    host: str = "127.0.0.1",
    process: subprocess.Popen[str] | None = None,
) -> float:
    """Block until ``host:port`` accepts a TCP connection; returns the seconds waited.

    Raises AssertionError after ``timeout_s``, or as soon as ``process`` (the one that is to
    listen there) has exited."""
    started = time.monotonic()
    deadline = started + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return time.monotonic() - started
        except OSError:
            pass
        if process is not None and process.poll() is not None:
            raise AssertionError(
                f"the process to listen on TCP {port} exited with {process.returncode} first"
            )
        if time.monotonic() >= deadline:
            raise AssertionError(f"nothing accepted on TCP {host}:{port} within {timeout_s} s")
        time.sleep(0.05)
