"""Fixtures for real-parts integration tests: ``python -m sim_link`` as its own OS process on
ports unique to this test session, a pymavlink client on one of its links, and helpers to run
MAVSDK (asyncio API) coroutines with timeouts (pytest-asyncio is not used).

Every SimLink started here (``tests.helpers.SimLinkProcess``) is ended at teardown whatever the
test outcome: SIGINT, wait, then SIGKILL of its whole process group; teardown asserts it
exited with code 0 after SIGINT and left no process behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import AsyncIterator, Callable, Coroutine, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:
    # The tests import sim_link's constants; it is not necessarily installed in this venv.
    sys.path.insert(0, str(REPO_ROOT))

from groundstation.processes import PORT_RANGE_ENV, port_range  # noqa: E402
from tests.helpers import SimLinkProcess  # noqa: E402

# Our own MAVLink identity on the links (a GCS-like component that is neither MAVSDK's 245/190
# nor QGC's 255/190).
CLIENT_SYSTEM_ID = 250
CLIENT_COMPONENT_ID = 191


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """PX4 custom_mode -> (main_mode, sub_mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


_round_trips = itertools.count(1_000_000_007)  # TIMESYNC ts1 of round_trip, never reused

PX4_OFFBOARD = (6, 0)
PX4_AUTO_TAKEOFF = (4, 2)
PX4_AUTO_LOITER = (4, 3)
PX4_AUTO_LAND = (4, 6)


@pytest.fixture
def sim_factory() -> Iterator[Callable[..., SimLinkProcess]]:
    """``start(*cli_args, vehicles=1)`` -> a started SimLinkProcess (start line seen)."""
    started: list[SimLinkProcess] = []

    def start(*extra_args: str, vehicles: int = 1) -> SimLinkProcess:
        process = SimLinkProcess(extra_args, vehicles)
        started.append(process)
        process.wait_for_start()
        return process

    yield start
    errors = []
    for process in started:
        try:
            process.assert_clean_exit()
        except AssertionError as error:
            errors.append(str(error))
    assert not errors, "\n".join(errors)


@pytest.fixture
def sim(
    request: pytest.FixtureRequest, sim_factory: Callable[..., SimLinkProcess]
) -> SimLinkProcess:
    """A running SimLink. Parametrize indirectly with a list of CLI args, or a dict
    ``{"args": [...], "vehicles": n}``."""
    param = getattr(request, "param", None) or []
    if isinstance(param, dict):
        return sim_factory(*param.get("args", []), vehicles=param.get("vehicles", 1))
    return sim_factory(*param)


# --- a pymavlink client ------------------------------------------------------------------


class _Writer:
    def __init__(self, client: MavClient) -> None:
        self.client = client

    def write(self, data: bytes) -> None:
        self.client.send_raw(bytes(data))


@dataclass
class Received:
    t: float  # time.monotonic() at reception
    msg: Any
    source: tuple[str, int]  # UDP address it came from


@dataclass
class MavClient:
    """A MAVLink 2 peer on one UDP port: a thread records every message with its arrival time.

    It listens on 127.0.0.1:``listen_port`` (where the sim sends that link) and sends to
    ``remote`` (the sim's socket for that link)."""

    listen_port: int
    remote: tuple[str, int]
    system_id: int = CLIENT_SYSTEM_ID
    component_id: int = CLIENT_COMPONENT_ID
    # Whose datagrams it takes (default: ``remote``'s): a sim of some other run on this
    # machine may send its GCS link to our port (nobody binds the port it sends to, so our
    # free-port check cannot see it); its datagrams are counted in ``foreign`` and dropped.
    peers: frozenset[tuple[str, int]] = frozenset()
    foreign: int = 0
    history: list[Received] = field(default_factory=list)
    sent: list[bytes] = field(default_factory=list)  # every datagram sent, in order
    streamers: list[Streamer] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.peers = self.peers or frozenset({self.remote})
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.listen_port))
        self.sock.settimeout(0.2)
        self._cond = threading.Condition()
        self._send_lock = threading.RLock()  # mav.send -> _Writer -> send_raw
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.mav = mavlink.MAVLink(_Writer(self), self.system_id, self.component_id)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._receive_loop, daemon=True)
        self._thread.start()

    def close(self) -> None:
        for streamer in self.streamers:
            streamer.stop()
        self._closed.set()
        self._thread.join(2)
        self.sock.close()

    def _receive_loop(self) -> None:
        while not self._closed.is_set():
            try:
                data, address = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if address not in self.peers:
                self.foreign += 1
                continue
            now = time.monotonic()
            messages = self._parser.parse_buffer(data) or []
            with self._cond:
                for message in messages:
                    if isinstance(message, mavlink.MAVLink_bad_data):
                        continue
                    self.history.append(Received(now, message, address))
                self._cond.notify_all()

    # sending

    def send_raw(self, data: bytes) -> float:
        """Send one datagram as is (also what ``send`` ends in); returns the send time."""
        with self._send_lock:
            self.sock.sendto(data, self.remote)
            self.sent.append(data)
            return time.monotonic()

    def send(self, message: Any) -> float:
        """Encode and send; returns the monotonic send time."""
        with self._send_lock:
            t = time.monotonic()
            self.mav.send(message)
            return t

    def encode(self, message: Any) -> bytes:
        """Pack a message with this client's header (advances its sequence number)."""
        with self._send_lock:
            return bytes(message.pack(self.mav))

    # receiving

    def now(self) -> float:
        return time.monotonic()

    def select(
        self,
        kind: str | None = None,
        pred: Callable[[Any], bool] | None = None,
        since: float = -math.inf,
        until: float = math.inf,
    ) -> list[Received]:
        with self._cond:
            return [
                r
                for r in self.history
                if since <= r.t <= until
                and (kind is None or r.msg.get_type() == kind)
                and (pred is None or pred(r.msg))
            ]

    def wait(
        self,
        kind: str,
        pred: Callable[[Any], bool] | None = None,
        timeout_s: float = 5.0,
        since: float | None = None,
    ) -> Received:
        """The first ``kind`` message (matching ``pred``) that arrived at or after ``since``
        (default: now). Raises AssertionError on timeout."""
        since = time.monotonic() if since is None else since
        deadline = time.monotonic() + timeout_s
        start_index = 0
        with self._cond:
            while True:
                for index in range(start_index, len(self.history)):
                    r = self.history[index]
                    if r.t >= since and r.msg.get_type() == kind and (pred is None or pred(r.msg)):
                        return r
                start_index = len(self.history)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"no matching {kind} within {timeout_s} s")
                self._cond.wait(remaining)

    def wait_count(
        self,
        kind: str,
        count: int,
        pred: Callable[[Any], bool] | None = None,
        timeout_s: float = 5.0,
        since: float | None = None,
    ) -> list[Received]:
        """The ``kind`` messages (matching ``pred``) since ``since`` (default: now) once there
        are at least ``count`` of them. Raises AssertionError on timeout."""
        since = time.monotonic() if since is None else since
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                got = [
                    r
                    for r in self.history
                    if r.t >= since and r.msg.get_type() == kind and (pred is None or pred(r.msg))
                ]
                if len(got) >= count:
                    return got
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"{len(got)} of {count} {kind} within {timeout_s} s")
                self._cond.wait(remaining)

    def round_trip(self, timeout_s: float = 2.0) -> float:
        """A TIMESYNC request, and wait for its answer: the sim handles a link's datagrams in
        order, so whatever was sent on this link before has been handled (and its answers,
        if any, sent) by then. It adds no COMMAND_ACK, PARAM_VALUE or STATUSTEXT. Returns
        the time the answer arrived."""
        ts1 = next(_round_trips)
        t = self.send(mavlink.MAVLink_timesync_message(0, ts1))
        return self.wait(
            "TIMESYNC", lambda m: m.ts1 == ts1 and m.tc1 > 0, timeout_s=timeout_s, since=t
        ).t

    def wait_sim_clock(self, since: float, seconds: float, timeout_s: float = 5.0) -> None:
        """Wait until the sim's own clock (``time_boot_ms`` of what it streams) is ``seconds``
        past where it stood at ``since``, taken from the first sample that arrived at or after
        it (so at least the clock of whatever arrived just before ``since``). For the sim's
        rate limits, which run on its clock, not ours."""
        first = self.wait_msg(
            "LOCAL_POSITION_NED",
            lambda m: m.get_srcComponent() == 1,
            timeout_s=timeout_s,
            since=since,
        )
        due_ms = first.time_boot_ms + seconds * 1000.0
        self.wait(
            "LOCAL_POSITION_NED",
            lambda m: m.get_srcComponent() == 1 and m.time_boot_ms >= due_ms,
            timeout_s=timeout_s + seconds,
            since=since,
        )

    def wait_settled(
        self,
        since: float,
        samples: int = 5,
        speed_m_s: float = 0.05,
        timeout_s: float = 10.0,
        system_id: int = 1,
    ) -> Received:
        """The LOCAL_POSITION_NED that ends the first run of ``samples`` consecutive ones since
        ``since``, all slower than ``speed_m_s``: the vehicle has come to rest."""
        deadline = time.monotonic() + timeout_s
        start_index = 0
        run = 0
        with self._cond:
            while True:
                for index in range(start_index, len(self.history)):
                    r = self.history[index]
                    m = r.msg
                    if r.t < since or m.get_type() != "LOCAL_POSITION_NED":
                        continue
                    if m.get_srcSystem() != system_id or m.get_srcComponent() != 1:
                        continue
                    run = run + 1 if math.hypot(m.vx, m.vy, m.vz) < speed_m_s else 0
                    if run >= samples:
                        return r
                start_index = len(self.history)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"not at rest ({speed_m_s} m/s) within {timeout_s} s")
                self._cond.wait(remaining)

    def wait_msg(self, kind: str, pred: Callable[[Any], bool] | None = None, **kw: Any) -> Any:
        return self.wait(kind, pred, **kw).msg

    def wait_statustext(
        self, contains: str, timeout_s: float = 3.0, since: float | None = None
    ) -> Any:
        return self.wait_msg(
            "STATUSTEXT", lambda m: contains in m.text, timeout_s=timeout_s, since=since
        )

    def heartbeat(
        self, system_id: int = 1, timeout_s: float = 3.0, since: float | None = None
    ) -> Any:
        return self.wait_msg(
            "HEARTBEAT",
            lambda m: m.get_srcSystem() == system_id and m.get_srcComponent() == 1,
            timeout_s=timeout_s,
            since=since,
        )

    def wait_mode(
        self, mode: tuple[int, int], timeout_s: float = 5.0, since: float | None = None
    ) -> Received:
        return self.wait(
            "HEARTBEAT",
            lambda m: m.get_srcComponent() == 1 and decode_custom_mode(m.custom_mode) == mode,
            timeout_s=timeout_s,
            since=since,
        )

    def wait_armed(
        self, armed: bool, timeout_s: float = 5.0, since: float | None = None
    ) -> Received:
        flag = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self.wait(
            "HEARTBEAT",
            lambda m: m.get_srcComponent() == 1 and bool(m.base_mode & flag) == armed,
            timeout_s=timeout_s,
            since=since,
        )

    def position(self, timeout_s: float = 2.0) -> tuple[float, float, float]:
        m = self.wait_msg("LOCAL_POSITION_NED", timeout_s=timeout_s)
        return (m.x, m.y, m.z)

    # protocol helpers

    def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        target_system: int = 1,
        target_component: int = 1,
        timeout_s: float = 2.0,
    ) -> Any:
        """Send COMMAND_LONG (unused params NaN, as MAVSDK does for PX4); return its ACK."""
        p = [*params] + [math.nan] * (7 - len(params))
        t = self.send(
            mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p)
        )
        return self.wait_msg(
            "COMMAND_ACK",
            lambda m: m.command == command,
            timeout_s=timeout_s,
            since=t,
        )

    def param_set(self, name: str, value: float, timeout_s: float = 2.0) -> Any:
        t = self.send(
            mavlink.MAVLink_param_set_message(
                1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32
            )
        )
        return self.wait_msg(
            "PARAM_VALUE", lambda m: m.param_id == name, timeout_s=timeout_s, since=t
        )

    def set_mode(self, main: int, sub: int = 0) -> Any:
        return self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE,
            [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub],
        )

    def stream(self, make: Callable[[], Any], rate_hz: float = 20.0) -> Streamer:
        """Send ``make()`` at ``rate_hz`` from a thread until ``.stop()`` (or ``close()``)."""
        streamer = Streamer(self, make, rate_hz)
        self.streamers.append(streamer)
        return streamer


