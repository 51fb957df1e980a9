"""Real PX4 SITL instances for ``loadlift sitl --autopilot px4`` / ``px4-sih``.

A PX4 build directory holds ``bin/px4`` and ``etc/`` (``build/px4_sitl_default`` of a PX4
checkout, or the build shipped beside this project in ``../shared/px4-sitl``). Instance i is
started as PX4's own SITL start-up does it: ``px4 -d -i i -w WORKDIR DIR/etc`` with
``PX4_SIM_MODEL`` naming the airframe, from a work directory whose ``bin/`` holds the
``px4-<module>`` links PX4's start-up script calls. Its MAVLink ports follow from i: the
offboard/API link sends to UDP 14540+i, the ground-control link listens on 18570+i, and with
``none_iris`` PX4 connects to its simulator on TCP 4560+i.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from groundstation.processes import REPO_ROOT

PX4_DIR_ENV = "LOADLIFT_PX4_DIR"
MAX_INSTANCES = 10  # PX4 keeps distinct offboard ports (14540+i) for i < 10
OFFBOARD_PORT_BASE = 14540
ONBOARD_LOCAL_PORT_BASE = 14580
GCS_LOCAL_PORT_BASE = 18570
SIMULATOR_PORT_BASE = 4560
READY_MARK = "Ready for takeoff"
STARTED_MARK = "Startup script returned successfully"
MODEL_HIL = "none_iris"
MODEL_SIH = "sihsim_quadx"


class Px4Error(RuntimeError):
    """PX4 is missing, cannot start, or does not become ready; the text says what to do."""


def default_px4_dir() -> Path:
    """Where the project's tests and ``make`` look first: ``../shared/px4-sitl``."""
    return REPO_ROOT.parent / "shared" / "px4-sitl"


def find_px4_dir(explicit: Path | None = None) -> Path:
    """``explicit`` (``--px4-dir``), else ``$LOADLIFT_PX4_DIR``; checked to hold a PX4 build."""
    source = "--px4-dir"
    directory = explicit
    if directory is None and os.environ.get(PX4_DIR_ENV):
        directory, source = Path(os.environ[PX4_DIR_ENV]), f"${PX4_DIR_ENV}"
    if directory is None:
        raise Px4Error(
            "no PX4 build given: pass --px4-dir DIR or set LOADLIFT_PX4_DIR, where DIR holds "
            "bin/px4 and etc/ (a PX4 checkout's build/px4_sitl_default after "
            "`make px4_sitl_default`, or the build shipped beside this project, "
            "../shared/px4-sitl)"
        )
    directory = directory.expanduser().resolve()
    if not directory.is_dir():
        raise Px4Error(
            f"{source} {directory} does not exist (expected a PX4 SITL build with bin/px4 and etc/)"
        )
    missing = [
        name
        for name, ok in (
            ("bin/px4", (directory / "bin" / "px4").is_file()),
            ("etc/init.d-posix/rcS", (directory / "etc" / "init.d-posix" / "rcS").is_file()),
        )
        if not ok
    ]
    if missing:
        raise Px4Error(
            f"{source} {directory} is not a PX4 SITL build: it has no {' and no '.join(missing)} "
            "(expected a PX4 checkout's build/px4_sitl_default, or a copy with bin/ and etc/)"
        )
    if not os.access(directory / "bin" / "px4", os.X_OK):
        raise Px4Error(f"{directory / 'bin' / 'px4'} is not executable (chmod +x it)")
    return directory


