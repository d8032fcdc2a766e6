"""The operator page: its static assets, a live stream (WebSocket) and the cell view.

The page uses the same API keys and roles as REST: every request it makes goes
through the REST routes with `Authorization: Bearer <key>` (and `x-apo-client: ui`,
so the audit shows interface "ui"). Browsers cannot set headers on a WebSocket, so
the stream takes the key in its first message, never in the URL (URLs end up in logs).

A WebSocket rather than a streaming HTTP response because uvicorn closes WebSockets
(code 1012) when it shuts down, while it waits up to its graceful timeout for open
HTTP responses: an open page would otherwise hold up SIGTERM, and the brakes, by 5 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
from collections.abc import AsyncIterator, Reversible
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, HTTPException, Query, Request, Response, WebSocket, WebSocketDisconnect, status
from fastapi.responses import FileResponse, HTMLResponse
from prometheus_client import Gauge
from pydantic import BaseModel

from service.api.deps import KeyRefusedError, Viewer, authenticate
from service.render import CellRenderService, Frame
from service.runtime import Runtime, TickSnapshot

log = logging.getLogger(__name__)

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
#: The page's assets by name; served from this table only, so no path from a request reaches the disk.
ASSETS = {
    "app.js": "text/javascript; charset=utf-8",
    "app.css": "text/css; charset=utf-8",
    "favicon.svg": "image/svg+xml",
}
STREAM_HZ = 10.0  # telemetry messages per second (the page needs >= 5)
AUTH_TIMEOUT = 5.0  # s for the first (key) message of a stream
SAMPLES_MAX = 200  # per-tick timings in one stream message at most
FRAME_WAIT = 5.0  # s GET /cell.jpg waits for a frame (the first one sets up the GL context)
CLOSE_UNAUTHORIZED = 4401  # WebSocket close codes 4000-4999 are the application's; 4401 mirrors HTTP 401
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


class WhoAmI(BaseModel):
    actor: str
    role: str
    interface: str


class StreamHub:
    """Wakes the page streams every few ticks (and on each new frame); builds one message per wake-up."""

    def __init__(self, runtime: Runtime, renderer: CellRenderService, hz: float = STREAM_HZ) -> None:
        self.runtime = runtime
        self.renderer = renderer
        self.every = max(1, round(1.0 / (hz * runtime.settings.control_period)))
        self.generation = 0
        self.wake = asyncio.Event()
        self.clients = 0
        self._ticks = 0
        self._upto = 0  # last tick whose timings went into a message
        self._switches_upto = 0
        self._cached: tuple[int, str] = (-1, "")
        self._m_clients = Gauge("apo_ui_streams", "open operator page streams", registry=runtime.metrics.registry)
        self._m_clients.set_function(lambda: self.clients)

    def start(self) -> None:
        self.runtime.listeners.append(self._on_tick)
        self.renderer.add_listener(self._on_frame)

    def stop(self) -> None:
        if self._on_tick in self.runtime.listeners:
            self.runtime.listeners.remove(self._on_tick)
        self.renderer.remove_listener(self._on_frame)
        self._poke()

    def _on_tick(self, _: TickSnapshot) -> None:
        # Runs on the event loop inside the control loop's accounting: O(1), nothing else.
        self._ticks += 1
        if self._ticks % self.every == 0:
            self.generation += 1
            self._poke()

    def _on_frame(self, _: Frame) -> None:
        self._poke()

    def _poke(self) -> None:
        event, self.wake = self.wake, asyncio.Event()
        event.set()

    def message(self) -> str:
        """The telemetry message of the current generation, encoded once for every client."""
        if self._cached[0] != self.generation:
            self._cached = (self.generation, json.dumps(self._build(), separators=(",", ":")))
        return self._cached[1]

    def _build(self) -> dict[str, Any]:
        rt, s = self.runtime, self.runtime.snapshot
        samples = _newer(rt.samples, self._upto)
        if samples:
            self._upto = samples[-1][0]
        switches = _newer(rt.switch_samples, self._switches_upto)
        if switches:
            self._switches_upto = switches[-1][0]
        return {
            "type": "tick",
            "tick": s.tick,
            "sim_time": s.time,
            "wall": s.wall,
            "state": s.state,
            "phase": s.phase,
            "episode": s.episode,
            "entry": s.entry,
            "mode": rt.selection.mode,
            "entry_weights": s.entry_weights,
            "requested": rt.requested.tolist(),
            "source": rt.record.in_force,  # the state record's, never derived by the page
            "version": rt.record.version,
            "pinned": rt.store.pinned,
            "context": rt.context.model_dump(),
            "archive": {"id": rt.store.active.archive_id, "version": rt.store.version},
            "kpis": s.kpis,
            "totals": s.totals,
            "loop": s.loop,
            "safety": {
                "protective_stop": s.protective_stop,
                "reduced_speed": s.reduced_speed,
                "fallback_active": s.fallback_active,
                "person_separation_m": s.person_separation,
                "person_radius_m": s.person_radius,
                "separation_input_m": s.separation_input,
            },
            "tcp_speed": s.tcp_speed,
            "belt_speed": s.belt_speed,
            "last_switch": rt.last_switch,
            # ms, rounded to the microsecond: [tick, compute, lateness]
            "samples": [[t, round(c * 1e3, 3), round(late * 1e3, 3)] for t, c, late, *_ in samples],
            "switches": [[t, iface, round(v * 1e3, 3)] for t, iface, v, _ in switches],
            "render": dataclasses.asdict(self.renderer.stats()),
            "clients": self.clients,
        }


def _newer(rows: Reversible[tuple[Any, ...]], after: int) -> list[tuple[Any, ...]]:
    """The rows whose tick (first field) is above `after`, oldest first; reads from the end, so O(new)."""
    out: list[tuple[Any, ...]] = []
    for row in reversed(rows):
        if row[0] <= after or len(out) >= SAMPLES_MAX:
            break
        out.append(row)
    out.reverse()
    return out


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Nested inside the app's lifespan: starts after the control loop, stops before it."""
    runtime: Runtime = app.state.runtime
    renderer = CellRenderService(runtime)
    hub = StreamHub(runtime, renderer)
    app.state.renderer, app.state.stream_hub = renderer, hub
    renderer.start()
    hub.start()
    try:
        yield
    finally:
        hub.stop()
        renderer.stop()