class Streamer:
    def __init__(self, client: MavClient, make: Callable[[], Any], rate_hz: float) -> None:
        self.client = client
        self.make = make
        self.period_s = 1.0 / rate_hz
        self.last_sent = -math.inf
        self.count = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                if self._stop.is_set():
                    return
                try:
                    self.last_sent = self.client.send(self.make())
                except OSError:  # the client was closed under us (test teardown)
                    return
                self.count += 1
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> float:
        """Stop; returns the monotonic time the last message was sent."""
        with self._lock:
            self._stop.set()
        self._thread.join(2)
        return self.last_sent


def position_target(north: float, east: float, down: float, yaw_rad: float = 0.0) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED, position + yaw (MAVSDK's set_position_ned mask 2552)."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0,
        1,
        1,
        mavlink.MAV_FRAME_LOCAL_NED,
        0x9F8,
        north,
        east,
        down,
        0,
        0,
        0,
        0,
        0,
        0,
        yaw_rad,
        0,
    )


@pytest.fixture
def mav_client_factory() -> Iterator[Callable[..., MavClient]]:
    """``make(listen_port, remote_port)`` -> a MavClient (closed at teardown)."""
    clients: list[MavClient] = []

    def make(listen_port: int, remote_port: int, **kw: Any) -> MavClient:
        client = MavClient(listen_port, ("127.0.0.1", remote_port), **kw)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.close()


