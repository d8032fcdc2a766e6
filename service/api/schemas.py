"""Response and request models of the REST API."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from policy_store import ProductionContext


class Health(BaseModel):
    status: Literal["ok", "not_ready"]
    detail: str = ""


class PrioritiesIn(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a typo'd `wieghts` is refused, not ignored

    weights: list[float] = Field(
        description="six weights in [0, 1] (throughput, cycle_time, energy, precision, "
        "wear, safety), not all zero; normalised to sum 1"
    )


Source = Literal["rest", "opcua", "ui", "context", "pin", "default"]


class Priorities(BaseModel):
    weights: dict[str, float]
    source: Source = Field(
        description="what decides the active entry: `pin` while an entry is pinned, else who set the weights "
        "(`rest`, `opcua`, `ui`, `context`; `default` for the uniform weights of a first start)"
    )
    weights_source: Source = Field(description="who set the weights (they apply again after an unpin)")
    context: ProductionContext
    pinned: str | None
    version: int = Field(description="version of the state record these values are from")


class SeparationIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    distance_m: float | None = Field(
        description="the safety scanner's separation distance in m, in [0, 100]; null or negative: no reading"
    )


class SeparationOut(BaseModel):
    separation_m: float | None = Field(description="the separation distance in force, m (null: none)")
    zone: str = Field(description="restricted, collaborative, warning or clear")


class SwitchResult(BaseModel):
    requested: list[float]
    entry: str
    mode: str
    switch_pending: bool
    version: int = Field(description="version of the state record after the change")
    source: Source
    state_error: str | None = Field(
        None, description="set when the change is in force but the state file could not be written"
    )
    archive: str | None = None
    entries: int | None = None


class EntryOut(BaseModel):
    id: str
    file: str
    weights: dict[str, float]
    objectives: dict[str, float]
    ci95: dict[str, float]
    kpis: dict[str, float | None]
    episodes: int


class PolicyList(BaseModel):
    archive: str
    version: int
    pinned: str | None
    active: str
    entries: list[EntryOut]


class ArchiveInfo(BaseModel):
    id: str
    version: int
    path: str
    entries: int
    created_at: str
    algorithm: str
    source_commit: str


class Status(BaseModel):
    state: str
    phase: str
    tick: int
    sim_time: float
    active: dict[str, Any]
    requested_weights: dict[str, float]
    context: ProductionContext
    pinned: str | None
    archive: ArchiveInfo
    loop: dict[str, int | float] = Field(description="counters (ticks, missed, ...) and timings in ms")
    kpis: dict[str, int | float | None]
    totals: dict[str, int | float] = Field(description="part counts and episodes since start-up, energy in J")
    safety: dict[str, Any]
    core: dict[str, Any] = Field(
        default_factory=dict, description="the control core process: its pid and scheduler (SCHED_FIFO where allowed)"
    )
    last_switch: dict[str, Any] | None
    state_version: int = Field(description="version of the state record (requested weights, context, pin, run state)")
    source: Source = Field(description="what decides the active entry, as in GET /priorities")


class ControlResult(BaseModel):
    state: str
    version: int = Field(description="version of the state record after the command")
    audit_error: str | None = Field(
        None, description="set when a stop or e-stop took effect but its audit record could not be written"
    )


class AuditOut(BaseModel):
    id: int
    ts: str = Field(description="ISO 8601, UTC")
    actor: str
    role: str
    interface: str
    action: str
    old: Any = None
    new: Any = None
    detail: str | None = None


class AuditList(BaseModel):
    records: list[AuditOut]


class SwitchSample(BaseModel):
    tick: int = Field(description="the first tick that ran the new entry")
    interface: str
    latency_s: float
    entry: str = Field(description="the entry switched to")


class HaltSample(BaseModel):
    version: int | None = Field(
        description="the state record's version the stop produced (as in its REST or OPC UA response); "
        "null for a stop-port halt the event loop has not recorded yet"
    )
    command: str
    received: float = Field(description="when the service took the request, CLOCK_MONOTONIC s")
    applied: float = Field(description="start of the core's first tick that ran it, CLOCK_MONOTONIC s")
    latency_s: float
    halt: int = Field(0, description="the service's count of stops and e-stops; the stop port answers with it")
    interface: str = Field("rest", description="rest, ui, opcua or stop (the stop port)")


class LoopSamples(BaseModel):
    """Raw per-tick timings after `since_tick` (the latency benchmark reads these)."""

    first_tick: int = Field(description="tick of the first sample returned")
    compute_s: list[float]
    lateness_s: list[float]
    inference_s: list[float] = Field(description="policy inference of each tick, 0 on a tick that held its action")
    decided: list[bool] = Field(description="whether the policy ran on each tick (every decision_ticks)")
    warm_s: list[float] = Field(
        default_factory=list,
        description="the warm-up pass before each tick's deadline (observation and inference, discarded), 0 if none",
    )
    switches: list[SwitchSample]
    halts: list[HaltSample] = Field(default_factory=list, description="the last stops and e-stops, received to applied")
    counts: dict[str, int]
