"""The REST resources (FastAPI, OpenAPI at /docs). Route names are stable."""

from __future__ import annotations

import asyncio
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, File, HTTPException, Query, Request, UploadFile, status
from fastapi import Path as PathParam
from fastapi.responses import PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials
from prometheus_client import generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from policy_store import ArchiveError, NothingToRollBackError, ProductionContext, UnknownEntryError
from policy_store.index import ArchiveEntry
from service.api.deps import Admin, Operator, RuntimeDep, Viewer, require
from service.api.deps import _bearer as bearer
from service.api.errors import refusal
from service.api.guard import GuardedRoute
from service.api.schemas import (
    ArchiveInfo,
    AuditList,
    AuditOut,
    ControlResult,
    EntryOut,
    HaltSample,
    Health,
    LoopSamples,
    PolicyList,
    Priorities,
    PrioritiesIn,
    SeparationIn,
    SeparationOut,
    Status,
    SwitchResult,
    SwitchSample,
)
from service.runtime import Actor, InputError, Runtime
from service.upload import Limits, Refusal, UploadError, iter_chunks, new_staging, unpack
from sim_client.layout import OBJECTIVES
from sim_client.safety import zone

health = APIRouter(tags=["health"], route_class=GuardedRoute)
api = APIRouter(prefix="/api/v1", route_class=GuardedRoute)
#: Integer query parameters end up in SQLite, whose integers are 64-bit.
INT64_MAX = 2**63 - 1
EntryId = Annotated[str, PathParam(max_length=128, description="an archive entry id")]


def _named(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {o: float(v) for o, v in zip(OBJECTIVES, values, strict=True)}


def _archive_info(rt: Runtime) -> ArchiveInfo:
    a = rt.store.active
    m = a.manifest
    return ArchiveInfo(
        id=a.archive_id,
        version=rt.store.version,
        path=str(a.path),
        entries=len(a.entries),
        created_at=m.created_at.isoformat(),
        algorithm=m.algorithm,
        source_commit=m.source_commit,
    )


def _entry_out(e: ArchiveEntry) -> EntryOut:
    en = e.entry
    return EntryOut(
        id=en.id,
        file=en.file,
        weights=_named(en.weights),
        objectives=_named(en.objectives.mean),
        ci95=_named(en.objectives.ci95),
        kpis=dict(en.kpis),
        episodes=en.episodes,
    )


@health.get("/healthz", response_model=Health, name="healthz")
async def healthz() -> Health:
    return Health(status="ok")


@health.get("/readyz", response_model=Health, name="readyz", responses={503: {"model": Health}})
async def readyz(request: Request) -> Health:
    rt: Runtime | None = getattr(request.app.state, "runtime", None)
    ready = rt is not None and rt.running and rt.counts["ticks"] > 0
    if not ready:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "archive not loaded or control loop not running")
    return Health(status="ok")