@pytest.fixture
def gcs(sim: SimLinkProcess, mav_client_factory: Callable[..., MavClient]) -> MavClient:
    """A pymavlink client on vehicle 1's ground-control link; waits for its first HEARTBEAT."""
    client = mav_client_factory(sim.ports.gcs_port, sim.ports.gcs_local(0))
    client.heartbeat(timeout_s=30.0, since=-math.inf)
    return client


# --- MAVSDK (asyncio API) helpers -------------------------------------------------------------


def run_async(coro: Coroutine[Any, Any, Any], timeout_s: float) -> Any:
    """Run a coroutine to completion on a fresh event loop, failing after ``timeout_s``."""

    async def guarded() -> Any:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(guarded())


async def first_matching(agen: Any, pred: Callable[[Any], bool], timeout_s: float) -> Any:
    """The first item of an async generator matching ``pred``; the generator is closed after.
    Raises TimeoutError."""

    async def scan() -> Any:
        async for value in agen:
            if pred(value):
                return value
        raise AssertionError("subscription ended")

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await agen.aclose()


async def collect(agen: Any, duration_s: float) -> list[Any]:
    """Everything an async generator yields for ``duration_s``."""
    items: list[Any] = []

    async def scan() -> None:
        async for value in agen:
            items.append(value)

    try:
        await asyncio.wait_for(scan(), duration_s)
    except TimeoutError:
        pass
    finally:
        await agen.aclose()
    return items


