"""``loadlift bench report``: the benchmarks this machine can run, one after another, written up
as one dated results page (``docs/results/YYYY-MM-DD-report.md``) with every number against its
target.

Each benchmark runs as its own ``loadlift bench NAME ... --json`` process, exactly the command
the page names, so a number on the page can be measured again by hand, and one benchmark's
compiled kernels, threads and sessions never touch the next one's timing.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any

from groundstation.bench_report import table, write_report
from groundstation.processes import REPO_ROOT, Child

PAGE_SUFFIX = "-report.md"
DEFAULT_OUT = Path("docs") / "results"
# A benchmark that runs longer than this has hung: it is stopped and reported as failed.
BENCH_TIMEOUT_S = 1200.0


class Relation(Enum):
    AT_LEAST = ">="
    AT_MOST = "<="
    EQUALS = "="
    BETWEEN = "in"


@dataclass(frozen=True)
class Target:
    relation: Relation
    value: float | bool | tuple[float, float]  # a (low, high) pair for BETWEEN

    def met(self, measured: Any) -> bool:
        if self.relation is Relation.EQUALS:
            return bool(measured == self.value)
        if not isinstance(measured, int | float) or isinstance(measured, bool):
            return False  # missing, or not a number: not met
        if not math.isfinite(measured):
            return False
        if isinstance(self.value, tuple):
            low, high = self.value
            return low <= measured <= high
        if self.relation is Relation.AT_LEAST:
            return measured >= self.value
        return measured <= self.value

    def text(self) -> str:
        if isinstance(self.value, tuple):
            return f"{_number(self.value[0])} to {_number(self.value[1])}"
        value = str(self.value).lower() if isinstance(self.value, bool) else _number(self.value)
        return f"{self.relation.value} {value}"


@dataclass(frozen=True)
class Row:
    """One line of a benchmark's table: a measured number and, if it has one, its target."""

    measure: str
    value: Any
    target: Target | None = None
    target_text: str = ""  # a target without a number to check (the memory of a soak)

    @property
    def verdict(self) -> str:
        if self.target is None:
            return ""
        return "pass" if self.target.met(self.value) else "miss"

    def cells(self) -> list[str]:
        target = self.target.text() if self.target is not None else self.target_text
        return [self.measure, _value(self.value), target, self.verdict]


@dataclass(frozen=True)
class Benchmark:
    name: str
    what: str
    needs_px4: bool
    report_options: tuple[str, ...]
    quick_options: tuple[str, ...] | None  # None: no shorter run exists; left out of --quick
    rows: Callable[[dict[str, Any]], list[Row]]

    def command(self, quick: bool, px4_dir: Path | None) -> list[str]:
        options = (self.quick_options or ()) if quick else self.report_options
        px4 = ["--px4-dir", str(px4_dir)] if self.needs_px4 and px4_dir is not None else []
        return ["loadlift", "bench", self.name, *options, *px4, "--json"]


def _flat_rows(
    measures: Sequence[tuple[str, str, Relation | None]],
) -> Callable[[dict[str, Any]], list[Row]]:
    """Rows for a benchmark whose JSON is one flat object: (key, label, relation); the target's
    value is the one the benchmark states in its own ``targets``, so it lives in one place."""

    def rows(result: dict[str, Any]) -> list[Row]:
        targets = result.get("targets") or {}
        out = []
        for key, label, relation in measures:
            stated = targets.get(key)
            target = (
                Target(relation, stated)
                if relation is not None and isinstance(stated, int | float)
                else None
            )
            out.append(Row(label, result.get(key), target))
        return out

    return rows


