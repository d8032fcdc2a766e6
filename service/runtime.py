"""The interface side of the control runtime: commands, the state record, audit, metrics.

The 20 Hz loop itself (cell, ONNX inference, safety filter, KPIs) runs in the control
core, a process of its own (service/core.py), so no HTTP or OPC UA client can take its
time. Here every change is validated, audited and recorded on the event loop, then sent
to the core as one command; the core applies it at its next tick and reports each tick
back, and REST, OPC UA and the page show those reports.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from policy_store import ArchiveError, ContextAdapter, NothingToRollBackError, PolicyStore, ProductionContext
from policy_store.store import Selection
from service import persist
from service.audit import AuditLog, AuditUnavailableError
from service.core import Brake, CoreConfig, Report, Run, Select, Separation, TickSnapshot
from service.core_client import CoreError, CoreProcess, CoreRefusedError
from service.metrics import Metrics
from service.settings import Role, Settings
from service.state import CellState, RunState, Source
from service.validation import InputError, check_context, check_separation, check_weight_share, check_weights
from sim_client import layout
from sim_client.config import CellConfig
from sim_client.safety import zone

log = logging.getLogger(__name__)

Interface = Literal["rest", "opcua", "ui", "stop", "system"]
"""`stop`: the stop port (service/stop_port.py), a listener of its own for stops and e-stops."""
ControlCommand = Literal["start", "stop", "estop", "reset"]
WINDOW = 2400  # ticks kept for the rolling loop statistics (2 min at 20 Hz)
SAMPLES = 24_000  # raw tick samples kept for the benchmark (20 min at 20 Hz)
#: Commands that only take motion away: they act even when the audit log is down (safety first).
HALTS: frozenset[str] = frozenset({"estop", "stop"})
HALT_AUDIT_TIMEOUT = 2.0  # s a stop's response waits for its audit record before saying it is unconfirmed


@dataclass(frozen=True)
class Actor:
    """Who asks: a user name (or API key role), their role and the interface used."""

    name: str
    role: Role
    interface: Interface


SYSTEM = Actor("system", "admin", "system")


@dataclass(frozen=True)
class ControlOutcome:
    """The run state after a command; `audit_error` when a stop took effect without its audit record."""

    state: RunState
    audit_error: str | None = None
    version: int = 0
    """the state record's version after the command."""


@dataclass
class Halt:
    """A stop or e-stop sent to the core, until a report shows it run (then its halt sample)."""

    halt: int  # the runtime's count of halts: the stop port answers with it
    command: str
    received: float  # time.monotonic()
    target: RunState
    interface: Interface
    version: int | None = None  # the record's version after it; set on the event loop
    sample: dict[str, Any] | None = None


class ShuttingDownError(Exception):
    """The service is shutting down: the arm is already braking, the core is about to quit."""


@dataclass
class PendingSwitch:
    selection: Selection
    requested_at: float  # time.monotonic() (= the event loop clock)
    actor: Actor
    token: int = 0  # echoed by the core's report of the tick that applied it
    previous: str | None = None  # the entry it replaced, set when the loop applies it

    @property
    def interface(self) -> Interface:
        return self.actor.interface


@dataclass(frozen=True)
class RenderState:
    """What a renderer needs to draw the cell: copied on the control thread after each tick."""

    time: float
    qpos: NDArray[np.float64]
    mocap_pos: NDArray[np.float64]
    mocap_quat: NDArray[np.float64]


def _source(actor: Actor) -> Source:
    """The source of explicit weights: the interface they came in on."""
    return actor.interface if actor.interface in ("rest", "opcua", "ui") else "rest"


def rebalance(w: NDArray[np.float64], index: int) -> NDArray[np.float64]:
    """`w` with share `index` kept and the others rescaled to sum to 1 - w[index] (equal if all 0).

    What a single OPC UA per-objective write does (and the page's sliders): the share written is
    exactly the share in force afterwards. `w[index]` must lie in [0, 1].
    """
    out = np.array(w, dtype=np.float64)
    v = float(out[index])
    mask = np.arange(out.size) != index
    rest = float(out[mask].sum())
    out[mask] = out[mask] * ((1.0 - v) / rest) if rest > 1e-12 else (1.0 - v) / (out.size - 1)
    return out


class _Smoother(ContextAdapter):
    """The context adapter, able to start its smoothing from weights set explicitly."""

    def start_from(self, weights: NDArray[np.float64]) -> None:
        # ContextAdapter keeps the last weights it returned in `_weights` and smooths the next
        # context from them; explicit weights take their place.
        self._weights = np.array(weights, dtype=np.float64)