def _port_free(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as sock:
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def instance_ports(instance: int) -> list[tuple[str, int, int]]:
    """(what, socket kind, port) of everything instance ``instance`` and its peers bind."""
    return [
        ("offboard link (vehicle process)", socket.SOCK_DGRAM, OFFBOARD_PORT_BASE + instance),
        ("PX4 onboard link", socket.SOCK_DGRAM, ONBOARD_LOCAL_PORT_BASE + instance),
        ("PX4 ground-control link", socket.SOCK_DGRAM, GCS_LOCAL_PORT_BASE + instance),
        ("simulator", socket.SOCK_STREAM, SIMULATOR_PORT_BASE + instance),
    ]


def _busy_ports(base: int, count: int) -> list[str]:
    return [
        f"{what} {'tcp' if kind == socket.SOCK_STREAM else 'udp'} {port}"
        for i in range(base, base + count)
        for what, kind, port in instance_ports(i)
        if not _port_free(kind, port)
    ]


def _check_count(count: int) -> None:
    if not 1 <= count <= MAX_INSTANCES:
        raise Px4Error(f"1..{MAX_INSTANCES} PX4 instances run side by side, not {count}")


def free_instance_base(count: int) -> int:
    """The first i such that PX4 instances i..i+count-1 find all their ports free (a probe:
    ``reserve_instances`` also keeps the slots from another process starting at once)."""
    _check_count(count)
    busy: list[str] = []
    for base in range(0, MAX_INSTANCES - count + 1):
        taken = _busy_ports(base, count)
        if not taken:
            return base
        busy.append(taken[0])
    raise _no_slots(count, busy)


def _no_slots(count: int, busy: list[str]) -> Px4Error:
    return Px4Error(
        f"no {count} PX4 instance slot(s) with free ports among 0..{MAX_INSTANCES - 1} "
        f"(in use: {', '.join(busy[:3])}, ...): stop other PX4 SITL or sim_link runs"
    )


def _slot_lock_path(instance: int) -> Path:
    return Path(tempfile.gettempdir()) / f"loadlift-px4-slot-{instance}.lock"


class InstanceSlots:
    """PX4 instances ``base`` .. ``base + count - 1``, held by this process until ``release``.

    Their ports stay free until PX4 binds them, seconds after the start, so two runs choosing
    at once would both see slot 0 free; each slot's lock file (flock, released by the kernel
    when this process ends however it ends) keeps a second run off it meanwhile."""

    def __init__(self, base: int, locks: list[IO[bytes]]) -> None:
        self.base = base
        self.count = len(locks)
        self._locks = locks

    def release(self) -> None:
        for lock in self._locks:
            lock.close()  # closing the file drops its flock
        self._locks = []

    def __enter__(self) -> InstanceSlots:
        return self

    def __exit__(self, *_: object) -> None:
        self.release()


def _lock_slot(instance: int) -> IO[bytes] | None:
    # Read-only: flock needs no write access, so another user's lock file still locks.
    fd = os.open(_slot_lock_path(instance), os.O_RDONLY | os.O_CREAT, 0o644)
    lock = os.fdopen(fd, "rb")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        return None
    return lock


def reserve_instances(count: int) -> InstanceSlots:
    """The first ``count`` consecutive PX4 instance slots that no other run holds and whose
    ports are free, held until released (``with reserve_instances(n) as slots: ...``)."""
    _check_count(count)
    busy: list[str] = []
    for base in range(0, MAX_INSTANCES - count + 1):
        locks: list[IO[bytes]] = []
        for instance in range(base, base + count):
            lock = _lock_slot(instance)
            if lock is None:
                busy.append(f"instance {instance} (held by another loadlift run)")
                break
            locks.append(lock)
        else:
            taken = _busy_ports(base, count)
            if not taken:
                return InstanceSlots(base, locks)
            busy.append(taken[0])
        for lock in locks:
            lock.close()
    raise _no_slots(count, busy)


@dataclass
class Px4Instance:
    """One running PX4; ``stop`` ends its whole process group."""

    instance: int
    workdir: Path
    popen: subprocess.Popen[bytes]
    started_monotonic_s: float

    @property
    def output_path(self) -> Path:
        return self.workdir / "px4.out"

    @property
    def offboard_url(self) -> str:
        return f"udpin://0.0.0.0:{OFFBOARD_PORT_BASE + self.instance}"

    def output(self) -> str:
        try:
            return self.output_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = 12) -> str:
        return "\n".join(f"    {line}" for line in self.output().splitlines()[-lines:])

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.popen.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=timeout_s)
        # px4 forks helpers while it starts (its client commands): none may outlive it.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=timeout_s)