def _soak_rows(result: dict[str, Any]) -> list[Row]:
    rows = _flat_rows(
        [
            ("messages_received", "messages received", None),
            ("messages_lost_on_link", "messages lost on the link", None),
            ("messages_lost_in_recording", "messages lost in the recording", Relation.AT_MOST),
            ("recording_mb", "recording (MB)", None),
        ]
    )(result)
    growth = [
        memory.get("growth_mb")
        for memory in (result.get("memory") or {}).values()
        if isinstance(memory.get("growth_mb"), int | float)
    ]
    stated = (result.get("targets") or {}).get("memory", "")
    rows.append(
        Row("largest memory growth of a process (MB)", max(growth, default=None), None, stated)
    )
    return rows


def _hil_rows(result: dict[str, Any]) -> list[Row]:
    rows = []
    for run in result.get("runs", []):
        n = run.get("px4_instances")
        rows += [
            Row(f"{n} PX4: real-time factor", run.get("real_time_factor")),
            Row(
                f"{n} PX4: HIL_SENSOR rate per instance (Hz, nominal "
                f"{_value(run.get('sensor_rate_hz_nominal'))})",
                run.get("sensor_rate_hz_per_instance"),
            ),
            Row(f"{n} PX4: lockstep round trip p50 (ms)", run.get("lockstep_round_trip_ms_p50")),
            Row(f"{n} PX4: lockstep round trip p99 (ms)", run.get("lockstep_round_trip_ms_p99")),
            # A time-out is a tick the plant took without PX4's answer: lockstep broken.
            Row(
                f"{n} PX4: lockstep time-outs",
                run.get("lockstep_timeouts"),
                Target(Relation.EQUALS, 0),
            ),
            Row(f"{n} PX4: boot to ready (s)", run.get("boot_to_ready_s")),
        ]
    return rows


# sim_link's stand-in is held to real PX4 on the same plant: tracking RMS within 25 % of PX4's
# (groundstation.bench_autopilots, standin_within_25_percent).
STANDIN_RATIO_BAND = 0.25


def _autopilot_rows(result: dict[str, Any]) -> list[Row]:
    rows = []
    for method, ratio in (result.get("standin_tracking_rms_vs_px4") or {}).items():
        band = Target(Relation.BETWEEN, (1.0 - STANDIN_RATIO_BAND, 1.0 + STANDIN_RATIO_BAND))
        rows.append(Row(f"{method}: stand-in tracking RMS / PX4's", ratio, band))
    for backend in ("sim_link", "px4"):
        measured = result.get(backend) or {}
        for method, mission in (measured.get("missions") or {}).items():
            rows += [
                Row(f"{backend}, {method}: tracking RMS (m)", mission.get("tracking_rms_m")),
                Row(
                    f"{backend}, {method}: residual swing (deg)", mission.get("residual_swing_deg")
                ),
            ]
        for step in ("north_step", "yaw_step"):
            metrics = measured.get(step) or {}
            label = step.replace("_", " ")
            rows += [
                Row(f"{backend}, {label}: rise 10-90 % (s)", metrics.get("rise_time_s")),
                Row(f"{backend}, {label}: overshoot", metrics.get("overshoot")),
                Row(f"{backend}, {label}: settled (s)", metrics.get("settling_time_s")),
            ]
    return rows


_TARGET_KEY = re.compile(r"^(?P<key>[a-z0-9_]+)(?P<relation><=|>=)(?P<value>[0-9.]+)$")


def _fleet_rows(result: dict[str, Any]) -> list[Row]:
    """Each run's targets as the consensus runner states and checks them on the flight."""
    rows = []
    counts: dict[str, int] = {}
    for run in result.get("runs", []):
        case = run.get("case", "?")
        counts[case] = counts.get(case, 0) + 1
        name = f"{case}, run {counts[case]}"
        rows.append(Row(f"{name}: flown", run.get("ok"), Target(Relation.EQUALS, True)))
        for key, met in (run.get("targets") or {}).items():
            match = _TARGET_KEY.match(key)
            if match is None:  # a target without a number of its own (a ratio to the leader)
                rows.append(Row(f"{name}: {key}", met, Target(Relation.EQUALS, True)))
                continue
            target = Target(Relation(match["relation"]), float(match["value"]))
            rows.append(Row(f"{name}: {match['key']}", run.get(match["key"]), target))
        rows.append(Row(f"{name}: origin placement (m)", run.get("origin_placement_max_m")))
    hover = result.get("sih_hover") or {}
    for key, label in (
        ("true_drift_north_m", "PX4 SIH hovering alone: true drift north (m)"),
        ("true_drift_east_m", "PX4 SIH hovering alone: true drift east (m)"),
        ("estimate_error_max_m", "PX4 SIH hovering alone: estimate error max (m)"),
    ):
        if key in hover:
            rows.append(Row(label, hover[key]))
    return rows


BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark(
        "plant",
        "how fast the plant runs, with the controller in the loop",
        needs_px4=False,
        report_options=("--steps", "120000", "--batch", "256"),
        quick_options=("--steps", "20000", "--batch", "32"),
        rows=_flat_rows(
            [
                ("plant_steps_per_s", "plant steps/s, one vehicle", Relation.AT_LEAST),
                ("batch_vehicle_steps_per_s", "vehicle steps/s, batched", Relation.AT_LEAST),
                ("batch_rollouts", "rollouts in the batch", None),
                ("world_chunked_steps_per_s", "steps/s as the real-time world steps", None),
                ("python_api_steps_per_s", "steps/s through Plant.step_motors", None),
                (
                    "reference_maneuver_residual_swing_deg",
                    "reference maneuver: residual swing (deg)",
                    None,
                ),
                (
                    "rk4_vs_dop853_max_position_error_m",
                    "RK4 against DOP853: position error (m)",
                    None,
                ),
            ]
        ),
    ),
    Benchmark(
        "link",
        "the plant (sim_link), vehicle processes and Zenoh: telemetry latency, setpoint "
        "period, drops",
        needs_px4=False,
        report_options=("--vehicles", "4", "--duration-s", "10"),
        quick_options=("--vehicles", "1", "--duration-s", "3"),
        rows=_flat_rows(
            [
                ("vehicles", "vehicles", None),
                ("telemetry_latency_ms_p50", "telemetry latency p50 (ms)", Relation.AT_MOST),
                ("telemetry_latency_ms_p99", "telemetry latency p99 (ms)", Relation.AT_MOST),
                ("telemetry_latency_ms_max", "telemetry latency max (ms)", None),
                ("telemetry_drop_fraction", "telemetry drop fraction", Relation.AT_MOST),
                ("setpoint_period_ms_p50", "setpoint period p50 (ms)", None),
                ("setpoint_period_ms_p99", "setpoint period p99 (ms)", Relation.AT_MOST),
                ("setpoint_gaps_over_500ms", "setpoint gaps over 500 ms", Relation.AT_MOST),
                ("sim_overruns", "plant overruns", None),
            ]
        ),
    ),
    Benchmark(
        "link-faults",
        "the default mission clean and with 20 % MAVLink loss and 50 ms latency",
        needs_px4=False,
        report_options=(),
        quick_options=None,
        rows=_flat_rows(
            [
                ("faulty_ok", "mission with faults completed", Relation.EQUALS),
                ("residual_swing_deg_clean", "residual swing, clean (deg)", None),
                ("residual_swing_deg_faulty", "residual swing, faulty (deg)", None),
                ("residual_swing_ratio", "residual swing, faulty / clean", Relation.AT_MOST),
                ("tracking_rms_m_clean", "tracking RMS, clean (m)", None),
                ("tracking_rms_m_faulty", "tracking RMS, faulty (m)", None),
                ("link_latency_ms_faulty", "measured link latency, faulty (ms)", None),
            ]
        ),
    ),
    Benchmark(
        "fuzz",
        "hypothesis fuzzing of the decoders, validators and the MAVLink endpoint, then "
        "hostile commands to a real vehicle process",
        needs_px4=False,
        report_options=("--cases", "5000", "--live-cases", "200"),
        quick_options=("--cases", "200", "--live-cases", "0"),
        # The benchmark's own "cases" target (100,000) is its full run's size, not a result.
        rows=_flat_rows(
            [
                ("cases", "cases", None),
                ("crashes", "crashes", Relation.AT_MOST),
                ("nonfinite_setpoints_sent", "non-finite setpoints sent", Relation.AT_MOST),
                ("wall_s", "wall time (s)", None),
            ]
        ),
    ),
    Benchmark(
        "soak",
        "vehicles' telemetry into the link and a Rerun recording: messages lost, memory",
        needs_px4=False,
        report_options=("--vehicles", "4", "--soak-s", "30"),
        quick_options=("--vehicles", "1", "--soak-s", "5"),
        rows=_soak_rows,
    ),
    Benchmark(
        "hil",
        "real PX4 SITL in lockstep on sim_link's plant: real-time factor, sensor rate, "
        "lockstep round trip",
        needs_px4=True,
        report_options=("--px4-instances", "1,4", "--duration-s", "10"),
        quick_options=("--px4-instances", "1", "--duration-s", "5"),
        rows=_hil_rows,
    ),
    Benchmark(
        "autopilots",
        "the PX4 stand-in (sim_link) against real PX4 on the same plant",
        needs_px4=True,
        report_options=(),
        quick_options=None,
        rows=_autopilot_rows,
    ),
    Benchmark(
        "fleet",
        "consensus with every vehicle in its own local frame, on sim_link and PX4 SIH",
        needs_px4=True,
        report_options=("--runs", "1"),
        quick_options=None,
        rows=_fleet_rows,
    ),
)
NAMES = tuple(b.name for b in BENCHMARKS)


