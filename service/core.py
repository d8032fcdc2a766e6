"""The control core: the 20 Hz loop in a process of its own, isolated from HTTP and OPC UA.

The core owns the simulated cell, the ONNX sessions it runs, the safety filter (inside
`Cell.step`) and the KPIs. It waits for each absolute deadline with
`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`, runs at SCHED_FIFO where the host
allows it, reads the commands that arrived since the last tick, runs one tick and
publishes a report. The interface process (service/runtime.py) validates, audits and
records every change, then sends the core a command; it never touches the cell. So
however busy its event loop or its GIL, the core keeps its deadlines.

    interface process                          control core process
    REST, OPC UA, page, audit, state file      cell, policy, safety filter, KPIs
        |  Load / Select / Run / Brake / Separation / Quit  (pipe, one atomic write each)
        +------------------------------------------------------------> drained every tick
        <------------------------------------------------------------+
           Ready / Loaded / Report (one per tick, dropped if the reader stalls)
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import math
import os
import pickle
import signal
import sys
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from policy_store.errors import ArchiveError
from policy_store.manifest import Layouts
from service.channel import ChannelClosedError, Reader, Writer
from sim_client.config import CellConfig

if TYPE_CHECKING:
    from sim_client.cell import Cell

# The interface process imports this module for its messages (and unpickles them from
# here): MuJoCo and ONNX Runtime are imported by ControlCore, in the core process only.

log = logging.getLogger(__name__)

RunState = Literal["running", "stopped", "estop"]
LATE_THRESHOLD = 0.001  # s: a tick starting later than this after its deadline is "late"
ARCHIVES_KEPT = 6  # loaded archives the core keeps (the active one and the store's rollback history)
REST_SPEED = 1e-3  # rad/s: the fastest joint below this is "at rest"
ORPHAN_BRAKE_TICKS = 40  # ticks the core brakes for when the interface process vanished, before it exits
# How long before a deciding tick's deadline the core runs that decision's path, output
# discarded (`ControlCore.warm`). After a 50 ms sleep the first ONNX Runtime call on this
# 2-core VM takes p50 0.29 / p99 0.47 ms, whatever the graph; right after a warm-up call,
# 0.05 / 0.11 ms. The warmth is gone after a further 2 ms of sleep (p50 0.15), so the core
# spins the rest of the lead. docs/service.md#inference-in-the-loop.
WARM_LEAD = 0.0015
WARM_PASS_NS = 600_000  # both passes take p50 0.95, p99 1.5 ms cold: the second runs only with this left


# --- commands (interface -> core) --------------------------------------------------------
@dataclass(frozen=True)
class Load:
    """Load (and keep) the archive at `path`; answered by `Loaded`."""

    path: str


@dataclass(frozen=True)
class Select:
    """Run `entry` of archive `archive` from the next tick; its report carries `token`."""

    archive: str
    entry: str
    token: int


@dataclass(frozen=True)
class Run:
    state: RunState


@dataclass(frozen=True)
class Brake:
    """Brake from the next tick and stay stopped, whatever comes after (a stop signal)."""

    reason: str


@dataclass(frozen=True)
class Separation:
    """The safety scanner's separation distance in m (None: no reading, the simulated person only)."""

    radius: float | None


@dataclass(frozen=True)
class Quit:
    pass


# --- replies (core -> interface) ------------------------------------------------------------
@dataclass(frozen=True)
class Ready:
    pid: int
    scheduler: str
    render: tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None
    """the cell as it starts (Report.render), for the page before the first tick."""


@dataclass(frozen=True)
class Loaded:
    path: str
    archive: str | None
    error: str | None = None
    kind: str | None = None
    """the ArchiveError's class name when loading raised one (policy_store.errors.rebuild)."""
    reason: str | None = None
    file: str | None = None

    @classmethod
    def failed(cls, path: str, exc: Exception) -> Loaded:
        if isinstance(exc, ArchiveError):
            file = str(exc.path) if exc.path is not None else None
            return cls(path, None, f"{type(exc).__name__}: {exc}", type(exc).__name__, exc.reason, file)
        return cls(path, None, f"{type(exc).__name__}: {exc}")


