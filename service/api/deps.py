"""Request dependencies: the runtime, and bearer API keys mapped to roles (throttled per client address)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.runtime import Actor, Runtime
from service.settings import Role
from service.throttle import FailureThrottle

log = logging.getLogger(__name__)
RANK: dict[Role, int] = {"viewer": 0, "operator": 1, "admin": 2, "safety": 0}  # safety: an OPC UA role
_bearer = HTTPBearer(auto_error=False, description="API key of a viewer, operator or admin")


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime | None = getattr(request.app.state, "runtime", None)
    if runtime is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the control runtime is not running")
    return runtime


class KeyRefusedError(Exception):
    """A presented key was not accepted: `status` 401 (unknown) or 429 (locked out for `retry_after` s)."""

    def __init__(self, status_code: int, detail: str, retry_after: int = 0) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail
        self.retry_after = retry_after


@dataclass
class KeyCheck:
    """What `check_key` found: the role, or the refusal; and the audit rows it calls for, in order."""

    role: Role | None = None
    refusal: KeyRefusedError | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    """keyword arguments of AuditLog.record."""


def check_key(state: object, key: str, client: str, interface: str) -> KeyCheck:
    """The lookup and throttling of `authenticate`, without its awaits: the stop port runs it on
    its own threads (the throttle takes a lock) and leaves the audit rows to the event loop.

    A locked-out client is refused before its key is looked at, so a guess gets the same answer
    whether or not it was right.
    """
    throttle: FailureThrottle = state.key_throttle  # type: ignore[attr-defined]
    out = KeyCheck()
    wait = throttle.retry_after(client)
    if wait > 0:
        secs = math.ceil(wait)
        if throttle.first_refusal(client):  # one row per lockout, not one per attempt
            why = f"client {client} locked out for {secs} s more; further attempts until then get no row"
            out.rows.append(dict(actor=client, role="none", interface=interface, action="login_throttled", detail=why))
        out.refusal = KeyRefusedError(429, f"too many unknown API keys from {client}: try again in {secs} s", secs)
        return out
    ring, note = state.key_source.current()  # type: ignore[attr-defined]
    if note is not None:
        log.warning("%s", note)
        out.rows.append(dict(actor="system", role="admin", interface="system", action="api_keys", detail=note))
    out.role = ring.get(key)
    if out.role is None:
        lock = throttle.failure(client)
        why = f"unknown API key from {client}" + (f"; locked out for {lock:g} s" if lock else "")
        out.rows.append(dict(actor=client, role="none", interface=interface, action="login_failed", detail=why))
        out.refusal = KeyRefusedError(401, "unknown API key")
    return out


async def authenticate(state: object, key: str, client: str, interface: str) -> Role:
    """The role of `key` presented by `client`, or KeyRefusedError; failures are counted, audited and throttled."""
    runtime: Runtime = state.runtime  # type: ignore[attr-defined]
    check = check_key(state, key, client, interface)
    if check.refusal is not None:
        runtime.reject(interface)  # type: ignore[arg-type]
    for row in check.rows:
        await runtime.audit.record(**row)
    if check.refusal is not None:
        raise check.refusal
    assert check.role is not None
    return check.role


async def _actor(request: Request, creds: HTTPAuthorizationCredentials | None) -> Actor:
    if creds is None or not creds.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer API key (Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    interface = "ui" if request.headers.get("x-apo-client") == "ui" else "rest"
    client = request.client.host if request.client is not None else "unknown"
    try:
        role = await authenticate(request.app.state, creds.credentials, client, interface)
    except KeyRefusedError as exc:
        headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else {"WWW-Authenticate": "Bearer"}
        raise HTTPException(exc.status_code, exc.detail, headers=headers) from None
    return Actor(f"{role}-key", role, interface)  # type: ignore[arg-type]


def require(role: Role):  # type: ignore[no-untyped-def]
    """A dependency admitting `role` and every role above it."""

    async def dep(request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> Actor:
        actor = await _actor(request, creds)
        if RANK[actor.role] < RANK[role]:
            request.app.state.runtime.reject(actor.interface)
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"{actor.role} may not do this: requires {role}")
        return actor

    dep.required_role = role  # type: ignore[attr-defined]  # the body guard finds the route's check by it
    return dep


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
Viewer = Annotated[Actor, Depends(require("viewer"))]
Operator = Annotated[Actor, Depends(require("operator"))]
Admin = Annotated[Actor, Depends(require("admin"))]
