"""Request dependencies: the runtime, and bearer API keys mapped to roles."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.runtime import Actor, Runtime
from service.settings import Role

RANK: dict[Role, int] = {"viewer": 0, "operator": 1, "admin": 2}
_bearer = HTTPBearer(auto_error=False, description="API key of a viewer, operator or admin")


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime | None = getattr(request.app.state, "runtime", None)
    if runtime is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the control runtime is not running")
    return runtime


def _actor(request: Request, creds: HTTPAuthorizationCredentials | None) -> Actor:
    if creds is None or not creds.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer API key (Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    role = request.app.state.api_keys.get(creds.credentials)
    if role is None:
        request.app.state.runtime.reject("rest")
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    interface = "ui" if request.headers.get("x-apo-client") == "ui" else "rest"
    return Actor(f"{role}-key", role, interface)  # type: ignore[arg-type]


def require(role: Role):  # type: ignore[no-untyped-def]
    """A dependency admitting `role` and every role above it."""

    def dep(request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> Actor:
        actor = _actor(request, creds)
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