@dataclass
class TickSnapshot:
    """What the loop publishes after every tick (REST status, OPC UA nodes, the page)."""

    tick: int = 0
    time: float = 0.0  # simulated seconds since the service started
    wall: float = 0.0  # unix time
    state: RunState = "stopped"
    phase: str = "idle"
    episode: int = 0
    joint_pos: list[float] = field(default_factory=lambda: [0.0] * 6)
    joint_vel: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_speed: float = 0.0
    belt_speed: float = 0.0
    person_radius: float = 3.0
    person_separation: float = 3.0
    separation_input: float | None = None
    """the safety input's separation distance in force (m), None without one."""
    protective_stop: bool = False
    reduced_speed: bool = False
    fallback_active: bool = False
    entry: str = ""
    entry_weights: list[float] = field(default_factory=list)
    predicted: list[float] = field(default_factory=list)
    kpis: dict[str, int | float | None] = field(default_factory=dict)
    totals: dict[str, int | float] = field(default_factory=dict)
    loop: dict[str, float] = field(default_factory=dict)
    record: Any = None
    """the state record this tick ran with (set by the interface process)."""


@dataclass(frozen=True)
class Report:
    """One tick, as the core ran it."""

    snapshot: TickSnapshot
    started: float  # time.monotonic() at the tick's start (CLOCK_MONOTONIC: the same in both processes)
    lateness: float
    compute_s: float
    inference_s: float
    decided: bool
    fallback: str | None
    counts: dict[str, int]  # ticks, late, missed, fallbacks, dropped_reports: the core's own
    switch: int | None  # the token of the Select this tick applied first
    warm_s: float  # the warm-up pass before this tick's deadline (observation and inference), 0 if none
    render: tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
    at_rest: bool


@dataclass(frozen=True)
class CoreConfig:
    """What the core needs to start: picklable, since the core is spawned."""

    period: float
    seed: int
    cell: CellConfig
    layouts: Layouts
    config_hash: str | None
    archive: str  # path of the archive to start on
    entry: str
    run: RunState = "stopped"
    priority: int = 10  # SCHED_FIFO priority to ask for; 0: stay SCHED_OTHER
    warm_lead: float = WARM_LEAD  # s before a deciding tick's deadline to warm its path; 0: no warm-up
    log_level: int = logging.INFO


class _Act(Protocol):
    id: str

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]: ...


class GuardedPolicy:
    """The selected entry behind the act() contract, with the scripted action as its fallback.

    An exception or a non-finite action from ONNX Runtime is replaced by the fallback
    for that decision, and `reason` says why.
    """

    def __init__(self, fallback: NDArray[np.float32]) -> None:
        self.fallback = fallback
        self.entry: _Act | None = None
        self.reason: str | None = None

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        assert self.entry is not None
        try:
            action = self.entry.act(obs)
        except Exception:
            log.exception("inference failed for %s", self.entry.id)
            self.reason = "inference_error"
            return self.fallback
        if not np.all(np.isfinite(action)):
            self.reason = "non_finite"
            return self.fallback
        return action


# --- deadlines --------------------------------------------------------------------------
class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
EINTR = 4


def _libc_sleeper() -> Any:
    try:
        f = ctypes.CDLL(None, use_errno=True).clock_nanosleep
    except (AttributeError, OSError):
        return None
    f.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    f.restype = ctypes.c_int
    return f


_CLOCK_NANOSLEEP = _libc_sleeper()


