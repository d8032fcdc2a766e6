"""The request-body guard: a pure ASGI middleware in front of every route, and a route class.

Before any byte of a body is read, the route's handler (`GuardedRoute`) has the guard
authenticate the caller with the route's own key check (`deps.require`), refuse a wrong
content type (415) and a declared Content-Length over the route's limit (413). While the
body streams in, the middleware counts the bytes and stops the request at the limit, so a
client that lies about, or omits, Content-Length gets the same 413. JSON routes take at
most `max_body_kb`; the archive upload `max_upload_mb` plus the multipart framing.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Literal

from fastapi import HTTPException, Request, Response
from fastapi import params as fparams
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.deps import _bearer
from service.runtime import Actor
from service.settings import Settings

BodyKind = Literal["none", "json", "multipart"]
#: Room for the multipart boundaries and part headers around an uploaded file.
MULTIPART_OVERHEAD = 64 * 1024
#: Called with (request, actor, limit) when a multipart body is refused for its size (to audit it).
OnTooLarge = Callable[[Request, Actor, int], Awaitable[None]]


@dataclass(frozen=True)
class BodyPolicy:
    kind: BodyKind
    limit: int  # bytes
    check: Callable[..., Awaitable[Actor]] | None  # the route's deps.require(role) dependency, if any


def _required(dependant: Dependant) -> Callable[..., Awaitable[Actor]] | None:
    for d in dependant.dependencies:
        if getattr(d.call, "required_role", None) is not None:
            return d.call
        found = _required(d)
        if found is not None:
            return found
    return None


def _json_type(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


_GUARD = "apo.body_guard"
_POLICY = "apo.body_policy"


class GuardedRoute(APIRoute):
    """An APIRoute whose handler has the body guard admit the request before FastAPI reads the body.

    Starlette's form parser may refuse a multipart body (or skip one of the wrong type)
    without reading it, so the checks cannot wait for the first read there.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def guarded(request: Request) -> Response:
            guard: BodyGuard | None = request.scope.get(_GUARD)
            if guard is not None:
                await guard.admit(request.scope, self)
            return await handler(request)

        return guarded


class BodyGuard:
    """Authenticate, check the content type and cap the body before the route reads it."""

    def __init__(self, app: ASGIApp, settings: Settings, on_too_large: OnTooLarge | None = None) -> None:
        self.app = app
        self.json_limit = settings.max_body_kb * 1024
        self.upload_limit = settings.max_upload_mb * 1024 * 1024 + MULTIPART_OVERHEAD
        self.on_too_large = on_too_large
        self._policies: dict[int, BodyPolicy] = {}

    def policy(self, route: APIRoute | None) -> BodyPolicy:
        if route is None:
            return BodyPolicy("none", self.json_limit, None)
        cached = self._policies.get(id(route))
        if cached is not None:
            return cached
        kind: BodyKind = "none"
        if route.body_field is not None:
            form = any(isinstance(p.field_info, fparams.Form) for p in route.dependant.body_params)
            kind = "multipart" if form else "json"
        limit = self.upload_limit if kind == "multipart" else self.json_limit
        policy = BodyPolicy(kind, limit, _required(route.dependant))
        self._policies[id(route)] = policy
        return policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        scope[_GUARD] = self
        received = 0

        async def counted() -> Message:
            nonlocal received
            policy: BodyPolicy | None = scope.get(_POLICY)
            if policy is None:
                # Read before a GuardedRoute admitted it (a route of another class): admit it now,
                # still before the first byte; the router has put the route in the scope by then.
                route = scope.get("route")
                policy = await self.admit(scope, route if isinstance(route, APIRoute) else None)
            message = await receive()
            if message["type"] == "http.request" and policy.kind != "none":
                received += len(message.get("body", b""))
                if received > policy.limit:
                    await self._refuse_size(scope, policy)
            return message

        await self.app(scope, counted, send)

    async def admit(self, scope: Scope, route: APIRoute | None) -> BodyPolicy:
        """Run the checks for this route once per request; returns its policy."""
        policy: BodyPolicy | None = scope.get(_POLICY)
        if policy is None:
            policy = self.policy(route)
            scope[_POLICY] = policy
            if policy.kind != "none":
                await self._admit(scope, policy)
        return policy

    async def _admit(self, scope: Scope, policy: BodyPolicy) -> None:
        """Key, content type, declared length: in that order, before the body is read."""
        request = Request(scope)
        actor: Actor | None = None
        if policy.check is not None and getattr(request.app.state, "key_source", None) is not None:
            actor = await policy.check(request, await _bearer(request))  # raises 401/403/429
        scope["apo.actor"] = actor
        headers = Headers(scope=scope)
        ctype = headers.get("content-type", "")
        if policy.kind == "json" and not _json_type(ctype):
            raise HTTPException(415, f"Content-Type must be application/json, got {ctype or 'none'}")
        if policy.kind == "multipart" and not ctype.lower().startswith("multipart/form-data"):
            raise HTTPException(
                415, f"Content-Type must be multipart/form-data with an 'archive' file, got {ctype or 'none'}"
            )
        declared = headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > policy.limit):
            await self._refuse_size(scope, policy)

    async def _refuse_size(self, scope: Scope, policy: BodyPolicy) -> None:
        actor = scope.get("apo.actor")
        if policy.kind == "multipart" and actor is not None and self.on_too_large is not None:
            await self.on_too_large(Request(scope), actor, policy.limit)
        if policy.kind == "multipart":
            msg = f"the upload is larger than APO_MAX_UPLOAD_MB = {(policy.limit - MULTIPART_OVERHEAD) >> 20} MiB"
        else:
            msg = f"the request body is larger than APO_MAX_BODY_KB = {policy.limit >> 10} KiB"
        raise HTTPException(413, msg)