ui = APIRouter(tags=["operator page"], lifespan=lifespan)


@ui.get("/", response_class=HTMLResponse, name="ui_page", include_in_schema=False)
async def page() -> FileResponse:
    return FileResponse(
        UI_DIR / "index.html",
        media_type="text/html; charset=utf-8",
        headers={"Content-Security-Policy": CSP, "Referrer-Policy": "no-referrer", "Cache-Control": "no-cache"},
    )


@ui.get("/ui/{asset}", response_class=FileResponse, name="ui_asset", include_in_schema=False)
async def asset(asset: str) -> FileResponse:
    media = ASSETS.get(asset)
    if media is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no asset {asset!r}")
    return FileResponse(UI_DIR / asset, media_type=media, headers={"Cache-Control": "no-cache"})


@ui.get("/api/v1/whoami", response_model=WhoAmI, name="whoami", tags=["status"])
async def whoami(actor: Viewer) -> WhoAmI:
    """The role of the presented key (the page signs in with it)."""
    return WhoAmI(actor=actor.name, role=actor.role, interface=actor.interface)


@ui.get(
    "/api/v1/cell.jpg",
    response_class=Response,
    name="cell_view",
    tags=["status"],
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "the latest picture of the cell"},
        503: {"description": "no cell view (no renderer, or no frame in time)"},
    },
)
async def cell_view(
    request: Request, _: Viewer, after: Annotated[int, Query(ge=0, description="a frame newer than this seq")] = 0
) -> Response:
    """A JPEG of the cell, rendered off the control path; `X-Frame-Seq` numbers it."""
    renderer: CellRenderService = request.app.state.renderer
    renderer.want()
    frame = await renderer.next_frame(after, FRAME_WAIT)
    if frame is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, renderer.error or f"no frame within {FRAME_WAIT} s")
    return Response(
        frame.jpeg,
        media_type="image/jpeg",
        headers={"Cache-Control": "no-store", "X-Frame-Seq": str(frame.seq), "X-Sim-Time": f"{frame.sim_time:.3f}"},
    )