def _end_with_parent() -> None:
    """In the child before exec: SIGTERM it when the process that started it dies (Linux
    PR_SET_PDEATHSIG), so a launcher killed outright leaves no PX4 running."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _lay_out_workdir(px4_dir: Path, workdir: Path) -> Path:
    """``workdir/bin`` with ``px4`` and the ``px4-<module>`` links PX4's start-up calls."""
    bin_dir = workdir / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    px4 = px4_dir / "bin" / "px4"
    modules_file = px4_dir / "bin" / "MODULES"
    if modules_file.is_file():
        modules = [m for m in modules_file.read_text().split() if m]
    else:  # a PX4 build's bin/ already holds the links: take their names
        modules = [p.name for p in (px4_dir / "bin").iterdir() if p.name.startswith("px4-")]
        modules = [m for m in modules if m != "px4-alias.sh"]
    for name, target in [("px4", px4), *((m, Path("px4")) for m in modules)]:
        link = bin_dir / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target)
    alias = px4_dir / "bin" / "px4-alias.sh"
    if alias.is_file():
        (bin_dir / "px4-alias.sh").write_bytes(alias.read_bytes())
    return bin_dir / "px4"


def start_instance(
    px4_dir: Path,
    instance: int,
    workdir: Path,
    model: str,
    parameters: Mapping[str, str] | None = None,
    extra_env: Mapping[str, str] | None = None,
) -> Px4Instance:
    """Start PX4 instance ``instance`` in the background; ``parameters`` are PX4 parameter
    values applied after the airframe's (``PX4_PARAM_<NAME>``, PX4's own SITL mechanism)."""
    if not 0 <= instance < MAX_INSTANCES:
        raise Px4Error(f"PX4 instance must be 0..{MAX_INSTANCES - 1}, got {instance}")
    px4 = _lay_out_workdir(px4_dir, workdir)
    env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("PX4_PARAM_") and key not in ("PX4_SIMULATOR", "PX4_SIM_MODEL")
    }
    env.update(PX4_SIM_MODEL=model, HEADLESS="1")
    if model == MODEL_SIH:
        env["PX4_SIMULATOR"] = "sihsim"
    env.update({f"PX4_PARAM_{k}": v for k, v in (parameters or {}).items()})
    env.update(extra_env or {})
    output = (workdir / "px4.out").open("wb")
    try:
        popen = subprocess.Popen(
            [str(px4), "-d", "-i", str(instance), "-w", str(workdir), str(px4_dir / "etc")],
            cwd=workdir,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_end_with_parent if sys.platform.startswith("linux") else None,
        )
    except OSError as error:
        raise Px4Error(f"cannot start {px4}: {error}") from None
    finally:
        output.close()
    return Px4Instance(instance, workdir, popen, time.monotonic())


def wait_ready(instances: list[Px4Instance], timeout_s: float) -> None:
    """Wait until every instance's commander says it is ready for take-off (estimator
    converged, preflight checks passed). Raises ``Px4Error`` with the output's tail."""
    deadline = time.monotonic() + timeout_s
    pending = list(instances)
    while pending:
        for instance in list(pending):
            text = instance.output()
            if READY_MARK in text:
                pending.remove(instance)
            elif instance.popen.poll() is not None:
                raise Px4Error(
                    f"PX4 instance {instance.instance} exited with code "
                    f"{instance.popen.returncode} while starting:\n{instance.tail()}"
                )
        if pending and time.monotonic() > deadline:
            instance = pending[0]
            raise Px4Error(
                f"PX4 instance {instance.instance} was not ready for take-off within "
                f"{timeout_s:.0f} s:\n{instance.tail()}"
            )
        if pending:
            time.sleep(0.1)