@contextlib.asynccontextmanager
async def mavsdk_drone(port: int, timeout_s: float = 30.0) -> AsyncIterator[tuple[Any, Any]]:
    """A GROUND_STATION MAVSDK listening on ``udpin://0.0.0.0:<port>``; yields (sdk, system)."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        drone = await sdk.first_autopilot(timeout_s=timeout_s)
        assert drone is not None, f"no autopilot discovered on UDP {port} within {timeout_s} s"
        yield sdk, drone


class Aio:
    """The asyncio helpers, handed to tests as the ``aio`` fixture."""

    run = staticmethod(run_async)
    first_matching = staticmethod(first_matching)
    collect = staticmethod(collect)
    drone = staticmethod(mavsdk_drone)


@pytest.fixture
def aio() -> Aio:
    return Aio()


class Mav:
    """pymavlink helpers, handed to tests as the ``mav`` fixture."""

    dialect = mavlink
    decode_custom_mode = staticmethod(decode_custom_mode)
    position_target = staticmethod(position_target)
    OFFBOARD = PX4_OFFBOARD
    AUTO_TAKEOFF = PX4_AUTO_TAKEOFF
    AUTO_LOITER = PX4_AUTO_LOITER
    AUTO_LAND = PX4_AUTO_LAND


@pytest.fixture
def mav() -> Mav:
    return Mav()


# --- loadlift sitl runs ----------------------------------------------------------------------

MARKER = f"LOADLIFT_TEST_RUN={uuid.uuid4().hex}".encode()


def loadlift_processes() -> set[int]:
    """PIDs of processes started by this pytest process: the launcher passes its environment,
    with this process's marker, to every child (other test runs and xdist workers on the
    machine do not count)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if MARKER in environ:
            found.add(int(entry.name))
    return found


def marked_env() -> dict[str, str]:
    key, value = MARKER.decode().split("=", 1)
    return dict(os.environ, **{key: value})


def fly_sitl(logs: Path, *options: str) -> tuple[dict[str, Any], str]:
    """``loadlift sitl --json --logs LOGS OPTIONS``: its summary (exit code 0) and stderr."""
    ((summary, stderr),) = fly_sitl_together([(logs, options)])
    return summary, stderr


def fly_sitl_together(
    runs: Sequence[tuple[Path, Sequence[str]]],
) -> list[tuple[dict[str, Any], str]]:
    """``loadlift sitl --json --logs LOGS OPTIONS`` for each run, all at once (each launcher on
    its own share of this process's launcher ports, so their port probes never meet): each
    one's summary (exit code 0) and stderr, in order."""
    low, high = port_range()
    share = (high - low) // len(runs)
    launchers = []
    for index, (logs, options) in enumerate(runs):
        env = marked_env()
        env[PORT_RANGE_ENV] = f"{low + index * share}-{low + (index + 1) * share}"
        launchers.append(
            subprocess.Popen(
                [sys.executable, "-m", "groundstation", "sitl", "--json", "--logs", str(logs)]
                + list(options),
                cwd=REPO_ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    outputs = []
    try:
        for launcher in launchers:
            outputs.append(launcher.communicate(timeout=280))
    finally:
        for launcher in launchers:  # a failed or timed-out run ends the others too
            if launcher.poll() is None:
                launcher.send_signal(signal.SIGINT)
                try:
                    launcher.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    launcher.kill()
                    launcher.communicate()
    results = []
    for launcher, (out, err) in zip(launchers, outputs, strict=True):
        assert launcher.returncode == 0, out + err
        results.append((json.loads(out.strip().splitlines()[-1]), err))
    return results