@ui.websocket("/api/v1/stream", name="stream")
async def stream(ws: WebSocket) -> None:
    """Telemetry (JSON text, 10 Hz) and, while the page shows it, the cell view (JPEG binary messages).

    First client message: {"key": "<API key>", "view": true}; later ones: {"type": "view", "on": bool}.
    """
    await ws.accept()
    hub: StreamHub = ws.app.state.stream_hub
    first = await _authenticate(ws, hub.runtime)
    if first is None:
        return
    client = {"view": bool(first.get("view", True))}
    hub.clients += 1
    sender = asyncio.create_task(_send(ws, hub, client), name="ui-stream")
    try:
        while True:
            msg = _parse(await ws.receive_text())
            if msg is not None and msg.get("type") == "view":
                client["view"] = bool(msg.get("on"))
    except (WebSocketDisconnect, KeyError):  # KeyError: a binary message; we only take text
        pass
    finally:
        hub.clients -= 1
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender


async def _authenticate(ws: WebSocket, runtime: Runtime) -> dict[str, Any] | None:
    """The first message's key, checked against the REST keys; closes with 4401 if refused."""
    try:
        msg = _parse(await asyncio.wait_for(ws.receive_text(), AUTH_TIMEOUT))
    except WebSocketDisconnect:
        return None
    except (TimeoutError, KeyError):
        msg = None
    key = msg.get("key") if msg is not None else None
    role: str | None = None
    code, detail = 401, "unknown API key" if msg is not None else 'the first message must be {"key": "<API key>"}'
    if isinstance(key, str) and key:
        try:  # counted, audited and throttled like a REST key (it counts the refusal too)
            role = await authenticate(ws.app.state, key, ws.client.host if ws.client else "unknown", "ui")
        except KeyRefusedError as exc:
            code, detail = exc.status_code, exc.detail
    else:
        runtime.reject("ui")
    if role is None:
        with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):  # it may have gone already
            await ws.send_json({"type": "error", "status": code, "detail": detail})
            await ws.close(CLOSE_UNAUTHORIZED, detail)
        return None
    await ws.send_json({"type": "hello", "role": role, "stream_hz": STREAM_HZ})
    return msg


def _parse(text: str) -> dict[str, Any] | None:
    try:
        msg = json.loads(text)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) else None


async def _send(ws: WebSocket, hub: StreamHub, client: dict[str, bool]) -> None:
    """Always the newest: a slow client skips messages and frames instead of queueing them."""
    sent_gen, sent_frame = -1, 0
    try:
        while True:
            wake = hub.wake  # taken before looking, so a poke in between is not lost
            if hub.generation != sent_gen:
                sent_gen = hub.generation
                await ws.send_text(hub.message())
            if client["view"]:
                hub.renderer.want()
                frame = hub.renderer.latest
                if frame is not None and frame.seq != sent_frame:
                    sent_frame = frame.seq
                    await ws.send_bytes(frame.jpeg)
            await wake.wait()
    except (WebSocketDisconnect, RuntimeError, OSError):  # the client went away mid-send
        return
    except Exception:  # pragma: no cover - a bug: say so, the page reconnects
        log.exception("operator page stream failed")
        with contextlib.suppress(Exception):
            await ws.close(1011, "internal error")
