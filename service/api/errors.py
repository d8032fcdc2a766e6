"""REST answers to refused input: field-level 4xx bodies that always encode as JSON."""

from __future__ import annotations

import math
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from service.validation import InputError, kind_of


def refusal(exc: InputError, where: str = "body") -> HTTPException:
    """The HTTP answer for a validator refusal, from the one status table in service.validation."""
    return HTTPException(
        exc.status.http, [{"loc": [where, exc.field or "body"], "msg": str(exc), "type": exc.kind.value}]
    )


def _safe(value: Any) -> Any:
    """A JSON-encodable copy: NaN and infinities become strings (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_safe(v) for v in value]
    if value is None or isinstance(value, str | int | float | bool):
        return value
    return str(value)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    # FastAPI's own handler echoes the input; a NaN there made the 422 fail to encode (a 500).
    # The input is left out (the client has it), the kind says what was wrong.
    assert isinstance(exc, RequestValidationError)
    detail = [
        {
            "loc": _safe(list(e.get("loc", ()))),
            "msg": str(e.get("msg", "")),
            "type": kind_of(str(e.get("type", ""))).value,
        }
        for e in exc.errors()
    ]
    return JSONResponse({"detail": detail}, status_code=422)


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation_error)