def set_global_origin(
    instance: int,
    latitude_deg: float,
    longitude_deg: float,
    altitude_m: float,
    timeout_s: float = 10.0,
) -> None:
    """Move EKF2's local-frame origin to the given point, so this instance's local NED frame
    is the fleet's common (arena) frame: SET_GPS_GLOBAL_ORIGIN on its ground-control link,
    repeated until its GPS_GLOBAL_ORIGIN says so. PX4 shifts the local position by the origin
    change (ekf2 ``setEkfGlobalOrigin``)."""
    if not (math.isfinite(latitude_deg) and math.isfinite(longitude_deg)):
        raise Px4Error(f"origin must be finite, got {latitude_deg}, {longitude_deg}")
    system_id = instance + 1
    target = ("127.0.0.1", GCS_LOCAL_PORT_BASE + instance)
    encoder = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    lat_e7 = round(latitude_deg * 1e7)
    lon_e7 = round(longitude_deg * 1e7)
    alt_mm = round(altitude_m * 1000)
    deadline = time.monotonic() + timeout_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.2)
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                next_send = time.monotonic() + 0.5
                for message in (
                    mavlink.MAVLink_set_gps_global_origin_message(
                        system_id, lat_e7, lon_e7, alt_mm, 0
                    ),
                    mavlink.MAVLink_command_long_message(
                        system_id,
                        1,
                        mavlink.MAV_CMD_REQUEST_MESSAGE,
                        0,
                        mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    ),
                ):
                    sock.sendto(message.pack(encoder), target)
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            for message in parser.parse_buffer(data) or []:
                if (
                    message.get_type() == "GPS_GLOBAL_ORIGIN"
                    and message.get_srcSystem() == system_id
                    and abs(message.latitude - lat_e7) <= 1
                    and abs(message.longitude - lon_e7) <= 1
                ):
                    return
    raise Px4Error(
        f"PX4 instance {instance} did not take the fleet origin ({latitude_deg:.7f}, "
        f"{longitude_deg:.7f}) within {timeout_s:.0f} s on UDP {target[1]}"
    )


def hummingbird_parameters(load: str = "slung") -> dict[str, str]:
    """The airframe parameters (``sim_link.px4_airframe``) for the reference vehicle with the
    reference load (``slung``), the reference fixed load (``fixed``) or none."""
    from sim_link.physics.params import REFERENCE_SLUNG_LOAD, FixedLoad, Load, hummingbird
    from sim_link.px4_airframe import parameter_environment

    loads: dict[str, Load | None] = {
        "slung": REFERENCE_SLUNG_LOAD,
        "fixed": FixedLoad(0.1, (0.0, 0.0, 0.05)),
        "none": None,
    }
    env = parameter_environment(hummingbird, loads[load])
    return {name.removeprefix("PX4_PARAM_"): value for name, value in env.items()}


@contextlib.contextmanager
def px4_on_the_plant(
    px4_dir: Path,
    logs: Path,
    *,
    vehicles: int = 1,
    speed: float = 1.0,
    load: str = "slung",
    sensor_noise: float = 1.0,
    extra_env: Mapping[str, str] | None = None,
) -> Iterator[list[Px4Instance]]:
    """``python -m sim_link --hil`` and ``vehicles`` real PX4 instances flying it, each one's
    local frame on the plant's arena frame; everything ends on leaving the block."""
    from sim_link.mavlink_endpoint import Home

    slots = reserve_instances(vehicles)
    base = slots.base
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / "sim_link.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    with log_path.open("w") as log:
        plant = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sim_link",
                "--hil",
                "--vehicles",
                str(vehicles),
                "--load",
                load,
                "--hil-port-base",
                str(SIMULATOR_PORT_BASE + base),
                "--system-id-base",
                str(base + 1),
                "--offboard-port-base",
                str(OFFBOARD_PORT_BASE + base),
                "--speed",
                str(speed),
                "--sensor-noise",
                str(sensor_noise),
            ],
            cwd=REPO_ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=True,
        )
    instances: list[Px4Instance] = []
    try:
        deadline = time.monotonic() + 120.0
        while "; ready after " not in log_path.read_text(errors="replace"):
            if plant.poll() is not None or time.monotonic() > deadline:
                raise Px4Error(f"sim_link --hil did not start:\n{log_path.read_text()[-1500:]}")
            time.sleep(0.05)
        parameters = hummingbird_parameters(load)
        for i in range(vehicles):
            instances.append(
                start_instance(
                    px4_dir, base + i, logs / f"px4-{i}", MODEL_HIL, parameters, extra_env
                )
            )
        wait_ready(instances, 120.0)
        home = Home()
        for instance in instances:
            set_global_origin(
                instance.instance, home.latitude_deg, home.longitude_deg, home.altitude_m
            )
        yield instances
    finally:
        for instance in instances:
            instance.stop()
        with contextlib.suppress(ProcessLookupError):
            plant.send_signal(signal.SIGINT)
        try:
            plant.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(plant.pid, signal.SIGKILL)
            plant.wait()
        slots.release()