def sleep_until(deadline_ns: int) -> None:
    """Sleep until CLOCK_MONOTONIC reaches `deadline_ns`: an absolute deadline, so no drift."""
    if _CLOCK_NANOSLEEP is None:  # not Linux/glibc: the relative sleep is the best there is
        time.sleep(max(0.0, (deadline_ns - time.monotonic_ns()) / 1e9))
        return
    ts = _Timespec(deadline_ns // 1_000_000_000, deadline_ns % 1_000_000_000)
    while _CLOCK_NANOSLEEP(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(ts), None) == EINTR:
        pass  # returns the error number itself; EINTR: a signal, sleep on to the same deadline


def raise_priority(priority: int) -> str:
    """SCHED_FIFO at `priority` if the host allows it, else the default; says which it got."""
    if priority > 0 and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return f"SCHED_FIFO {priority}"
        except (PermissionError, OSError) as exc:
            log.warning(
                "control core: SCHED_FIFO %d refused (%s); running SCHED_OTHER. Allow it with an "
                "RLIMIT_RTPRIO of at least that (systemd LimitRTPRIO=, docker --ulimit rtprio=) or "
                "CAP_SYS_NICE (docs/deploy.md#real-time-priority)",
                priority,
                exc,
            )
    return f"SCHED_OTHER nice {os.nice(0)}"


# --- the core ---------------------------------------------------------------------------
class ControlCore:
    """The cell, its policy and the loop. Runs in its own process (`main`); tests drive `tick` directly."""

    def __init__(self, config: CoreConfig) -> None:
        from policy_store.loader import load_archive
        from sim_client.cell import Cell
        from sim_client.control import DeployedPolicy
        from sim_client.mjlog import route_warnings_to_logging
        from sim_client.scripted import scripted_action

        route_warnings_to_logging()  # MuJoCo's warnings into the service's log, not MUJOCO_LOG.TXT

        self._load_archive = load_archive
        self.config = config
        self.cell: Cell = Cell(config.cell)
        self.stack = DeployedPolicy(self.cell)
        self.guard = GuardedPolicy(scripted_action())
        self.archives: OrderedDict[str, Any] = OrderedDict()  # archive id -> LoadedArchive
        self.paths: dict[str, str] = {}  # path -> archive id
        archive = self.load(config.archive)
        self.entry: Any = archive.by_id[config.entry]
        self.run: RunState = config.run
        self.braking: str | None = None  # why, once a Brake came: stopped for good
        self.separation: float | None = None
        self.pending: Select | None = None
        self.episode = 0
        self.counts = {"ticks": 0, "late": 0, "missed": 0, "fallbacks": 0, "dropped_reports": 0}
        self.totals: dict[str, int | float] = {
            "placed_ok": 0,
            "misrouted": 0,
            "dropped": 0,
            "missed": 0,
            "collisions": 0,
            "energy_j": 0.0,
            "episodes": 0,
        }
        self._held_fallback: str | None = None
        # Archives load on a thread of their own: ONNX sessions take a while to build, and the
        # loop goes on meanwhile. The loop thread alone touches `archives`.
        self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="core-load")
        self._loading: list[tuple[str, Future[Any]]] = []
        self.stack.reset(config.seed, self.entry.weights)

    # --- commands -------------------------------------------------------------------
    def load(self, path: str) -> Any:
        """The archive at `path`, loaded once and kept for switches and rollbacks."""
        known = self.paths.get(path)
        if known is not None and known in self.archives:
            self.archives.move_to_end(known)
            return self.archives[known]
        return self._keep(path, self._load_archive(path, self.config.layouts, self.config.config_hash))

    def _keep(self, path: str, archive: Any) -> Any:
        self.archives[archive.archive_id] = archive
        self.paths[path] = archive.archive_id
        while len(self.archives) > ARCHIVES_KEPT:
            old, _ = self.archives.popitem(last=False)
            self.paths = {p: a for p, a in self.paths.items() if a != old}
        return archive

    def apply(self, command: Any, out: Writer | None = None) -> None:
        if isinstance(command, Select):
            self.pending = command  # the last one before a tick wins
        elif isinstance(command, Run):
            self.run = command.state
        elif isinstance(command, Brake):
            self.braking = self.braking or command.reason
        elif isinstance(command, Separation):
            self.separation = command.radius
        elif isinstance(command, Load):
            known = self.paths.get(command.path)
            if known is not None and known in self.archives:
                self.archives.move_to_end(known)
                if out is not None:
                    out.send(Loaded(command.path, known))
            else:
                fut = self._loader.submit(
                    self._load_archive, command.path, self.config.layouts, self.config.config_hash
                )
                self._loading.append((command.path, fut))

    def poll_loads(self, out: Writer | None = None) -> None:
        """Keep the archives whose loading finished, and say so."""
        if not self._loading:
            return
        still = []
        for path, fut in self._loading:
            if not fut.done():
                still.append((path, fut))
                continue
            try:
                reply = Loaded(path, self._keep(path, fut.result()).archive_id)
            except Exception as exc:  # the ONNX checks the interface leaves to the core: say why not
                reply = Loaded.failed(path, exc)
            if out is not None:
                out.send(reply)
        self._loading = still

    def render_state(self) -> tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        d = self.cell.data
        return (self.cell.time, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())

    # --- one tick -----------------------------------------------------------------------
    def warm(self, until: int | None = None) -> float:
        """Run the next decision's path (observation, inference, the guard's check) and discard it.

        On the entry the next tick will run (a pending Select's, once its archive is loaded).
        Twice: after the sleep, one pass leaves the decision at p50 0.15 ms, two at 0.09
        (measured in the core on this VM). Pure: the observation reads the cell and `act`
        has no state, so the tick that follows decides exactly as it would have. Returns
        the seconds it took. `until`: the deadline (monotonic ns); the second pass runs only
        if it fits before it.
        """
        t0 = time.perf_counter()
        entry = (self._selected(self.pending) if self.pending is not None else None) or self.entry
        # An error here is the decision's own: the tick meets it again, falls back and logs it.
        with contextlib.suppress(Exception):
            for _ in range(2):
                np.all(np.isfinite(entry.act(self.cell.observation())))
                if until is not None and time.monotonic_ns() > until - WARM_PASS_NS:
                    break  # a slow first pass: no time for the second without starting late
        return time.perf_counter() - t0

    def _selected(self, p: Select) -> Any:
        """The entry a Select names, or None while its archive is not loaded here."""
        archive = self.archives.get(p.archive)
        return archive.by_id.get(p.entry) if archive is not None else None

    def tick(self, lateness: float = 0.0, started: float | None = None, warm_s: float = 0.0) -> Report:
        t0 = time.perf_counter()
        started = time.monotonic() if started is None else started
        cell = self.cell
        switch = None
        p, self.pending = self.pending, None
        if p is not None:
            entry = self._selected(p)
            if entry is None:
                log.error("select %s/%s: not loaded in the core; keeping %s", p.archive, p.entry, self.entry.id)
            else:
                self.entry = entry
                switch = p.token
                # A new entry (or new weights) decides at once instead of waiting out the hold.
                cell.set_weights(entry.weights)
                self.stack.decide_next()
        guard = self.guard
        guard.entry, guard.reason = self.entry, None
        stop = self.run != "running" or self.braking is not None
        out = self.stack.tick(guard, protective_stop=stop, external_radius=self.separation)
        fallback = guard.reason if out.decided else self._held_fallback
        self._held_fallback = fallback
        if fallback is not None:  # every tick that runs the fallback's action, held or new
            self.counts["fallbacks"] += 1
        if out.result.terminated or out.result.truncated:
            self._close_episode()
        self.counts["ticks"] += 1
        if lateness > LATE_THRESHOLD:
            self.counts["late"] += 1
        snap = self._snapshot(fallback is not None)
        d = cell.data
        render = self.render_state()
        at_rest = max(abs(float(v)) for v in d.qvel[:6]) < REST_SPEED
        return Report(
            snap,
            started,
            lateness,
            time.perf_counter() - t0,
            out.inference_s,
            out.decided,
            fallback,
            dict(self.counts),
            switch,
            warm_s,
            render,
            at_rest,
        )

    def _close_episode(self) -> None:
        k = self.cell.kpi
        for key in ("placed_ok", "misrouted", "dropped", "missed", "collisions"):
            self.totals[key] += getattr(k, key)
        self.totals["energy_j"] += k.energy
        self.totals["episodes"] += 1
        self.episode += 1
        self.stack.reset(self.config.seed + self.episode, self.entry.weights)

    def _snapshot(self, fallback: bool) -> TickSnapshot:
        cell, k = self.cell, self.cell.kpi
        n = k.placed_ok
        minutes = max(k.t, 1e-9) / 60.0
        cycles = k.cycles
        kpis: dict[str, int | float | None] = {
            "throughput_ppm": n / minutes if k.t > 0 else 0.0,
            "cycle_time_s": float(np.mean(cycles)) if cycles else None,
            "energy_per_placement_j": k.energy / n if n else None,
            "placement_error_mm": float(np.mean(k.pos_errors_mm)) if k.pos_errors_mm else None,
            "wear_per_placement": k.wear_index / n if n else None,
            "min_separation_m": None if math.isinf(k.min_separation) else k.min_separation,
            "placed_ok": int(n),
            "collisions": int(k.collisions),
            "success_rate": n / max(1, k.resolved),
        }
        entry = self.entry
        state: RunState = "stopped" if self.braking is not None and self.run == "running" else self.run
        return TickSnapshot(
            tick=self.counts["ticks"],
            time=cell.time,
            wall=time.time(),
            state=state,
            phase=cell.controller.phase,
            episode=self.episode,
            joint_pos=[float(x) for x in cell.data.qpos[:6]],
            joint_vel=[float(x) for x in cell.data.qvel[:6]],
            tcp_speed=cell.tcp_speed,
            belt_speed=cell.belt_speed,
            person_radius=cell.person_radius,
            person_separation=cell.person_separation,
            separation_input=self.separation,
            protective_stop=cell.protective_stop,
            reduced_speed=cell.reduced_speed,
            fallback_active=fallback,
            entry=entry.id,
            entry_weights=entry.weights.tolist(),
            predicted=list(entry.entry.objectives.mean),
            kpis=kpis,
            totals={
                **self.totals,
                "energy_j": self.totals["energy_j"] + k.energy,
                "placed_ok": self.totals["placed_ok"] + n,
            },
        )

    # --- the loop -------------------------------------------------------------------------
    def _drain(self, commands: Reader, out: Writer) -> bool:
        """Apply every command that has arrived; True on Quit (the rest still applied)."""
        quit_ = False
        for command in commands.read():
            if isinstance(command, Quit):
                quit_ = True
            else:
                self.apply(command, out)
        return quit_

    def serve(self, commands: Reader, out: Writer) -> None:
        """Tick on the absolute 20 Hz grid until Quit, or until the interface process is gone."""
        period = round(self.config.period * 1e9)
        lead = round(self.config.warm_lead * 1e9)
        deadline = time.monotonic_ns()
        orphaned = 0
        while True:
            warm_s = 0.0
            if lead:
                # Wake early and read what came meanwhile: a Select makes this tick decide,
                # on its new entry, and that decision is warmed too.
                sleep_until(deadline - lead)
                if self._drain(commands, out):
                    return
                if self.stack.decides_next or self.pending is not None:
                    warm_s = self.warm(deadline)
                    while time.monotonic_ns() < deadline:
                        pass  # spin: sleeping again would undo the warm-up (measured, see WARM_LEAD)
                else:
                    sleep_until(deadline)
            else:
                sleep_until(deadline)
            start = time.monotonic_ns()
            if self._drain(commands, out):
                return  # no further tick: the arm stays where the interface last saw it
            self.poll_loads(out)
            if commands.closed and not orphaned:
                log.critical("control core: the interface process is gone; braking, then exiting")
                self.braking = self.braking or "interface process gone"
                orphaned = 1
            report = self.tick((start - deadline) / 1e9, start / 1e9, warm_s)
            try:
                if not out.try_send(report):
                    self.counts["dropped_reports"] += 1
            except ChannelClosedError:
                commands.closed = True
            if orphaned:
                orphaned += 1
                if report.at_rest or orphaned > ORPHAN_BRAKE_TICKS:
                    return
            deadline += period
            now = time.monotonic_ns()
            if now > deadline:
                # Overran the next deadline: count it and skip the slots we missed, so the
                # schedule stays on the absolute grid instead of drifting.
                skipped = (now - deadline) // period + 1
                self.counts["missed"] += skipped
                deadline += skipped * period


