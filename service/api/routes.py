"""The REST resources (FastAPI, OpenAPI at /docs). Route names are stable."""

from __future__ import annotations

import io
import shutil
import tarfile
import time
import zipfile
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, File, HTTPException, Query, Request, UploadFile, status
from fastapi.responses import PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials
from prometheus_client import generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from policy_store import ArchiveError, NothingToRollBackError, ProductionContext, UnknownEntryError
from policy_store.session import LoadedEntry
from service.api.deps import Admin, Operator, RuntimeDep, Viewer, input_error, require
from service.api.deps import _bearer as bearer
from service.api.schemas import (
    ArchiveInfo,
    AuditList,
    AuditOut,
    ControlResult,
    EntryOut,
    Health,
    LoopSamples,
    PolicyList,
    Priorities,
    PrioritiesIn,
    Status,
    SwitchResult,
    SwitchSample,
)
from service.runtime import InputError, Runtime
from sim_client.layout import OBJECTIVES

health = APIRouter(tags=["health"])
api = APIRouter(prefix="/api/v1")


def _named(values: list[float] | np.ndarray) -> dict[str, float]:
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


def _entry_out(e: LoadedEntry) -> EntryOut:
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
    return Status(
        state=rt.state,
        phase=s.phase,
        tick=s.tick,
        sim_time=s.time,
        active={
            "entry": sel.id,
            "mode": sel.mode,
            "weights": _named(sel.entry.weights),
            "predicted": _named(sel.entry.entry.objectives.mean),
        },
        requested_weights=_named(rt.requested),
        context=rt.context,
        pinned=rt.store.pinned,
        archive=_archive_info(rt),
        loop=rt.loop_stats(),
        kpis=s.kpis,
        totals=s.totals,
        safety={
            "protective_stop": s.protective_stop,
            "reduced_speed": s.reduced_speed,
            "person_radius_m": s.person_radius,
            "person_separation_m": s.person_separation,
            "fallback_active": s.fallback_active,
        },
        last_switch=rt.last_switch,
    )


@api.get("/loop/samples", response_model=LoopSamples, name="loop_samples", tags=["status"])
async def loop_samples(rt: RuntimeDep, _: Viewer, since_tick: Annotated[int, Query(ge=0)] = 0) -> LoopSamples:
    ticks = [s for s in rt.samples if s[0] > since_tick]
    return LoopSamples(
        first_tick=ticks[0][0] if ticks else since_tick + 1,
        compute_s=[s[1] for s in ticks],
        lateness_s=[s[2] for s in ticks],
        inference_s=[s[3] for s in ticks],
        decided=[s[4] for s in ticks],
        switches=[SwitchSample(tick=t, interface=i, latency_s=v) for t, i, v in rt.switch_samples if t > since_tick],
        counts=dict(rt.counts),
    )


@api.get("/priorities", response_model=Priorities, name="get_priorities", tags=["priorities"])
async def get_priorities(rt: RuntimeDep, _: Viewer) -> Priorities:
    source: Literal["explicit", "context"] = "context" if rt.context != ProductionContext() else "explicit"
    return Priorities(weights=_named(rt.requested), source=source, context=rt.context)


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
        raise input_error(exc, "weights") from exc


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
async def get_policy(entry_id: str, rt: RuntimeDep, _: Viewer) -> EntryOut:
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
async def pin_policy(entry_id: str, rt: RuntimeDep, actor: Operator) -> SwitchResult:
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
    limit = rt.settings.max_upload_mb * 1024 * 1024
    data = await archive.read(limit + 1)
    if len(data) > limit:
        rt.reject(actor.interface)
        raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, f"upload exceeds {rt.settings.max_upload_mb} MB")
    target = rt.settings.data_dir / "archives" / f"upload-{time.strftime('%Y%m%dT%H%M%S')}-{time.time_ns() % 10**6}"
    try:
        root = _extract(data, target)
    except ValueError as exc:
        shutil.rmtree(target, ignore_errors=True)
        rt.reject(actor.interface)
        raise HTTPException(status.HTTP_400_BAD_REQUEST, str(exc)) from exc
    try:
        return SwitchResult(**await rt.load_archive(root, actor))
    except ArchiveError as exc:
        shutil.rmtree(target, ignore_errors=True)
        raise HTTPException(422, [{"loc": ["body", "archive"], "msg": str(exc), "type": type(exc).__name__}]) from exc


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
    return ControlResult(state=outcome.state, audit_error=outcome.audit_error)


@api.get("/audit", response_model=AuditList, name="audit", tags=["audit"])
async def audit(
    rt: RuntimeDep,
    _: Viewer,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    since_id: Annotated[int, Query(ge=0)] = 0,
    action: str | None = None,
) -> AuditList:
    rows = rt.audit.query(limit, since_id, action)
    return AuditList(records=[AuditOut(**r.__dict__) for r in rows])


def _extract(data: bytes, target: Path) -> Path:
    """Unpack an uploaded archive safely (no absolute paths, no '..', no links); returns its root."""
    target.mkdir(parents=True, exist_ok=False)
    buf = io.BytesIO(data)
    if zipfile.is_zipfile(buf):
        with zipfile.ZipFile(buf) as zf:
            for name in zf.namelist():
                _safe(name)
            zf.extractall(target)
    else:
        buf.seek(0)
        try:
            with tarfile.open(fileobj=buf, mode="r:*") as tf:
                members = tf.getmembers()
                for mem in members:
                    _safe(mem.name)
                    if not (mem.isfile() or mem.isdir()):
                        raise ValueError(f"archive member {mem.name!r} is not a plain file")
                # Members are already checked above; the "data" filter adds a second guard
                # where this Python has it (3.11.4+; Debian bookworm ships 3.11.2).
                if hasattr(tarfile, "data_filter"):
                    tf.extractall(target, members=members, filter="data")
                else:
                    tf.extractall(target, members=members)  # members validated above
        except tarfile.TarError as exc:
            raise ValueError(f"not a .tar(.gz) or .zip archive: {exc}") from exc
    manifests = sorted(target.rglob("manifest.json"), key=lambda p: len(p.parts))
    if not manifests:
        raise ValueError("the upload contains no manifest.json")
    return manifests[0].parent


def _safe(name: str) -> None:
    p = Path(name)
    if p.is_absolute() or ".." in p.parts:
        raise ValueError(f"archive member {name!r} escapes the archive directory")
