"""The Zenoh link degraded by delay: every byte between the vehicle and the ground station
arrives 150 ms late, each way (0.3 s added to every command's round trip).

This kernel has no sch_netem (see test_network_degrade.py), so the delay is added one layer up:
the vehicle connects to a relay that holds each chunk of the TCP stream for the delay before it
passes it on, in order, both ways. Zenoh sees a slow link, as it would over a congested radio.
The mission must still fly as on a clean link: the start is scheduled ahead of the delay, the
ground station's heartbeat keeps arriving (late, but without a silence), so no failsafe fires,
and the residual swing is the clean run's (measured from the vehicle's own sample times)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.helpers import SimLinkProcess, VehicleProcess, free_tcp_port, wait_tcp_accepts

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
DELAY_S = 0.15


class DelayRelay:
    """TCP relay on loopback that delivers every chunk ``delay_s`` after it arrived."""

    def __init__(self, upstream_port: int, delay_s: float) -> None:
        self.delay_s = delay_s
        self.upstream_port = upstream_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.listener.getsockname()[1])
        self.forwarded = {"up": 0, "down": 0}
        self.least_delay_s = float("inf")
        self._closing = threading.Event()
        self._sockets: list[socket.socket] = [self.listener]
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closing.is_set():
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port))
            except OSError:  # the ground station has ended (the vehicle reconnects at teardown)
                client.close()
                continue
            self._sockets += [client, upstream]
            self._pipe(client, upstream, "up")
            self._pipe(upstream, client, "down")

    def _pipe(self, source: socket.socket, sink: socket.socket, direction: str) -> None:
        queue: deque[tuple[float, bytes]] = deque()
        ready = threading.Condition()

        def read() -> None:
            while not self._closing.is_set():
                try:
                    chunk = source.recv(65536)
                except OSError:
                    chunk = b""
                with ready:
                    queue.append((time.monotonic() + self.delay_s, chunk))
                    ready.notify()
                if not chunk:
                    return

        def write() -> None:
            while True:
                with ready:
                    while not queue:
                        ready.wait()
                    due, chunk = queue.popleft()
                time.sleep(max(0.0, due - time.monotonic()))
                if not chunk:
                    with contextlib.suppress(OSError):
                        sink.shutdown(socket.SHUT_WR)
                    return
                with self._lock:
                    self.least_delay_s = min(
                        self.least_delay_s, time.monotonic() - (due - self.delay_s)
                    )
                    self.forwarded[direction] += len(chunk)
                try:
                    sink.sendall(chunk)
                except OSError:
                    return

        threading.Thread(target=read, daemon=True).start()
        threading.Thread(target=write, daemon=True).start()

    def close(self) -> None:
        self._closing.set()
        for sock in self._sockets:
            with contextlib.suppress(OSError):
                sock.close()


# The residual swing bound (0.15 deg) is a quiet machine's: beside another worker's flights
# it read 0.42 deg.
@pytest.mark.alone
@pytest.mark.timeout(240)
def test_a_mission_flies_over_a_delayed_zenoh_link_without_a_failsafe(
    sim_factory: Callable[..., SimLinkProcess], tmp_path: Path
) -> None:
    sim = sim_factory()
    ground_port = free_tcp_port()
    station = subprocess.Popen(
        [sys.executable, "-m", "groundstation", "run", "default",
         "--zenoh-listen", f"tcp/127.0.0.1:{ground_port}", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    relay: DelayRelay | None = None
    vehicle: VehicleProcess | None = None
    finished = False
    try:
        # The relay connects upstream when the vehicle connects to it: the ground station must
        # be listening by then (it takes a second or more to import and open its session).
        wait_tcp_accepts(ground_port, timeout_s=60.0, process=station)
        relay = DelayRelay(ground_port, DELAY_S)
        vehicle = VehicleProcess(1, sim.ports.offboard_remote(0), f"tcp/127.0.0.1:{relay.port}")
        try:
            out, err = station.communicate(timeout=200)
            finished = True
        except subprocess.TimeoutExpired:
            pass
    finally:
        if station.poll() is None:  # whatever failed: the ground station goes too
            os.killpg(station.pid, signal.SIGINT)
            try:
                out, err = station.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(station.pid, signal.SIGKILL)
                out, err = station.communicate()
        code = vehicle.stop() if vehicle is not None else 0
        if relay is not None:
            relay.close()
    if not finished:
        pytest.fail(f"the mission did not finish:\n{err[-3000:]}")
    assert relay is not None and vehicle is not None
    assert code == 0, vehicle.output
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ok"], summary
    flown = summary["vehicles"][0]
    print(
        f"\n[delay] {DELAY_S * 1e3:.0f} ms each way: residual {flown['residual_swing_deg']} deg,"
        f" start margin {summary['start_margin_s']} s, relayed {relay.forwarded} bytes"
    )
    assert flown["failsafe_events"] == 0, vehicle.output
    assert summary["start_margin_s"] > 0.0  # the start reached the vehicle before it was due
    # The clean run's residual is 0.06-0.09 deg (docs/planning.md); the cubic's is 5.1.
    assert flown["residual_swing_deg"] <= 0.15, summary
    # The relay really delayed the traffic, and a lot of it went through.
    assert relay.least_delay_s >= DELAY_S - 0.005
    assert relay.forwarded["up"] > 50_000 and relay.forwarded["down"] > 5_000, relay.forwarded