def main(config: CoreConfig, command_fd: int, report_fd: int) -> None:
    """The core process's entry point; the two pipe ends carry raw frames."""
    logging.basicConfig(level=config.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The interface process handles SIGINT and SIGTERM and tells the core to brake; a Ctrl-C
    # reaching the whole process group must not kill the core before the arm is at rest.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    commands, out = Reader(command_fd), Writer(report_fd)
    try:
        core = ControlCore(config)
    except Exception as exc:
        with contextlib.suppress(ChannelClosedError):
            out.send(Loaded.failed(config.archive, exc))
        raise SystemExit(1) from exc
    scheduler = raise_priority(config.priority)
    # What start-up allocated stays: the collector then has far less to walk on a tick.
    gc.collect()
    gc.freeze()
    out.send(Ready(os.getpid(), scheduler, core.render_state()))
    log.info("control core: pid %d, %s, period %.0f ms", os.getpid(), scheduler, config.period * 1000)
    core.serve(commands, out)


def run(command_fd: int, report_fd: int) -> None:
    """`python -m service.core CMD_FD REPORT_FD` (service/core_client.py); the config comes pickled on stdin."""
    config = pickle.load(sys.stdin.buffer)
    if not isinstance(config, CoreConfig):
        raise SystemExit(f"control core: expected a CoreConfig on stdin, got {type(config).__name__}")
    main(config, command_fd, report_fd)


if __name__ == "__main__":
    # Run from the module imported by its own name, not from `__main__`: the messages are
    # pickled by class, and the interface process knows them as service.core.*.
    import importlib

    importlib.import_module("service.core").run(int(sys.argv[1]), int(sys.argv[2]))