class Runtime:
    """Owns the policy store, the context adapter and the state record; commands the control core."""

    def __init__(
        self,
        settings: Settings,
        store: PolicyStore,
        audit: AuditLog,
        metrics: Metrics,
        cell: CellConfig | None = None,
        embedded: Path | None = None,
    ) -> None:
        self.settings = settings
        self.store = store
        self.audit = audit
        self.metrics = metrics
        # No cell here (nor MuJoCo): the core builds and runs it from this config, and so does
        # the page's renderer its model.
        self.cell_config = cell or CellConfig()
        self.adapter = _Smoother()
        #: the embedded default archive (named so in the state file, since its path moves with an upgrade).
        self.embedded = embedded
        uniform = np.full(layout.N_OBJECTIVES, 1.0 / layout.N_OBJECTIVES)
        self.selection: Selection = store.select(uniform)
        # The one record of what the cell runs and why (service/state.py); replaced on every change.
        self.record = CellState(
            version=1,
            weights=tuple(uniform.tolist()),
            source="default",
            context=ProductionContext(),
            entry=self.selection.id,
            pinned=store.pinned,
            run="stopped",
            archive=store.active.archive_id,
        )
        self.restored = False  # set by restore(): a restart stays stopped until an operator starts it
        self.pending: PendingSwitch | None = None
        self._changes = asyncio.Lock()  # validate, audit, apply: one change at a time
        self._halts = 0  # stops and e-stops so far: a start or reset recorded meanwhile is not applied
        # Run-state commands come from the event loop and from the stop port's threads. Under this
        # lock: a Run command's send, `_halts`, `_run_sent` and `_run_seq`, so a start that checked
        # for stops can never be sent after a stop it did not see. Held for a pipe write, no more.
        self._run_lock = threading.RLock()
        self._run_sent: RunState = self.record.run  # the run state last sent to the core
        self._run_seq = 0  # Run commands sent so far
        self.snapshot = TickSnapshot()
        self.listeners: list[Callable[[TickSnapshot], None]] = []
        self.core: CoreProcess | None = None
        #: the safety input's separation distance (m) in force, None without a reading.
        self.separation: float | None = None
        self._tokens = 0  # Select commands sent so far
        self._inflight: dict[int, PendingSwitch] = {}  # switches sent, not yet reported applied
        self._stopping = False
        #: (why, last tick before it, fastest joint then in rad/s) once a signal asked the arm
        #: to brake (brake_now).
        self.brake_requested: tuple[str, int, float] | None = None
        #: First tick at which the arm was at rest while stopping (shutdown).
        self.rest_tick: int | None = None
        self._compute: deque[float] = deque(maxlen=WINDOW)
        self._lateness: deque[float] = deque(maxlen=WINDOW)
        self._last_started: float | None = None  # the last reported tick's start (monotonic s)
        self._inference: deque[float] = deque(maxlen=WINDOW)
        self._switch_latency: deque[float] = deque(maxlen=200)
        # Raw samples for the latency benchmark: 20 minutes of ticks, the last 5000 switches.
        self.samples: deque[tuple[int, float, float, float, bool, float]] = deque(maxlen=SAMPLES)
        # (tick, interface, latency, the entry it switched to): the benchmark times inference per entry from these.
        self.switch_samples: deque[tuple[int, str, float, str]] = deque(maxlen=5000)
        # Stops and e-stops until a report shows them run; the stop port's threads append to
        # `_halts_sent` (a deque: thread-safe), the event loop moves them to `_halts_waiting`.
        self._halts_waiting: list[Halt] = []
        self._halts_sent: deque[Halt] = deque()
        self.halt_samples: deque[dict[str, Any]] = deque(maxlen=1000)
        # ticks, late, missed and fallbacks are the core's own counts, as of its last report.
        self.counts = {
            "ticks": 0,
            "late": 0,
            "missed": 0,
            "fallbacks": 0,
            "switches": 0,
            "rejected": 0,
            "dropped_reports": 0,
        }
        #: what the core's scheduler is ("SCHED_FIFO 10", or SCHED_OTHER where refused), and its pid.
        self.core_info: dict[str, Any] = {}
        self.last_switch: dict[str, Any] | None = None
        self._tasks: set[asyncio.Future[Any]] = set()
        #: the cell as the core last reported it (None until the core is ready).
        self.render_state: RenderState | None = None
        self.metrics.set_active_entry(self.selection.id, store.active.archive_id)
        self.metrics.archive_version.set(store.version)

    # --- lifecycle -----------------------------------------------------------------
    async def start(self) -> None:
        """Spawn the control core on the current record and selection; CoreError if it fails."""
        if self.settings.autostart and not self.restored:
            self._set_run("running")
        elif self.settings.autostart:
            log.info(
                "restarted: the cell stays stopped until an operator starts it (autostart applies to a first start)"
            )
        store = self.store
        config = CoreConfig(
            period=self.settings.control_period,
            seed=self.settings.seed,
            cell=self.cell_config,
            layouts=store.expected_layouts,
            config_hash=store.expected_config_hash,
            archive=str(self.selection.archive.path),
            entry=self.selection.id,
            run=self.record.run,
            priority=self.settings.core_priority,
            log_level=logging.getLogger().getEffectiveLevel(),
        )
        self.core = CoreProcess(config, self._on_report, self._on_core_lost)
        ready = await self.core.start()
        if ready.render is not None:
            self.render_state = RenderState(*ready.render)
        self.core_info = {"pid": ready.pid, "scheduler": ready.scheduler}
        log.info("control core: pid %d, %s", ready.pid, ready.scheduler)
        self.metrics.loop_running.set(1)

    @property
    def running(self) -> bool:
        return self.core is not None and self.core.alive

    def _send(self, command: Any) -> None:
        """One command to the core (nothing before it started: its start config carries the state)."""
        if self.core is None:
            return
        try:
            self.core.send(command)
        except CoreError:
            log.critical("command %r not delivered: the control core has gone", command)

    def _on_core_lost(self) -> None:
        """The core process exited without being told to: nothing drives the cell. Say so loudly."""
        self.metrics.loop_running.set(0)
        self._background(self._record_core_lost())

    async def _record_core_lost(self) -> None:
        core = self.core
        # Its pipe closed first: reap it for the exit code.
        code = await asyncio.to_thread(core.wait, 2.0) if core is not None else None
        detail = "the control core exited; readyz fails until the service is restarted"
        await self._audit(SYSTEM, "core_lost", None, code, detail=detail)

    def brake_now(self, reason: str) -> None:
        """Stop the arm from the next tick, from a signal handler: no await, no lock, no audit first.

        One atomic write to the core's command pipe. A stop acts even when nothing else can (the
        fail-closed audit's one exception); the tick it took effect at is kept for the shutdown record.
        """
        if self._stopping:
            return
        self._stopping = True
        self._send(Brake(reason))
        with contextlib.suppress(RuntimeError):  # the record follows on the loop, between commands
            asyncio.get_running_loop().call_soon_threadsafe(self._set_run, "stopped")
        self.brake_requested = (reason, self.counts["ticks"], max(map(abs, self.snapshot.joint_vel)))
        log.warning("%s: braking from tick %d", reason, self.counts["ticks"] + 1)

    async def shutdown(self, brake_ticks: int = 20) -> None:
        """Protective stop: brake the arm over a few ticks, then end the core."""
        if self.core is None:
            return
        with self._run_lock:  # no stop-port thread writes to the core's pipe after this
            self._stopping = True
        self._send(Brake("shutdown"))
        self._set_run("stopped")
        at_rest = False
        for _ in range(brake_ticks):
            at_rest = max(abs(v) for v in self.snapshot.joint_vel) < 1e-3
            if not self.core.alive or at_rest:
                break
            await asyncio.sleep(self.settings.control_period)
        # Quit: the core runs no tick after it, so the arm stays as last reported (a tick or two
        # still in flight may show the braked arm's last micro-motion; "at rest" is judged here).
        await self.core.stop()
        self.metrics.loop_running.set(0)
        if self._tasks:  # audit records of the last switches
            await asyncio.gather(*self._tasks, return_exceptions=True)
        log.info(
            "control loop stopped after %d ticks; arm at rest: %s",
            self.counts["ticks"],
            at_rest or max(abs(v) for v in self.snapshot.joint_vel) < 1e-3,
        )

    # --- the state record -------------------------------------------------------------
    @property
    def requested(self) -> NDArray[np.float64]:
        """The requested weights of the current record (a copy: the record never changes)."""
        return np.array(self.record.weights, dtype=np.float64)

    @property
    def context(self) -> ProductionContext:
        return self.record.context

    @property
    def state(self) -> RunState:
        return self.record.run

    def _set_run(self, run: RunState) -> None:
        """A run-state change: no await, so it lands between any two other commands."""
        with self._run_lock:
            if run != self.record.run:
                self.record = self.record.next(run=run)
            self._run_sent = run
            self._run_seq += 1
            self._send(Run(run))
        self.metrics.estop.set(1 if run == "estop" else 0)

    # --- requests ------------------------------------------------------------------
    def reject(self, interface: Interface) -> None:
        self.counts["rejected"] += 1
        self.metrics.rejected.labels(interface=interface).inc()

    # Every change is one command: validate, audit, apply, save the state file, answer, under
    # `_changes`, so two commands never interleave between their record and their effect.
    # The answer is built from the record applied (with its version), never read back after
    # an await. A change whose audit row does not reach the disk raises AuditUnavailableError
    # before anything changed; one whose state file does not is answered with `state_error`.
    async def set_priorities(
        self, weights: Sequence[float], actor: Actor, received: float | None = None
    ) -> dict[str, Any]:
        """Explicit weights (REST, the page, OPC UA SetPriorities or the Weights variable)."""
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                w = check_weights(weights)
            except InputError:
                self.reject(actor.interface)
                raise
            return await self._set_weights(w, actor, t)

    async def set_share(self, index: int, value: Any, actor: Actor, received: float | None = None) -> dict[str, Any]:
        """One objective's share (an OPC UA per-objective node): that share becomes `value`, the
        others keep their ratios and are rescaled to fill the rest (equal shares if they were all 0).

        Read, modify and write happen under the lock, so two concurrent single writes both count.
        """
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                # The value by the rule for one weight (against ones, so the others cannot make it
                # "all zero": rebalance gives them equal shares then), the result by the vector's rule.
                check_weight_share(np.ones(layout.N_OBJECTIVES), index, value)
                w = self.requested
                w[index] = float(value)
                w = check_weights(rebalance(w, index))
            except InputError:
                self.reject(actor.interface)
                raise
            return await self._set_weights(w, actor, t)

    async def _set_weights(self, w: NDArray[np.float64], actor: Actor, t: float) -> dict[str, Any]:
        selection = self._select(w)
        new = self.record.next(weights=tuple(w.tolist()), source=_source(actor), entry=selection.id)
        await self._record(actor, "priorities", self.requested.tolist(), w.tolist(), new)
        # Explicit weights are now in force: the next context change smooths from them, not from
        # whatever the context rules produced last.
        self.adapter.start_from(w)
        return await self._saved(self._commit(new, selection, actor, t), actor)

    async def set_context(
        self, context: ProductionContext, actor: Actor, received: float | None = None
    ) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            return await self._set_context(context, actor, t)

    async def update_context(
        self, fields: Mapping[str, Any], actor: Actor, received: float | None = None
    ) -> dict[str, Any]:
        """Some fields of the current context (an OPC UA Context node write), merged under the lock."""
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                context = check_context({**self.context.model_dump(), **fields})
            except InputError:
                self.reject(actor.interface)
                raise
            return await self._set_context(context, actor, t)

    async def _set_context(self, context: ProductionContext, actor: Actor, t: float) -> dict[str, Any]:
        """The context command's body; the caller holds `_changes`."""
        # The adapter smooths successive contexts: update a copy, keep it only once audited.
        # (update() assigns a new array, so a shallow copy shares nothing it mutates.)
        adapter = copy.copy(self.adapter)
        w = np.asarray(adapter.update(context), dtype=np.float64)
        selection = self._select(w)
        new = self.record.next(weights=tuple(w.tolist()), source="context", context=context, entry=selection.id)
        await self._record(
            actor,
            "context",
            self.context.model_dump(),
            context.model_dump(),
            new,
            detail=f"weights {self.requested.tolist()} -> {w.tolist()}",
        )
        self.adapter = adapter
        return await self._saved(self._commit(new, selection, actor, t), actor)

    async def pin(self, entry_id: str, actor: Actor, received: float | None = None) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                entry = self.store.active.entry(entry_id)  # UnknownEntryError, before anything changes
            except ArchiveError:
                self.reject(actor.interface)
                raise
            new = self.record.next(pinned=entry.id, entry=entry.id)
            await self._record(actor, "pin", self.store.pinned, entry_id, new)
            self.store.pin(entry_id)
            return await self._saved(self._commit(new, self._select(self.requested), actor, t), actor)

    async def unpin(self, actor: Actor, received: float | None = None) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            new = self.record.next(pinned=None)
            await self._record(actor, "unpin", self.store.pinned, None, new)
            self.store.unpin()
            selection = self._select(self.requested)
            return await self._saved(self._commit(replace(new, entry=selection.id), selection, actor, t), actor)

    async def load_archive(self, path: Path, actor: Actor) -> dict[str, Any]:
        """Validate an archive, audit, then hot-swap it.

        Here the checks that need no ONNX Runtime (manifest, layouts, checksums, in a thread);
        then the core loads it beside the running one, without switching, building its sessions
        and warming every entry up: its refusal is this upload's. Only once it has loaded is the
        change audited and selected.
        """
        loop = asyncio.get_running_loop()
        try:
            prepared = await loop.run_in_executor(None, self.store.prepare, path)
            await self._core_load(prepared.archive.path)
        except ArchiveError as exc:
            self.reject(actor.interface)
            # Nothing changes either way, so a refusal's record is best effort (a failure is logged and counted).
            with contextlib.suppress(AuditUnavailableError):
                await self._audit(actor, "archive_refused", self.store.active.archive_id, str(path), detail=str(exc))
            raise
        archive = prepared.archive
        async with self._changes:
            pinned = self.store.pinned if self.store.pinned in archive.by_id else None  # as activate() keeps it
            new = self.record.next(archive=archive.archive_id, pinned=pinned)
            await self._record(
                actor,
                "archive",
                self.store.active.archive_id,
                archive.archive_id,
                new,
                detail=f"{len(archive.entries)} entries from {path}",
            )
            self.store.activate(prepared)
            self.metrics.archive_version.set(self.store.version)
            selection = self._select(self.requested)
            result = self._commit(replace(new, entry=selection.id), selection, actor, time.monotonic())
            return await self._saved({"archive": archive.archive_id, "entries": len(archive.entries), **result}, actor)

    async def rollback(self, actor: Actor) -> dict[str, Any]:
        async with self._changes:
            history = self.store.history()
            if len(history) < 2:
                self.reject(actor.interface)
                raise NothingToRollBackError("no previous archive to roll back to")
            try:
                await self._core_load(history[1].path)
            except ArchiveError:
                self.reject(actor.interface)
                raise
            new = self.record.next(archive=history[1].archive_id, pinned=None)  # rollback() clears the pin
            await self._record(actor, "rollback", history[0].archive_id, history[1].archive_id, new)
            archive = self.store.rollback()
            self.metrics.archive_version.set(self.store.version)
            selection = self._select(self.requested)
            result = self._commit(replace(new, entry=selection.id), selection, actor, time.monotonic())
            return await self._saved({"archive": archive.archive_id, "entries": len(archive.entries), **result}, actor)

    async def set_separation(self, value: Any, actor: Actor) -> dict[str, Any]:
        """The safety scanner's separation distance (m; None or negative: no reading).

        Validated, then in force from the next tick, like a stop: a safety input never waits on
        the audit log. The filter uses the nearer of it and the simulated person. A change of
        zone is recorded after (each reading is not: a scanner sends many a second).
        """
        try:
            radius = check_separation(value)
        except InputError:
            self.reject(actor.interface)
            raise
        old, self.separation = self.separation, radius
        self._send(Separation(radius))
        before, after = zone(old), zone(radius)
        if before != after:
            self._background(self._audit(actor, "safety_input", before, after, detail=f"separation {radius} m"))
        return {"separation_m": radius, "zone": after}

    async def control(self, command: ControlCommand, actor: Actor) -> RunState:
        """`run_command`, for callers that need only the resulting state (OPC UA)."""
        return (await self.run_command(command, actor)).state

    async def run_command(self, command: ControlCommand, actor: Actor) -> ControlOutcome:
        """A run-state command. `estop` and `stop` act at once, audited or not; the others fail closed."""
        if command in HALTS:
            return await self._halt(command, actor)
        if command not in ("start", "reset"):
            self.reject(actor.interface)
            raise InputError(f"unknown command {command!r}")
        async with self._changes:
            old = self._run_sent  # a stop-port e-stop counts before the loop has recorded it
            if command == "start":
                if old == "estop":
                    self.reject(actor.interface)
                    raise InputError("the emergency stop is latched: reset it before starting")
                new: RunState = "running"
            else:
                new = "stopped" if old == "estop" else old
            halts = self._halts
            await self._audit(actor, command, old, new)
            with self._run_lock:  # check and send at once: a stop port thread cannot slip between
                overtaken = self._halts != halts
                if not overtaken:
                    self._set_run(new)
            if overtaken:
                # A stop or e-stop came in while this was being recorded: it wins.
                with contextlib.suppress(AuditUnavailableError):
                    await self._audit(actor, "aborted", command, self.state, detail="a stop arrived first")
                self.reject(actor.interface)
                raise InputError(
                    f"a stop arrived while the {command} was being recorded; the {command} was not applied"
                )
            return ControlOutcome(new, version=self.record.version)

    async def _halt(self, command: ControlCommand, actor: Actor) -> ControlOutcome:
        """Stop first, then record: a stop never waits on, or fails with, the audit log."""
        received = time.monotonic()
        with self._run_lock:
            old = self._run_sent
            new: RunState = "estop" if command == "estop" or old == "estop" else "stopped"
            self._halts += 1
            halt = Halt(self._halts, command, received, new, actor.interface)
            self._set_run(new)
        version = self.record.version
        halt.version = version
        self._halts_waiting.append(halt)
        task = asyncio.ensure_future(self._audit(actor, command, old, new))
        done, _ = await asyncio.wait({task}, timeout=HALT_AUDIT_TIMEOUT)
        what = "emergency stop" if command == "estop" else "stop"
        if not done:
            self._keep(task)
            error = f"the audit record was not confirmed within {HALT_AUDIT_TIMEOUT:g} s"
        elif isinstance(task.exception(), AuditUnavailableError):
            error = str(task.exception())
        else:
            task.result()  # anything else is a bug: raise it
            return ControlOutcome(new, version=version)
        message = f"{error}; the {what} took effect but is not in the audit log"
        log.critical("%s by %s (%s): %s", what, actor.name, actor.interface, message)
        return ControlOutcome(new, message, version)

    def halt_now(self, command: ControlCommand, actor: Actor, loop: asyncio.AbstractEventLoop) -> tuple[RunState, int]:
        """A stop or e-stop from a thread other than the event loop's (the stop port): (state, halt).

        The Run command is in the core's pipe when this returns (one atomic frame write, like
        brake_now); the loop has not been waited on. The record, the state gauge and the audit
        row follow on the loop (`_halted`): a stop never waits on, or fails with, the audit log.
        The core applies it at its next tick, and the halt sample appears under `halt`.
        ShuttingDownError during shutdown (the arm is braking anyway), CoreError if the core has gone.
        """
        if command not in HALTS:
            raise InputError(f"not a stop: {command!r}")
        received = time.monotonic()
        with self._run_lock:
            if self._stopping:
                raise ShuttingDownError("the service is shutting down: the arm is already braking")
            old = self._run_sent
            new: RunState = "estop" if command == "estop" or old == "estop" else "stopped"
            self._halts += 1
            halt = Halt(self._halts, command, received, new, actor.interface)
            self._halts_sent.append(halt)  # before the send: the report of the tick that runs it finds it
            if self.core is not None:
                self.core.send(Run(new))  # CoreError if it has gone
            self._run_sent = new
            self._run_seq += 1
            seq = self._run_seq
            with contextlib.suppress(RuntimeError):  # a closed loop: the stop took effect all the same
                loop.call_soon_threadsafe(self._halted, halt, actor, old, seq)
        return new, halt.halt

    def _halted(self, halt: Halt, actor: Actor, old: RunState, seq: int) -> None:
        """The event loop's part of a stop-port halt: the record (unless a later run command has
        already replaced the state), the gauge, then the audit row in the background."""
        new = halt.target
        if seq == self._run_seq and new != self.record.run:
            self.record = self.record.next(run=new)
            self.metrics.estop.set(1 if new == "estop" else 0)
        halt.version = self.record.version
        if halt.sample is not None:
            halt.sample["version"] = halt.version
        self._background(self._audit_halt(halt, actor, old))

    async def _audit_halt(self, halt: Halt, actor: Actor, old: RunState) -> None:
        what = "emergency stop" if halt.command == "estop" else "stop"
        try:
            await self._audit(actor, halt.command, old, halt.target, detail=f"stop port, halt {halt.halt}")
        except AuditUnavailableError as exc:
            log.critical(
                "%s by %s (%s): %s; the %s took effect but is not in the audit log",
                what,
                actor.name,
                actor.interface,
                exc,
                what,
            )

    async def _core_load(self, path: Path) -> None:
        """Have the core load an archive before anything refers to it (ArchiveError if it cannot)."""
        if self.core is None:
            return
        try:
            await self.core.load(str(path))
        except CoreRefusedError as exc:
            raise exc.error from exc  # the loader's own error: which file, and why
        except CoreError as exc:
            raise ArchiveError(str(exc), path) from exc

    @property
    def totals(self) -> dict[str, int | float]:
        """Parts, episodes and energy since start-up, as of the core's last report."""
        return self.snapshot.totals

    def _select(self, requested: NDArray[np.float64]) -> Selection:
        return self.store.select(requested, self.settings.selection_mode)

    async def _audit(self, actor: Actor, action: str, old: Any, new: Any, detail: str | None = None) -> None:
        await self.audit.record(actor.name, actor.role, actor.interface, action, old, new, detail)

    async def _record(
        self, actor: Actor, action: str, old: Any, new: Any, state: CellState, detail: str | None = None
    ) -> None:
        """Audit a change to `state` (with both versions), before anything changes."""
        note = f"version {self.record.version} -> {state.version}, source {state.in_force}"
        await self._audit(actor, action, old, new, f"{detail}; {note}" if detail else note)

    async def _saved(self, result: dict[str, Any], actor: Actor) -> dict[str, Any]:
        """Write the record just applied to the state file, before the answer goes out.

        After the apply, not before it: the entry swap at the next tick does not wait for the
        two fsyncs (~10 ms here), so switch latency is what it was. The caller still holds the
        lock, so the file follows the versions in order. A failed write leaves the change in
        force (it is audited) and says so: `state_error` in the answer, a CRITICAL line, an audit
        row and apo_state_save_failures_total; the next change that saves writes the whole record.
        """
        error = await self._save()
        if error is None:
            return result
        message = f"{error}; the change is in force but a restart would not restore it"
        log.critical("%s (version %d, by %s)", message, self.record.version, actor.name)
        with contextlib.suppress(AuditUnavailableError):
            await self._audit(actor, "state_unsaved", None, self.record.version, detail=message)
        return {**result, "state_error": message}

    async def _save(self) -> str | None:
        """The current record to DATA_DIR/state.json; the error when it could not be written."""
        if not self.settings.persist_state:
            return None
        ref = persist.archive_ref(self.store.active.path, self.embedded)
        try:
            await asyncio.to_thread(persist.save, self.settings.data_dir, self.record, ref)
        except persist.PersistError as exc:
            self.metrics.state_save_failures.inc()
            return str(exc)
        return None

    def _commit(self, state: CellState, selection: Selection, actor: Actor, received: float) -> dict[str, Any]:
        """Apply an audited record and its selection; no await, so nothing interleaves."""
        current = self.pending.selection if self.pending is not None else self.selection
        changed = selection.entry is not current.entry or selection.archive is not current.archive
        if self.record.version >= state.version:
            # A stop or e-stop (which takes no lock) landed while this change was audited: the
            # record was built before it, so keep the run state it set and come after its version.
            state = replace(state, run=self.record.run, version=self.record.version + 1)
        self.record = state
        if changed:
            self._tokens += 1
            self.pending = PendingSwitch(selection, received, actor, self._tokens)
            self._inflight[self._tokens] = self.pending
            self._send(Select(selection.archive.archive_id, selection.id, self._tokens))
        return {
            "requested": list(state.weights),
            "entry": selection.id,
            "mode": selection.mode,
            "switch_pending": changed,
            "version": state.version,
            "source": state.in_force,
        }

    # --- restore ---------------------------------------------------------------------
    async def restore(self, plan: persist.Restore) -> None:
        """Apply what start-up restored (before the loop starts) and say so in the audit log.

        The cell stays stopped until an operator starts it. Whatever could not be restored is
        an alarm: an audit row, a log line and apo_state_restore_lost_total.
        """
        lost = list(plan.lost)
        saved = plan.saved
        active = self.store.active
        restored: dict[str, Any] = {"archive": active.archive_id, "path": str(active.path), "run": "stopped"}
        if saved is not None:
            if saved.archive_id != active.archive_id and not any(what == "archive" for what, _ in lost):
                lost.append(("archive", f"archive {saved.archive_id}: {plan.archive} now holds {active.archive_id}"))
            try:
                w = check_weights(saved.weights)
                source = cast(Source, saved.source)
            except InputError as exc:
                lost.append(("priorities", f"priorities {list(saved.weights)}: {exc}"))
                w, source = self.requested, self.record.source
            self.adapter.start_from(w)
            pinned = None
            if saved.pinned is not None:
                if saved.pinned in active.by_id:
                    self.store.pin(saved.pinned)
                    pinned = saved.pinned
                else:
                    lost.append(("pin", f"pin {saved.pinned}: not in archive {active.archive_id}"))
            self.selection = self._select(w)
            self.metrics.set_active_entry(self.selection.id, self.store.active.archive_id)
            self.record = replace(
                self.record,
                version=saved.version + 1,
                weights=tuple(w.tolist()),
                source=source,
                context=saved.context,
                pinned=pinned,
                entry=self.selection.id,
                archive=self.store.active.archive_id,
                run="stopped",
            )
            restored.update(weights=list(self.record.weights), source=source, context=saved.context.model_dump())
            restored.update(pinned=pinned)
        restored["version"] = self.record.version
        self._set_run("stopped")
        if saved is not None and not lost:
            detail = "run state stopped until an operator starts it"
            await self._audit(SYSTEM, "restored", None, restored, detail)
            log.info(
                "restored archive %s, priorities (%s), context and pin %s; stopped until started",
                self.store.active.archive_id,
                self.record.source,
                self.record.pinned,
            )
        elif lost:
            for what, _ in lost:
                self.metrics.state_restore_lost.labels(what=what).inc()
            detail = "lost: " + "; ".join(why for _, why in lost) + f"; running archive {self.store.active.archive_id}"
            detail += ", stopped until an operator starts it"
            log.error("state not fully restored: %s", detail)
            await self._audit(SYSTEM, "restore_lost", None, restored, detail)
        elif plan.discarded:
            await self._audit(SYSTEM, "restore_discarded", None, restored, "saved state discarded on request")
        if saved is not None or plan.discarded or lost:
            error = await self._save()
            if error is not None:
                log.critical("%s; a restart would come back on the state before this one", error)
        self.restored = saved is not None or bool(lost) or plan.discarded

    # --- the core's reports ------------------------------------------------------------
    def _on_report(self, report: Report) -> None:
        """One tick as the core ran it: counts, metrics, the switch it applied, the snapshot."""
        switch = self._applied(report.switch)
        self._account(report, switch, self.record)

    def _applied(self, token: int | None) -> PendingSwitch | None:
        """The switch the core applied at this tick (and forget the ones it superseded)."""
        if token is None:
            return None
        switch = self._inflight.pop(token, None)
        for t in [t for t in self._inflight if t < token]:
            del self._inflight[t]
        if switch is None:
            return None
        if self.pending is switch:
            self.pending = None
        switch.previous = self.selection.id
        self.selection = switch.selection
        return switch

    def _account(self, report: Report, switch: PendingSwitch | None, record: CellState) -> None:
        m = self.metrics
        before, now = self.counts, report.counts
        # Wherever the core was held up (asleep, draining commands, in the tick), the next
        # tick starts that much later; across dropped reports the interval is unknown.
        if now["ticks"] - before["ticks"] == 1 and self._last_started is not None:
            m.tick_interval.observe(report.started - self._last_started)
        self._last_started = report.started
        m.ticks.inc(now["ticks"] - before["ticks"])
        m.late_ticks.inc(now["late"] - before["late"])
        if now["missed"] > before["missed"]:
            m.missed.inc(now["missed"] - before["missed"])
        for key in ("ticks", "late", "missed", "fallbacks", "dropped_reports"):
            before[key] = now[key]
        lateness = report.lateness
        self._lateness.append(lateness)
        m.tick_lateness.observe(lateness)
        self._compute.append(report.compute_s)
        # Inference runs on decision ticks only; a hold tick has none to report.
        if report.decided:
            self._inference.append(report.inference_s)
            m.inference.observe(report.inference_s)
        if report.warm_s:
            m.inference_warm.observe(report.warm_s)
        self.samples.append(
            (now["ticks"], report.compute_s, lateness, report.inference_s, report.decided, report.warm_s)
        )
        m.tick_compute.observe(report.compute_s)
        m.fallback_active.set(1 if report.fallback else 0)
        if report.fallback:
            m.fallbacks.labels(reason=report.fallback).inc()
        self.render_state = RenderState(*report.render)
        if switch is not None:
            # From the request to the start of the first tick that runs the new entry.
            latency = max(0.0, report.started - switch.requested_at)
            self._switch_latency.append(latency)
            self.switch_samples.append((now["ticks"], switch.interface, latency, switch.selection.id))
            m.switch_latency.labels(interface=switch.interface).observe(latency)
            self.counts["switches"] += 1
            m.switches.labels(interface=switch.interface).inc()
            m.set_active_entry(switch.selection.id, switch.selection.archive.archive_id)
            previous = switch.previous
            self.last_switch = {
                "entry": switch.selection.id,
                "interface": switch.interface,
                "latency_s": latency,
                "tick": now["ticks"],
            }
            self._background(
                self.audit.record(
                    switch.actor.name,
                    switch.actor.role,
                    switch.interface,
                    "switch",
                    previous,
                    switch.selection.id,
                    detail=f"archive {switch.selection.archive.archive_id}, latency {latency * 1000:.1f} ms",
                )
            )
        snap = report.snapshot
        while self._halts_sent:
            self._halts_waiting.append(self._halts_sent.popleft())
        if self._halts_waiting:
            self._halts_run(report)
        snap.loop = self.loop_stats()
        snap.record = record
        m.state_version.set(record.version)
        m.protective_stop.set(1 if snap.protective_stop else 0)
        for key, gauge in m.kpi.items():
            v = snap.kpis.get(key)
            if v is not None:
                gauge.set(v)
        self.snapshot = snap
        if self.brake_requested is not None and self.rest_tick is None and report.at_rest:
            self.rest_tick = snap.tick  # the first tick at rest after a stop signal
        for listener in self.listeners:
            try:
                listener(snap)
            except Exception:  # pragma: no cover - a listener must not stop the loop
                log.exception("tick listener failed")

    def _halts_run(self, report: Report) -> None:
        """Stops that this tick ran: the first tick started after the request, in the stop's state."""
        waiting = []
        for h in self._halts_waiting:
            if report.started >= h.received and report.snapshot.state == h.target:
                latency = report.started - h.received
                self.metrics.halt_latency.labels(command=h.command).observe(latency)
                h.sample = {
                    "version": h.version,  # None until the loop recorded a stop-port halt (filled in then)
                    "command": h.command,
                    "received": h.received,
                    "applied": report.started,
                    "latency_s": latency,
                    "halt": h.halt,
                    "interface": h.interface,
                }
                self.halt_samples.append(h.sample)
            elif time.monotonic() - h.received < 10.0:  # a stop overtaken by a start never shows: forget it
                waiting.append(h)
        self._halts_waiting = waiting

    def _background(self, coro: Any) -> None:
        """Run a coroutine off the tick path, keeping a reference until it finishes."""
        self._keep(asyncio.get_running_loop().create_task(coro))

    def _keep(self, task: asyncio.Future[Any]) -> None:
        # A switch record that fails is already logged and counted by the audit log;
        # retrieve its exception so asyncio does not report it again.
        self._tasks.add(task)
        task.add_done_callback(self._forget)

    def _forget(self, task: asyncio.Future[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled():
            task.exception()

    def loop_stats(self) -> dict[str, int | float]:
        def pct(values: deque[float], q: float) -> float:
            return float(np.percentile(values, q)) * 1000.0 if values else 0.0

        return {
            **self.counts,
            "compute_p50_ms": pct(self._compute, 50),
            "compute_p99_ms": pct(self._compute, 99),
            "lateness_p50_ms": pct(self._lateness, 50),
            "lateness_p99_ms": pct(self._lateness, 99),
            "inference_p99_ms": pct(self._inference, 99),
            "switch_p99_ms": pct(self._switch_latency, 99),
            "period_ms": self.settings.control_period * 1000.0,
        }