class ReportError(RuntimeError):
    """The report cannot start or cannot be written; the text says what to do."""


@dataclass
class Outcome:
    benchmark: Benchmark
    command: list[str]
    wall_s: float
    result: dict[str, Any] | None
    error: str = ""
    rows: list[Row] = field(default_factory=list)

    @property
    def targets(self) -> int:
        return sum(1 for r in self.rows if r.target is not None)

    @property
    def met(self) -> int:
        return sum(1 for r in self.rows if r.verdict == "pass")


@dataclass(frozen=True)
class ReportConfig:
    out_dir: Path
    quick: bool = False
    only: tuple[str, ...] = ()
    px4_dir: Path | None = None
    no_px4: bool = False
    json_output: bool = False

    def command(self) -> str:
        """The command line that makes this page (``--json`` changes only stdout)."""
        words = ["loadlift", "bench", "report"]
        if self.quick:
            words.append("--quick")
        if self.only:
            words += ["--only", ",".join(self.only)]
        if self.no_px4:
            words.append("--no-px4")
        if self.px4_dir is not None:
            words += ["--px4-dir", str(self.px4_dir)]
        if self.out_dir != DEFAULT_OUT:
            words += ["--out", str(self.out_dir)]
        return " ".join(words)


def find_px4(explicit: Path | None, no_px4: bool) -> tuple[Path | None, str]:
    """The PX4 build to use and, when there is none, why: ``--px4-dir`` must hold one (asked
    for, so its absence is an error); ``$LOADLIFT_PX4_DIR`` and ``../shared/px4-sitl`` are
    looked at, and their absence only skips the PX4 benchmarks."""
    from groundstation import px4_sitl

    if no_px4:
        return None, "--no-px4"
    if explicit is not None:
        try:
            return px4_sitl.find_px4_dir(explicit), ""
        except px4_sitl.Px4Error as error:
            raise ReportError(str(error)) from None
    places = []
    if os.environ.get(px4_sitl.PX4_DIR_ENV):
        places.append(Path(os.environ[px4_sitl.PX4_DIR_ENV]))
    places.append(px4_sitl.default_px4_dir())
    for place in places:
        with contextlib.suppress(px4_sitl.Px4Error):
            return px4_sitl.find_px4_dir(place), ""
    where = " or ".join(str(p.expanduser().resolve()) for p in places)
    return None, f"no PX4 SITL build at {where} (pass --px4-dir DIR or set LOADLIFT_PX4_DIR)"


