"""The control runtime: the 20 Hz loop, policy switching, safety filter, KPIs and the audit trail.

Threading: REST and OPC UA handlers run on the event loop; each tick's compute
(observation, ONNX inference, safety filter, 25 physics steps) runs on one
dedicated worker thread, so the loop stays responsive while MuJoCo works.
Switch requests are recorded on the event loop and applied by the loop at the
next tick boundary, so a tick always runs one entry from start to end.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from policy_store import ArchiveError, ContextAdapter, NothingToRollBackError, PolicyStore, ProductionContext
from policy_store.store import Selection
from service.audit import AuditLog, AuditUnavailableError
from service.metrics import Metrics
from service.settings import Role, Settings
from service.validation import InputError, check_weights
from sim_client import layout
from sim_client.cell import Cell
from sim_client.control import DeployedPolicy
from sim_client.scripted import scripted_action

log = logging.getLogger(__name__)

Interface = Literal["rest", "opcua", "ui", "system"]
ControlCommand = Literal["start", "stop", "estop", "reset"]
RunState = Literal["running", "stopped", "estop"]
LATE_THRESHOLD = 0.001  # s: a tick starting later than this after its deadline is "late"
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


@dataclass
class PendingSwitch:
    selection: Selection
    requested_at: float  # time.monotonic() (= the event loop clock)
    actor: Actor

    @property
    def interface(self) -> Interface:
        return self.actor.interface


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
    protective_stop: bool = False
    reduced_speed: bool = False
    fallback_active: bool = False
    entry: str = ""
    entry_weights: list[float] = field(default_factory=list)
    predicted: list[float] = field(default_factory=list)
    kpis: dict[str, int | float | None] = field(default_factory=dict)
    totals: dict[str, int | float] = field(default_factory=dict)
    loop: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class RenderState:
    """What a renderer needs to draw the cell: copied on the control thread after each tick."""

    time: float
    qpos: NDArray[np.float64]
    mocap_pos: NDArray[np.float64]
    mocap_quat: NDArray[np.float64]


@dataclass(frozen=True)
class TickResult:
    snapshot: TickSnapshot
    compute_s: float
    inference_s: float
    fallback: str | None
    decided: bool  # the policy ran this tick (every decision_ticks, or at once after a switch)


class _GuardedPolicy:
    """The selected entry behind the act() contract, with the scripted action as its fallback.

    An exception or a non-finite action from ONNX Runtime is replaced by the fallback
    for that decision, and `reason` says why.
    """

    def __init__(self, fallback: NDArray[np.float32]) -> None:
        self.fallback = fallback
        self.selection: Selection | None = None
        self.reason: str | None = None

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        assert self.selection is not None
        try:
            action = self.selection.act(obs)
        except Exception:
            log.exception("inference failed for %s", self.selection.id)
            self.reason = "inference_error"
            return self.fallback
        if not np.all(np.isfinite(action)):
            self.reason = "non_finite"
            return self.fallback
        return action


class Runtime:
    """Owns the cell, the policy store, the context adapter and the loop."""

    def __init__(
        self, settings: Settings, store: PolicyStore, audit: AuditLog, metrics: Metrics, cell: Cell | None = None
    ) -> None:
        self.settings = settings
        self.store = store
        self.audit = audit
        self.metrics = metrics
        self.cell = cell or Cell()
        # Decisions every decision_ticks, held in between, the safety filter in the cell:
        # the same stack the trainer evaluates with (sim_client.control).
        self.stack = DeployedPolicy(self.cell)
        self._guard = _GuardedPolicy(scripted_action())
        self.adapter = ContextAdapter()
        self.requested = np.full(layout.N_OBJECTIVES, 1.0 / layout.N_OBJECTIVES)
        self.context = ProductionContext()
        self.state: RunState = "stopped"
        self.selection: Selection = store.select(self.requested)
        self.pending: PendingSwitch | None = None
        self._changes = asyncio.Lock()  # validate, audit, apply: one change at a time
        self._halts = 0  # stops and e-stops so far: a start or reset recorded meanwhile is not applied
        self.snapshot = TickSnapshot()
        self.listeners: list[Callable[[TickSnapshot], None]] = []
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="control")
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        #: (why, last tick before it, fastest joint then in rad/s) once a signal asked the arm
        #: to brake (brake_now).
        self.brake_requested: tuple[str, int, float] | None = None
        #: First tick at which the arm was at rest while stopping (shutdown).
        self.rest_tick: int | None = None
        self._episode = 0
        self._seed = settings.seed
        self._compute: deque[float] = deque(maxlen=WINDOW)
        self._lateness: deque[float] = deque(maxlen=WINDOW)
        self._inference: deque[float] = deque(maxlen=WINDOW)
        self._switch_latency: deque[float] = deque(maxlen=200)
        # Raw samples for the latency benchmark: 20 minutes of ticks, the last 5000 switches.
        self.samples: deque[tuple[int, float, float, float, bool]] = deque(maxlen=SAMPLES)
        self.switch_samples: deque[tuple[int, str, float]] = deque(maxlen=5000)
        self.counts = {"ticks": 0, "late": 0, "missed": 0, "fallbacks": 0, "switches": 0, "rejected": 0}
        # Counts are ints (JSON 95, not 95.0); energy is the one float.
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
        self.last_switch: dict[str, Any] | None = None
        self._tasks: set[asyncio.Future[Any]] = set()
        self.stack.reset(self._seed, self.selection.entry.weights)
        d = self.cell.data
        self.render_state = RenderState(0.0, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())
        self.metrics.set_active_entry(self.selection.id, store.active.archive_id)
        self.metrics.archive_version.set(store.version)

    # --- lifecycle -----------------------------------------------------------------
    async def start(self) -> None:
        if self.settings.autostart:
            self.state = "running"
        self._task = asyncio.create_task(self._loop(), name="control-loop")
        self.metrics.loop_running.set(1)

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def brake_now(self, reason: str) -> None:
        """Stop the arm from the next tick, from a signal handler: no await, no lock, no audit first.

        A stop acts even when nothing else can (the fail-closed audit's one exception); the
        tick it took effect at is kept for the shutdown record.
        """
        if self._stopping:
            return
        self._stopping = True
        self.state = "stopped"
        self.brake_requested = (reason, self.counts["ticks"], max(map(abs, self.snapshot.joint_vel)))
        log.warning("%s: braking from tick %d", reason, self.counts["ticks"] + 1)

    async def shutdown(self, brake_ticks: int = 20) -> None:
        """Protective stop: brake the arm over a few ticks, then end the loop."""
        if self._task is None:
            return
        self._stopping = True
        self.state = "stopped"
        for _ in range(brake_ticks):
            if max(abs(v) for v in self.snapshot.joint_vel) < 1e-3:
                break
            await asyncio.sleep(self.settings.control_period)
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self.metrics.loop_running.set(0)
        self._executor.shutdown(wait=True)
        if self._tasks:  # audit records of the last switches
            await asyncio.gather(*self._tasks, return_exceptions=True)
        log.info(
            "control loop stopped after %d ticks; arm at rest: %s",
            self.counts["ticks"],
            max(abs(v) for v in self.snapshot.joint_vel) < 1e-3,
        )

    # --- requests ------------------------------------------------------------------
    def reject(self, interface: Interface) -> None:
        self.counts["rejected"] += 1
        self.metrics.rejected.labels(interface=interface).inc()

    # Every change: validate, audit, then apply, under `_changes` so that two requests
    # never interleave between their audit record and their effect. The result is built
    # from what was applied, never read back after an await. A change whose record does
    # not reach the disk raises AuditUnavailableError before anything changed.
    async def set_priorities(
        self, weights: Sequence[float], actor: Actor, received: float | None = None
    ) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                w = check_weights(weights)
            except InputError:
                self.reject(actor.interface)
                raise
            selection = self._select(w)
            await self._audit(actor, "priorities", self.requested.tolist(), w.tolist())
            return self._commit(w, selection, actor, t)

    async def set_context(
        self, context: ProductionContext, actor: Actor, received: float | None = None
    ) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            # The adapter smooths successive contexts: update a copy, keep it only once audited.
            # (update() assigns a new array, so a shallow copy shares nothing it mutates.)
            adapter = copy.copy(self.adapter)
            w = np.asarray(adapter.update(context), dtype=np.float64)
            selection = self._select(w)
            await self._audit(
                actor,
                "context",
                self.context.model_dump(),
                context.model_dump(),
                detail=f"weights {self.requested.tolist()} -> {w.tolist()}",
            )
            self.adapter = adapter
            return self._commit(w, selection, actor, t, context)

    async def pin(self, entry_id: str, actor: Actor, received: float | None = None) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            try:
                self.store.active.entry(entry_id)  # UnknownEntryError, before anything changes
            except ArchiveError:
                self.reject(actor.interface)
                raise
            await self._audit(actor, "pin", self.store.pinned, entry_id)
            self.store.pin(entry_id)
            return self._commit(self.requested, self._select(self.requested), actor, t)

    async def unpin(self, actor: Actor, received: float | None = None) -> dict[str, Any]:
        t = received if received is not None else time.monotonic()
        async with self._changes:
            await self._audit(actor, "unpin", self.store.pinned, None)
            self.store.unpin()
            return self._commit(self.requested, self._select(self.requested), actor, t)

    async def load_archive(self, path: Path, actor: Actor) -> dict[str, Any]:
        """Validate an archive (in a thread: ONNX loading takes a while), audit, then hot-swap it."""
        loop = asyncio.get_running_loop()
        try:
            prepared = await loop.run_in_executor(None, self.store.prepare, path)
        except ArchiveError as exc:
            self.reject(actor.interface)
            # Nothing changes either way, so a refusal's record is best effort (a failure is logged and counted).
            with contextlib.suppress(AuditUnavailableError):
                await self._audit(actor, "archive_refused", self.store.active.archive_id, str(path), detail=str(exc))
            raise
        archive = prepared.archive
        async with self._changes:
            await self._audit(
                actor,
                "archive",
                self.store.active.archive_id,
                archive.archive_id,
                detail=f"{len(archive.entries)} entries from {path}",
            )
            self.store.activate(prepared)
            self.metrics.archive_version.set(self.store.version)
            selection = self._select(self.requested)
            return {
                "archive": archive.archive_id,
                "entries": len(archive.entries),
                **self._commit(self.requested, selection, actor, time.monotonic()),
            }

    async def rollback(self, actor: Actor) -> dict[str, Any]:
        async with self._changes:
            history = self.store.history()
            if len(history) < 2:
                self.reject(actor.interface)
                raise NothingToRollBackError("no previous archive to roll back to")
            await self._audit(actor, "rollback", history[0].archive_id, history[1].archive_id)
            archive = self.store.rollback()
            self.metrics.archive_version.set(self.store.version)
            selection = self._select(self.requested)
            return {
                "archive": archive.archive_id,
                "entries": len(archive.entries),
                **self._commit(self.requested, selection, actor, time.monotonic()),
            }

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
            old = self.state
            if command == "start":
                if old == "estop":
                    self.reject(actor.interface)
                    raise InputError("the emergency stop is latched: reset it before starting")
                new: RunState = "running"
            else:
                new = "stopped" if old == "estop" else old
            halts = self._halts
            await self._audit(actor, command, old, new)
            if self._halts != halts:
                # A stop or e-stop came in while this was being recorded: it wins.
                with contextlib.suppress(AuditUnavailableError):
                    await self._audit(actor, "aborted", command, self.state, detail="a stop arrived first")
                self.reject(actor.interface)
                raise InputError(
                    f"a stop arrived while the {command} was being recorded; the {command} was not applied"
                )
            self.state = new
            self.metrics.estop.set(1 if new == "estop" else 0)
            return ControlOutcome(new)

    async def _halt(self, command: ControlCommand, actor: Actor) -> ControlOutcome:
        """Stop first, then record: a stop never waits on, or fails with, the audit log."""
        old = self.state
        new: RunState = "estop" if command == "estop" or old == "estop" else "stopped"
        self.state = new
        self._halts += 1
        self.metrics.estop.set(1 if new == "estop" else 0)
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
            return ControlOutcome(new)
        message = f"{error}; the {what} took effect but is not in the audit log"
        log.critical("%s by %s (%s): %s", what, actor.name, actor.interface, message)
        return ControlOutcome(new, message)

    def _select(self, requested: NDArray[np.float64]) -> Selection:
        return self.store.select(requested, self.settings.selection_mode)

    async def _audit(self, actor: Actor, action: str, old: Any, new: Any, detail: str | None = None) -> None:
        await self.audit.record(actor.name, actor.role, actor.interface, action, old, new, detail)

    def _commit(
        self,
        requested: NDArray[np.float64],
        selection: Selection,
        actor: Actor,
        received: float,
        context: ProductionContext | None = None,
    ) -> dict[str, Any]:
        """Apply an audited change of weights (and context) and its selection; no await, so nothing interleaves."""
        current = self.pending.selection if self.pending is not None else self.selection
        changed = selection.entry is not current.entry or selection.archive is not current.archive
        self.requested = requested
        if context is not None:
            self.context = context
        if changed:
            self.pending = PendingSwitch(selection, received, actor)
        return {
            "requested": requested.tolist(),
            "entry": selection.id,
            "mode": selection.mode,
            "switch_pending": changed,
        }

    # --- the loop ------------------------------------------------------------------
    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.settings.control_period
        deadline = loop.time()
        while True:
            start = loop.time()
            lateness = max(0.0, start - deadline)
            switch = self._apply_pending()
            try:
                result = await loop.run_in_executor(self._executor, self._tick, self.selection, self.state, switch)
            except Exception:  # pragma: no cover - a bug, not bad input: keep the loop alive and visible
                log.exception("tick failed")
                result = None
            self._account(lateness, result, switch, start)
            deadline += period
            now = loop.time()
            if now > deadline:
                # Overran the next deadline: count it and skip the slots we missed, so
                # the schedule stays on the absolute grid instead of drifting.
                skipped = math.floor((now - deadline) / period) + 1
                self.counts["missed"] += skipped
                self.metrics.missed.inc(skipped)
                deadline += skipped * period
            await asyncio.sleep(max(0.0, deadline - loop.time()))

    def _apply_pending(self) -> PendingSwitch | None:
        p = self.pending
        if p is None:
            return None
        self.pending = None
        self.selection = p.selection
        return p

    def _tick(self, selection: Selection, state: RunState, switch: PendingSwitch | None) -> TickResult:
        """One control tick on the worker thread."""
        t0 = time.perf_counter()
        cell = self.cell
        if switch is not None:
            # A new entry (or new weights) decides at once instead of waiting out the hold.
            cell.set_weights(selection.entry.weights)
            self.stack.decide_next()
        guard = self._guard
        guard.selection, guard.reason = selection, None
        stop = state != "running"
        out = self.stack.tick(guard, protective_stop=stop)
        fallback = guard.reason if out.decided else self._held_fallback
        self._held_fallback = fallback
        if out.result.terminated or out.result.truncated:
            self._close_episode()
        snap = self._snapshot(selection, state, cell.reduced_speed, cell.protective_stop, fallback is not None)
        d = cell.data
        # A copy for the page's cell view: a renderer thread reads it, never the live data.
        self.render_state = RenderState(cell.time, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())
        return TickResult(snap, time.perf_counter() - t0, out.inference_s, fallback, out.decided)

    def _close_episode(self) -> None:
        k = self.cell.kpi
        for key in ("placed_ok", "misrouted", "dropped", "missed", "collisions"):
            self.totals[key] += getattr(k, key)
        self.totals["energy_j"] += k.energy
        self.totals["episodes"] += 1
        self._episode += 1
        self.stack.reset(self._seed + self._episode, self.selection.entry.weights)

    def _snapshot(
        self, selection: Selection, state: RunState, reduced: bool, stop: bool, fallback: bool
    ) -> TickSnapshot:
        cell, k = self.cell, self.cell.kpi
        summary_n = k.placed_ok
        minutes = max(k.t, 1e-9) / 60.0
        cycles = k.cycles
        kpis: dict[str, int | float | None] = {
            "throughput_ppm": summary_n / minutes if k.t > 0 else 0.0,
            "cycle_time_s": float(np.mean(cycles)) if cycles else None,
            "energy_per_placement_j": k.energy / summary_n if summary_n else None,
            "placement_error_mm": float(np.mean(k.pos_errors_mm)) if k.pos_errors_mm else None,
            "wear_per_placement": k.wear_index / summary_n if summary_n else None,
            "min_separation_m": None if math.isinf(k.min_separation) else k.min_separation,
            "placed_ok": int(summary_n),
            "collisions": int(k.collisions),
            "success_rate": summary_n / max(1, k.resolved),
        }
        entry = selection.entry
        return TickSnapshot(
            tick=self.counts["ticks"] + 1,
            time=cell.time,
            wall=time.time(),
            state=state,
            phase=cell.controller.phase,
            episode=self._episode,
            joint_pos=[float(x) for x in cell.data.qpos[:6]],
            joint_vel=[float(x) for x in cell.data.qvel[:6]],
            tcp_speed=cell.tcp_speed,
            belt_speed=cell.belt_speed,
            person_radius=cell.person_radius,
            person_separation=cell.person_separation,
            protective_stop=stop,
            reduced_speed=reduced,
            fallback_active=fallback,
            entry=entry.id,
            entry_weights=entry.weights.tolist(),
            predicted=list(entry.entry.objectives.mean),
            kpis=kpis,
            totals={
                **self.totals,
                "energy_j": self.totals["energy_j"] + k.energy,
                "placed_ok": self.totals["placed_ok"] + summary_n,
            },
        )

    def _account(
        self, lateness: float, result: TickResult | None, switch: PendingSwitch | None, started: float
    ) -> None:
        m = self.metrics
        self.counts["ticks"] += 1
        m.ticks.inc()
        self._lateness.append(lateness)
        m.tick_lateness.observe(lateness)
        if lateness > LATE_THRESHOLD:
            self.counts["late"] += 1
            m.late_ticks.inc()
        if result is None:
            return
        self._compute.append(result.compute_s)
        # Inference runs on decision ticks only; a hold tick has none to report.
        if result.decided:
            self._inference.append(result.inference_s)
            m.inference.observe(result.inference_s)
        self.samples.append((self.counts["ticks"], result.compute_s, lateness, result.inference_s, result.decided))
        m.tick_compute.observe(result.compute_s)
        m.fallback_active.set(1 if result.fallback else 0)
        if result.fallback:
            self.counts["fallbacks"] += 1
            m.fallbacks.labels(reason=result.fallback).inc()
        if switch is not None:
            # From the request to the start of the first tick that runs the new entry.
            latency = max(0.0, started - switch.requested_at)
            self._switch_latency.append(latency)
            self.switch_samples.append((self.counts["ticks"], switch.interface, latency))
            m.switch_latency.labels(interface=switch.interface).observe(latency)
            self.counts["switches"] += 1
            m.switches.labels(interface=switch.interface).inc()
            m.set_active_entry(switch.selection.id, switch.selection.archive.archive_id)
            previous = self.last_switch["entry"] if self.last_switch else None
            self.last_switch = {
                "entry": switch.selection.id,
                "interface": switch.interface,
                "latency_s": latency,
                "tick": self.counts["ticks"],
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
        snap = result.snapshot
        snap.loop = self.loop_stats()
        m.protective_stop.set(1 if snap.protective_stop else 0)
        for key, gauge in m.kpi.items():
            v = snap.kpis.get(key)
            if v is not None:
                gauge.set(v)
        self.snapshot = snap
        if self.brake_requested is not None and self.rest_tick is None and max(map(abs, snap.joint_vel)) < 1e-3:
            self.rest_tick = snap.tick  # the first tick at rest after a stop signal
        for listener in self.listeners:
            try:
                listener(snap)
            except Exception:  # pragma: no cover - a listener must not stop the loop
                log.exception("tick listener failed")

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
