"""The FastAPI app: its lifespan brings up the store, the audit log, the control loop and OPC UA."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi_offline import FastAPIOffline
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from policy_store import ArchiveError, ManifestStore, PolicyStore
from policy_store.check import check_sessions
from policy_store.index import ArchiveIndex
from service import persist
from service.api import errors
from service.api.guard import BodyGuard
from service.api.routes import api, health, upload_too_large
from service.api.ui import ui
from service.audit import AuditLog, AuditUnavailableError
from service.credentials import KeySource
from service.metrics import Metrics
from service.opcua_server import OpcUaServer
from service.runtime import SYSTEM, Runtime
from service.settings import Settings
from service.stop_port import StopPort
from service.throttle import FailureThrottle
from service.upload import clean_staging
from sim_client.config import CellConfig
from sim_client.layout import layouts_dict

log = logging.getLogger(__name__)

#: The embedded default archive, committed with the code (see docs/training.md).
DEFAULT_ARCHIVE = Path(__file__).resolve().parent.parent / "policy_store" / "default_archive"


#: Where the Swagger UI and ReDoc assets are served.
DOCS_ASSETS = "/docs-assets"
DOCS_PAGES = ("/docs", "/redoc")
#: The API pages load nothing from another host: the box has no internet, and ReDoc's bundle
#: would fetch its sidebar logo from a CDN (it hides the image when that fails). Inline script
#: and styles: FastAPI's page starts Swagger UI inline; both bundles inject styles; ReDoc's
#: search runs in a blob: worker.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; frame-ancestors 'self'"
)


def archive_path(settings: Settings) -> Path:
    return settings.archive if settings.archive is not None else DEFAULT_ARCHIVE


def new_store(settings: Settings) -> PolicyStore:
    """An empty store that accepts archives for this service's cell.

    Without sessions: this process selects from the manifest and never imports ONNX Runtime;
    the control core loads every archive with its sessions (service/core.py).
    """
    return ManifestStore(
        layouts_dict(), expected_config_hash=CellConfig().config_hash(), history=5, mode=settings.selection_mode
    )


def load_checked(store: PolicyStore, path: Path) -> ArchiveIndex:
    """Validate the archive at `path` in full, then make it active (ArchiveError if it is refused).

    A store without sessions checks manifest, layouts and checksums itself, and the graphs (they
    load, their shapes, a finite bounded warm-up action) in a child process that imports ONNX
    Runtime and exits: start-up refuses what the core would, before anything starts.
    """
    prepared = store.prepare(path)
    if not store.sessions:
        check_sessions(prepared.archive.path, store.expected_layouts, store.expected_config_hash)
    return store.activate(prepared)


def _brake_note(runtime: Runtime) -> str:
    """When a signal braked the arm: its last running tick and the first tick at rest."""
    if runtime.brake_requested is None:
        return ""
    why, tick, speed = runtime.brake_requested
    rest = "not at rest" if runtime.rest_tick is None else f"at rest at tick {runtime.rest_tick}"
    return f"; {why}: braking from tick {tick + 1} at {speed:.2f} rad/s, {rest}"


def restore_plan(settings: Settings) -> persist.Restore:
    """Which archive start-up loads: the one in the state file when there is one, else the configured one."""
    if not settings.persist_state:  # no state file at all: every start is a first start
        return persist.Restore(None, archive_path(settings))
    return persist.plan(settings.data_dir, archive_path(settings), DEFAULT_ARCHIVE, settings.restore_state)


def load_planned(store: PolicyStore, plan: persist.Restore, fallback: Path) -> ArchiveIndex:
    """Load the plan's archive; if the saved one fails validation, say so in the plan and load `fallback`.

    An ArchiveError from `fallback` itself propagates (nothing left to fall back to).
    """
    if plan.archive != fallback:
        try:
            return load_checked(store, plan.archive)
        except ArchiveError as exc:
            saved = plan.saved.archive_id if plan.saved is not None else "?"
            plan.lost.append(("archive", f"archive {saved}: {plan.archive} fails validation: {exc}"))
            plan.archive = fallback
    return load_checked(store, fallback)


def _start_stop_port(settings: Settings, app: FastAPI) -> StopPort | None:
    """The stop port's listener (service/stop_port.py), once the core runs; None when APO_STOP_PORT is 0."""
    if not settings.stop_port:
        return None
    stop = StopPort(settings, app.state, asyncio.get_running_loop())
    stop.start()
    app.state.stop_port = stop
    return stop