@health.get(
    "/metrics",
    response_class=PlainTextResponse,
    name="metrics",
    include_in_schema=True,
    responses={401: {"description": "APO_METRICS_REQUIRE_KEY is on and no valid key was given"}},
)
async def metrics(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> PlainTextResponse:
    rt: Runtime = request.app.state.runtime
    if rt.settings.metrics_key_required:  # it shows the e-stop state and the archive ids
        await require("viewer")(request, creds)
    return PlainTextResponse(generate_latest(rt.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@api.get("/status", response_model=Status, name="status", tags=["status"])
async def get_status(rt: RuntimeDep, _: Viewer) -> Status:
    s = rt.snapshot
    sel = rt.selection
    rec = rt.record  # one read: the fields below agree with each other
    return Status(
        state=rec.run,
        phase=s.phase,
        tick=s.tick,
        sim_time=s.time,
        active={
            "entry": sel.id,
            "mode": sel.mode,
            "weights": _named(sel.entry.weights),
            "predicted": _named(sel.entry.entry.objectives.mean),
        },
        requested_weights=_named(rec.weights),
        context=rec.context,
        pinned=rec.pinned,
        archive=_archive_info(rt),
        loop=rt.loop_stats(),
        kpis=s.kpis,
        totals=s.totals,
        safety={
            "protective_stop": s.protective_stop,
            "reduced_speed": s.reduced_speed,
            "person_radius_m": s.person_radius,
            "person_separation_m": s.person_separation,
            "separation_input_m": s.separation_input,
            "zone": zone(s.separation_input),
            "fallback_active": s.fallback_active,
        },
        core=rt.core_info,
        last_switch=rt.last_switch,
        state_version=rec.version,
        source=rec.in_force,
    )


@api.get("/loop/samples", response_model=LoopSamples, name="loop_samples", tags=["status"])
async def loop_samples(
    rt: RuntimeDep, _: Viewer, since_tick: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0
) -> LoopSamples:
    ticks = [s for s in rt.samples if s[0] > since_tick]
    return LoopSamples(
        first_tick=ticks[0][0] if ticks else since_tick + 1,
        compute_s=[s[1] for s in ticks],
        lateness_s=[s[2] for s in ticks],
        inference_s=[s[3] for s in ticks],
        decided=[s[4] for s in ticks],
        warm_s=[s[5] for s in ticks],
        switches=[
            SwitchSample(tick=t, interface=i, latency_s=v, entry=e)
            for t, i, v, e in rt.switch_samples
            if t > since_tick
        ],
        halts=[HaltSample(**h) for h in rt.halt_samples],
        counts=dict(rt.counts),
    )


@api.get("/priorities", response_model=Priorities, name="get_priorities", tags=["priorities"])
async def get_priorities(rt: RuntimeDep, _: Viewer) -> Priorities:
    rec = rt.record
    return Priorities(
        weights=_named(rec.weights),
        source=rec.in_force,
        weights_source=rec.source,
        context=rec.context,
        pinned=rec.pinned,
        version=rec.version,
    )


@api.put(
    "/priorities",
    response_model=SwitchResult,
    response_model_exclude_none=True,
    name="put_priorities",
    tags=["priorities"],
    responses={422: {"description": "invalid weights"}},
)
async def put_priorities(body: PrioritiesIn, rt: RuntimeDep, actor: Operator) -> SwitchResult:
    received = time.monotonic()
    try:
        return SwitchResult(**await rt.set_priorities(body.weights, actor, received))
    except InputError as exc:
        raise refusal(exc) from exc


@api.post(
    "/context", response_model=SwitchResult, response_model_exclude_none=True, name="post_context", tags=["priorities"]
)
async def post_context(body: ProductionContext, rt: RuntimeDep, actor: Operator) -> SwitchResult:
    received = time.monotonic()
    return SwitchResult(**await rt.set_context(body, actor, received))


@api.get("/policies", response_model=PolicyList, name="list_policies", tags=["policies"])
async def list_policies(rt: RuntimeDep, _: Viewer) -> PolicyList:
    a = rt.store.active
    return PolicyList(
        archive=a.archive_id,
        version=rt.store.version,
        pinned=rt.store.pinned,
        active=rt.selection.id,
        entries=[_entry_out(e) for e in a.entries],
    )


@api.get(
    "/policies/{entry_id}",
    response_model=EntryOut,
    name="get_policy",
    tags=["policies"],
    responses={404: {"description": "no such entry"}},
)
async def get_policy(entry_id: EntryId, rt: RuntimeDep, _: Viewer) -> EntryOut:
    try:
        return _entry_out(rt.store.active.entry(entry_id))
    except UnknownEntryError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc


@api.post(
    "/policies/{entry_id}/pin",
    response_model=SwitchResult,
    response_model_exclude_none=True,
    name="pin_policy",
    tags=["policies"],
    responses={404: {"description": "no such entry"}},
)
async def pin_policy(entry_id: EntryId, rt: RuntimeDep, actor: Operator) -> SwitchResult:
    received = time.monotonic()
    try:
        return SwitchResult(**await rt.pin(entry_id, actor, received))
    except UnknownEntryError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc


@api.delete(
    "/policies/pin",
    response_model=SwitchResult,
    response_model_exclude_none=True,
    name="unpin_policy",
    tags=["policies"],
)
async def unpin_policy(rt: RuntimeDep, actor: Operator) -> SwitchResult:
    return SwitchResult(**await rt.unpin(actor, time.monotonic()))


@api.get("/archive", response_model=ArchiveInfo, name="get_archive", tags=["archive"])
async def get_archive(rt: RuntimeDep, _: Viewer) -> ArchiveInfo:
    return _archive_info(rt)


@api.post(
    "/archive",
    response_model=SwitchResult,
    response_model_exclude_none=True,
    name="upload_archive",
    tags=["archive"],
    responses={
        400: {"description": "not an archive"},
        413: {"description": "too large"},
        422: {"description": "archive refused; the active one keeps serving"},
    },
)
async def upload_archive(
    request: Request,
    rt: RuntimeDep,
    actor: Admin,
    archive: Annotated[UploadFile, File(description="a .tar.gz/.tgz/.tar or .zip of an archive directory")],
) -> SwitchResult:
    name = archive.filename or "archive"
    try:
        root = await _receive_archive(rt, archive)
    except UploadError as exc:
        rt.reject(actor.interface)
        await audit_upload_refused(rt, actor, name, exc)
        detail = [{"loc": ["body", "archive"], "msg": str(exc), "type": exc.kind.value}]
        raise HTTPException(exc.status, detail) from exc
    try:
        return SwitchResult(**await rt.load_archive(root, actor))
    except ArchiveError as exc:
        await asyncio.to_thread(shutil.rmtree, _archive_dir(rt, root), True)
        raise HTTPException(422, [{"loc": ["body", "archive"], "msg": str(exc), "type": type(exc).__name__}]) from exc


#: One upload unpacks at a time; a second one meanwhile is refused rather than queued.
_unpacking = asyncio.Lock()


async def _receive_archive(rt: Runtime, archive: UploadFile) -> Path:
    """Copy the upload to a staging directory, unpack it there in a bounded subprocess, move it in.

    The staging directory is removed whatever happens; only a fully unpacked archive reaches
    data_dir/archives.
    """
    s = rt.settings
    if _unpacking.locked():
        raise UploadError(Refusal.busy, "another upload is being unpacked; try again when it is done")
    limits = Limits(
        max_total_bytes=s.upload_max_expanded_mb << 20,
        max_file_bytes=s.upload_max_file_mb << 20,
        max_files=s.upload_max_files,
        timeout_s=s.upload_timeout_s,
    )
    async with _unpacking:
        staging = await asyncio.to_thread(new_staging, s.data_dir)
        try:
            src = staging / "upload.bin"
            await asyncio.to_thread(_copy, archive, src, s.max_upload_mb << 20)
            root = await unpack(src, staging / "tree", limits)
            target = s.data_dir / "archives" / staging.name
            await asyncio.to_thread(_move, staging / "tree", target)
            return target / root.relative_to(staging / "tree")
        finally:
            await asyncio.to_thread(shutil.rmtree, staging, True)


def _copy(archive: UploadFile, dest: Path, limit: int) -> None:
    archive.file.seek(0)
    with dest.open("wb") as out:
        for chunk in iter_chunks(archive.file, limit):
            out.write(chunk)


def _move(src: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    src.rename(dest)  # same filesystem (both under data_dir): atomic


def _archive_dir(rt: Runtime, root: Path) -> Path:
    """The data_dir/archives/<upload> directory an archive root lies in."""
    base = rt.settings.data_dir / "archives"
    return base / root.relative_to(base).parts[0]


async def audit_upload_refused(rt: Runtime, actor: Actor, name: str, exc: UploadError) -> None:
    await rt.audit.record(
        actor.name, actor.role, actor.interface, "upload_refused", None, name, detail=f"{exc.kind.value}: {exc}"
    )


async def upload_too_large(request: Request, actor: Actor, limit: int) -> None:
    """The body guard's hook: audit an upload refused for its size before it was read."""
    rt: Runtime | None = getattr(request.app.state, "runtime", None)
    if rt is not None:
        rt.reject(actor.interface)
        await audit_upload_refused(
            rt, actor, "archive", UploadError(Refusal.too_large, f"the request body is larger than {limit} bytes")
        )


@api.post(
    "/archive/rollback",
    response_model=SwitchResult,
    response_model_exclude_none=True,
    name="rollback_archive",
    tags=["archive"],
    responses={409: {"description": "nothing to roll back to"}},
)
async def rollback_archive(rt: RuntimeDep, actor: Admin) -> SwitchResult:
    try:
        return SwitchResult(**await rt.rollback(actor))
    except NothingToRollBackError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@api.post(
    "/control/{command}",
    response_model=ControlResult,
    response_model_exclude_none=True,
    name="control",
    tags=["control"],
    responses={409: {"description": "not allowed in the current state"}},
)
async def control(
    command: Literal["start", "stop", "estop", "reset"], rt: RuntimeDep, actor: Operator
) -> ControlResult:
    try:
        outcome = await rt.run_command(command, actor)
    except InputError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return ControlResult(state=outcome.state, version=outcome.version, audit_error=outcome.audit_error)


@api.put(
    "/safety/separation",
    response_model=SeparationOut,
    name="put_separation",
    tags=["control"],
    responses={403: {"description": "outside --dev: the safety input is written over OPC UA by the safety role"}},
)
async def put_separation(body: SeparationIn, rt: RuntimeDep, actor: Operator) -> SeparationOut:
    """Place the person for tests and demos (--dev only): the safety input a scanner or PLC writes over OPC UA."""
    if not rt.settings.dev:
        rt.reject(actor.interface)
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "the safety input is written over OPC UA (SafetyState/ParameterSet/SeparationDistance) by a user "
            "with the safety role; over REST only in --dev (docs/service.md#safety-input)",
        )
    try:
        return SeparationOut(**await rt.set_separation(body.distance_m, actor))
    except InputError as exc:
        raise refusal(exc) from exc


@api.get("/audit", response_model=AuditList, name="audit", tags=["audit"])
async def audit(
    rt: RuntimeDep,
    _: Viewer,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    since_id: Annotated[int, Query(ge=0, le=INT64_MAX)] = 0,
    action: Annotated[str | None, Query(max_length=64)] = None,
) -> AuditList:
    rows = rt.audit.query(limit, since_id, action)
    return AuditList(records=[AuditOut(**r.__dict__) for r in rows])