def plan(
    config: ReportConfig, px4_dir: Path | None, px4_absent: str
) -> tuple[list[Benchmark], dict[str, str]]:
    """The benchmarks to run, in order, and the ones left out with the reason."""
    chosen = [b for b in BENCHMARKS if not config.only or b.name in config.only]
    runs: list[Benchmark] = []
    skipped: dict[str, str] = {}
    for benchmark in chosen:
        if benchmark.needs_px4 and px4_dir is None:
            skipped[benchmark.name] = f"needs real PX4: {px4_absent}"
        elif config.quick and benchmark.quick_options is None:
            skipped[benchmark.name] = "--quick: it flies whole missions, which have no shorter run"
        else:
            runs.append(benchmark)
    return runs, skipped


def page_path(out_dir: Path, day: datetime.date) -> Path:
    return out_dir / f"{day.isoformat()}{PAGE_SUFFIX}"


def check_writable(out_dir: Path) -> None:
    """Before minutes of benchmarks: the folder exists (or is made) and takes a file."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".loadlift-write-check-"):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ReportError(
            f"cannot write the results page into {out_dir} ({reason}): pass --out DIR with a "
            "folder you can write"
        ) from None


class Progress:
    """Which benchmark runs and for how long, on stderr: a line that ticks on a terminal, a
    line every 30 s in a log."""

    LOG_EVERY_S = 30.0

    def __init__(self, stream: IO[str], total: int) -> None:
        self.stream = stream
        self.total = total
        self.ticking = stream.isatty()
        self.report_started = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def say(self, text: str) -> None:
        line = f"loadlift bench report: {text}"
        print(("\r\033[K" if self.ticking else "") + line, file=self.stream, flush=True)

    def start(self, index: int, name: str, command: str) -> None:
        self.say(f"[{index}/{self.total}] {name}: {command}")
        self._stop.clear()
        self._thread = threading.Thread(target=self._tick, args=(index, name), daemon=True)
        self._thread.start()

    def finish(self, index: int, name: str, text: str) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.say(f"[{index}/{self.total}] {name}: {text}")

    def _tick(self, index: int, name: str) -> None:
        started = time.monotonic()
        period = 1.0 if self.ticking else self.LOG_EVERY_S
        while not self._stop.wait(period):
            now = time.monotonic()
            line = (
                f"[{index}/{self.total}] {name}: running, {_clock(now - started)} "
                f"(report {_clock(now - self.report_started)})"
            )
            if self.ticking:
                print(f"\r\033[K{line}", end="", file=self.stream, flush=True)
            else:
                print(f"loadlift bench report: {line}", file=self.stream, flush=True)


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    return f"{minutes}:{secs:02d}"


def run_one(benchmark: Benchmark, command: list[str], logs: Path) -> Outcome:
    """``command`` (``loadlift bench NAME ... --json``) as ``python -m groundstation``, in its
    own session; stopped with Ctrl-C's SIGINT first, killed if it will not end."""
    stdout_path = logs / f"{benchmark.name}.json.log"
    stderr_path = logs / f"{benchmark.name}.log"
    started = time.monotonic()
    with stdout_path.open("w") as stdout, stderr_path.open("w") as stderr:
        popen = subprocess.Popen(
            [sys.executable, "-m", "groundstation", *command[1:]],
            cwd=REPO_ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
            text=True,
            start_new_session=True,
        )
        child = Child(benchmark.name, popen, stderr_path, None)
        try:
            popen.wait(timeout=BENCH_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            child.stop(timeout_s=30.0)
            return Outcome(
                benchmark,
                command,
                time.monotonic() - started,
                None,
                f"still running after {BENCH_TIMEOUT_S:.0f} s: stopped (its log: {stderr_path})",
            )
        finally:
            child.stop(timeout_s=30.0)  # also on Ctrl-C; a no-op once it has exited
    wall_s = time.monotonic() - started
    lines = stdout_path.read_text().strip().splitlines()
    try:
        result = json.loads(lines[-1])
        if not isinstance(result, dict):
            raise ValueError(lines[-1])
    except (IndexError, ValueError):
        said = [line for line in stderr_path.read_text().splitlines() if line.strip()]
        last = said[-1] if said else f"no output, exit code {popen.returncode}"
        return Outcome(
            benchmark,
            command,
            wall_s,
            None,
            f"{last} (exit code {popen.returncode}; its log: {stderr_path})",
        )
    return Outcome(benchmark, command, wall_s, result, rows=benchmark.rows(result))


def run_report(config: ReportConfig) -> dict[str, Any]:
    """Runs the benchmarks and writes the page; raises ``ReportError`` before running any when
    the page could not be written or PX4 was asked for and is not there."""
    unknown = [n for n in config.only if n not in NAMES]
    if unknown:
        raise ReportError(
            f"--only: no benchmark {', '.join(unknown)} (choose from {', '.join(NAMES)})"
        )
    check_writable(config.out_dir)
    px4_dir, px4_absent = find_px4(config.px4_dir, config.no_px4)
    runs, skipped = plan(config, px4_dir, px4_absent)
    asked_px4 = [n for n in config.only if n in skipped and skipped[n].startswith("needs real PX4")]
    if asked_px4 and not config.no_px4:
        raise ReportError(f"{', '.join(asked_px4)} {skipped[asked_px4[0]]}")
    if not runs:
        raise ReportError(
            "nothing to run: " + "; ".join(f"{n} ({why})" for n, why in skipped.items())
        )
    for name, why in skipped.items():
        print(f"loadlift bench report: skipping {name}: {why}", file=sys.stderr, flush=True)

    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-report-"))
    progress = Progress(sys.stderr, len(runs))
    load_start = os.getloadavg()[0]
    day = datetime.date.today()
    outcomes = []
    for index, benchmark in enumerate(runs, start=1):
        command = benchmark.command(config.quick, px4_dir)
        progress.start(index, benchmark.name, " ".join(command))
        outcome = run_one(benchmark, command, logs)
        outcomes.append(outcome)
        if outcome.error:
            said = f"failed after {outcome.wall_s:.0f} s: {outcome.error}"
        else:
            said = f"{outcome.met} of {outcome.targets} targets met, {outcome.wall_s:.0f} s"
        progress.finish(index, benchmark.name, said)
    load_end = os.getloadavg()[0]

    path = page_path(config.out_dir, day)
    try:
        _write_page(path, config, outcomes, skipped, (load_start, load_end))
    except OSError as error:
        raise ReportError(
            f"cannot write {path} ({error.strerror}): pass --out DIR with a folder you can write"
        ) from None
    return {
        "benchmark": "report",
        "page": str(path),
        "quick": config.quick,
        "date": day.isoformat(),
        "targets_met": sum(o.met for o in outcomes),
        "targets": sum(o.targets for o in outcomes),
        "failed": [o.benchmark.name for o in outcomes if o.error],
        "skipped": skipped,
        "logs": str(logs),
        "benchmarks": {
            o.benchmark.name: {
                "command": " ".join(o.command),
                "wall_s": round(o.wall_s, 1),
                "targets_met": o.met,
                "targets": o.targets,
                "error": o.error or None,
                "result": o.result,
            }
            for o in outcomes
        },
    }


def _commit() -> str:
    """The checkout's commit, as a short hash (and whether it has local changes)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return f"{head} with local changes" if dirty else head


def _write_page(
    path: Path,
    config: ReportConfig,
    outcomes: list[Outcome],
    skipped: dict[str, str],
    load: tuple[float, float],
) -> None:
    commit = _commit()
    intro = [
        f"`{config.command()}`"
        + (f" at commit {commit}" if commit else "")
        + ": every benchmark below ran on its own, one after another, as the command under "
        "its heading. A target is the benchmark's own; pass or miss is this run's number "
        "against it.",
        "",
        f"1-minute load average {load[0]:.2f} at the start, {load[1]:.2f} at the end (other "
        "work on the machine slows the real-time benchmarks).",
    ]
    if config.quick:
        intro += [
            "",
            "`--quick`: shorter runs with fewer vehicles than the targets are stated for; the "
            "numbers show the benchmarks work, not what the machine does.",
        ]
    summary = table(
        ["benchmark", "targets met", "wall time (s)"],
        [
            [
                f"[{o.benchmark.name}](#{o.benchmark.name})",
                "failed" if o.error else f"{o.met} of {o.targets}",
                f"{o.wall_s:.0f}",
            ]
            for o in outcomes
        ]
        + [[name, f"skipped: {why}", ""] for name, why in skipped.items()],
    )
    sections = [("Summary", summary)]
    for outcome in outcomes:
        what = outcome.benchmark.what
        body = f"{what[0].upper()}{what[1:]}.\n\n`{' '.join(outcome.command)}`"
        if outcome.error:
            body += f"\n\nFailed: {outcome.error}"
        else:
            body += f" ({outcome.wall_s:.0f} s)\n\n" + table(
                ["measure", "value", "target", "result"], [r.cells() for r in outcome.rows]
            )
            problems = reported_errors(outcome.result or {})
            if problems:
                body += "\n\nWhat the benchmark reported going wrong:\n\n" + "\n".join(
                    f"- {problem}" for problem in problems
                )
        sections.append((outcome.benchmark.name, body))
    write_report(path, "Benchmark report", "\n".join(intro), sections)


def reported_errors(result: dict[str, Any]) -> list[str]:
    """The errors a benchmark's JSON names (a mission that failed, a run that did not fly), so
    the page says why a number is missing, not only that it is."""
    found = []
    errors = result.get("errors")
    if isinstance(errors, dict):
        found += [f"{name}: {text}" for name, text in errors.items() if text]
    if isinstance(result.get("error"), str) and result["error"]:
        found.append(result["error"])
    runs = result.get("runs")
    for run in runs if isinstance(runs, list) else []:
        if isinstance(run, dict) and run.get("error"):
            found.append(f"{run.get('case', 'a run')}: {run['error']}")
    return [" ".join(text.split()) for text in found]  # one line each in the page


def _number(value: float) -> str:
    if isinstance(value, int) or (isinstance(value, float) and value.is_integer()):
        return f"{int(value)}"
    return f"{value:.4g}"


def _value(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return _number(value) if math.isfinite(value) else str(value)
    return str(value)


def print_summary(summary: dict[str, Any]) -> None:
    """The page's summary on stdout, for a terminal."""
    for name, run in summary["benchmarks"].items():
        state = (
            f"failed: {run['error']}"
            if run["error"]
            else f"{run['targets_met']} of {run['targets']} targets met"
        )
        print(f"{name:12s} {state}  ({run['wall_s']:.0f} s)")
    for name, why in summary["skipped"].items():
        print(f"{name:12s} skipped: {why}")
    print(f"page: {summary['page']}")


def main(config: ReportConfig) -> int:
    try:
        summary = run_report(config)
    except ReportError as error:
        print(f"loadlift bench report: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # the running benchmark has been stopped (run_one)
        print("\nloadlift bench report: interrupted; no page written", file=sys.stderr)
        return 130
    if config.json_output:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    return 1 if summary["failed"] else 0