def create_app(settings: Settings, store: PolicyStore | None = None, restore: persist.Restore | None = None) -> FastAPI:
    """The service app; everything stateful starts in its lifespan, on the server's event loop.

    `store` may come with its archive already loaded (the CLI loads it first, to report a bad
    archive before anything starts) and `restore` with the plan it loaded it by; otherwise the
    lifespan plans and loads (the state file's archive, else `archive_path(settings)`).
    """
    settings.check_secrets()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        cell_config = CellConfig()
        stale = clean_staging(settings.data_dir)
        if stale:
            log.info("removed %d unfinished upload(s) from %s", stale, settings.data_dir / "staging")
        if store is not None:
            plan = restore or persist.Restore(None, archive_path(settings))
            archive = store.active
            policies = store
        else:
            plan = restore or restore_plan(settings)
            policies = new_store(settings)
            # A bad configured archive at start-up is fatal: there is nothing to fall back to.
            archive = load_planned(policies, plan, archive_path(settings))
        path = plan.archive
        log.info("archive %s: %d entries from %s", archive.archive_id, len(archive.entries), path)
        metrics = Metrics()
        audit = AuditLog(
            settings.data_dir / "audit.db",
            on_failure=lambda action, _: metrics.audit_failures.labels(action=action).inc(),
        )
        runtime = Runtime(settings, policies, audit, metrics, cell_config, embedded=DEFAULT_ARCHIVE)
        opcua = OpcUaServer(runtime, settings)
        app.state.runtime = runtime
        app.state.key_source = KeySource(settings.load_keys, settings.api_keys_file)
        app.state.key_throttle = FailureThrottle(
            settings.auth_max_failures, settings.auth_window_s, settings.auth_lockout_s, settings.auth_lockout_max_s
        )
        app.state.opcua = opcua
        # Fail closed from the start: a service that cannot audit does not come up.
        await audit.record(
            SYSTEM.name, SYSTEM.role, SYSTEM.interface, "startup", None, archive.archive_id, detail=f"archive {path}"
        )
        await runtime.restore(plan)  # before the loop and OPC UA: both start from the restored record
        # OPC UA first: building its address space keeps the loop busy for seconds,
        # which would count as missed deadlines if the control loop already ran.
        await opcua.start()
        await runtime.start()
        stop_port = _start_stop_port(settings, app)
        try:
            yield
        finally:
            if stop_port is not None:  # first: no stop-port thread writes to the core once it quits
                await asyncio.to_thread(stop_port.close)
            # SIGTERM lands here via uvicorn: brake the arm, close OPC UA sessions, flush the audit log.
            await runtime.shutdown()
            await opcua.stop()
            with contextlib.suppress(AuditUnavailableError):  # logged and counted; the stop goes on
                await audit.record(
                    SYSTEM.name,
                    SYSTEM.role,
                    SYSTEM.interface,
                    "shutdown",
                    None,
                    None,
                    detail=f"{runtime.counts['ticks']} ticks, {runtime.counts['missed']} missed" + _brake_note(runtime),
                )
            audit.close()
            log.info("service stopped cleanly")

    # /docs and /redoc with Swagger UI and ReDoc served from fastapi-offline's package data, not a
    # CDN: an edge box has no internet. No validator badge either (Swagger UI would call out for it).
    app = FastAPIOffline(
        title="APO-MORL edge service",
        version="1.0",
        summary="Priorities and production context in, a Pareto-optimal policy driving the UR5 cell out.",
        lifespan=lifespan,
        static_url=DOCS_ASSETS,
        swagger_ui_parameters={"validatorUrl": None},
    )
    app.include_router(health)
    app.include_router(api)
    app.include_router(ui)  # the operator page; its lifespan runs the cell renderer inside the app's

    @app.exception_handler(AuditUnavailableError)
    async def audit_unavailable(request: Request, exc: AuditUnavailableError) -> JSONResponse:
        # Raised before the change was applied (service/runtime.py): refuse it, loudly.
        return JSONResponse(
            {"detail": f"{exc}; the change was not applied"}, status_code=503, headers={"Retry-After": "10"}
        )

    errors.install(app)
    # Pure ASGI middleware only: a BaseHTTPMiddleware reads the body in a task group, which
    # would turn the body guard's 413 into an exception group (and FastAPI's 400).
    app.add_middleware(DocsCsp)
    app.add_middleware(HttpLatency)
    # Outermost: nothing below reads a body the guard has not admitted.
    app.add_middleware(BodyGuard, settings=settings, on_too_large=upload_too_large)
    return app


class DocsCsp:
    """Adds the Content-Security-Policy header to the API documentation pages."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] not in DOCS_PAGES:
            await self.app(scope, receive, send)
            return

        async def with_csp(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message)["Content-Security-Policy"] = DOCS_CSP
            await send(message)

        await self.app(scope, receive, with_csp)


class HttpLatency:
    """Observes each API request's duration by method, route name and status."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def watch(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, watch)
        finally:
            runtime: Runtime | None = getattr(scope["app"].state, "runtime", None)
            route = scope.get("route")  # the router fills it in on the shared scope
            if runtime is not None and isinstance(route, APIRoute):
                runtime.metrics.http.labels(scope["method"], route.name, str(status)).observe(time.perf_counter() - t0)
