"""Checks `apo-morl serve` runs before it starts anything, each failing with what is wrong and how to fix it.

A user-caused start-up failure (bad settings, missing secrets, an unusable data
directory, a port in use, a bad archive) is a `StartupError`: one line saying
what is wrong and one naming the flag, variable or document that fixes it. The
CLI prints those two lines and exits; `--debug` shows the traceback instead.
"""

from __future__ import annotations

import errno
import json
import re
import socket
import ssl
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic_settings import SettingsError

from service.settings import Settings

ENV_EXAMPLE = "deploy/apo-morl.env.example"
SETTINGS_DOC = "docs/service.md#settings"

#: Exit codes: 2 for configuration (settings, secrets), 3 for the start-up itself
#: (archive, data directory, ports; also uvicorn's code for a failed lifespan).
EXIT_CONFIG = 2
EXIT_STARTUP = 3

#: Settings that `serve` also takes as a flag.
FLAGS = {
    "archive": "--archive",
    "http_port": "--http-port",
    "stop_port": "--stop-port",
    "opcua_port": "--opcua-port",
    "data_dir": "--data-dir",
    "tls_certfile": "--tls-certfile",
    "tls_keyfile": "--tls-keyfile",
}
TLS_DOC = "docs/deploy.md#https"


class StartupError(Exception):
    """A start-up failure the user can fix: `what` went wrong, `hint` says how to fix it."""

    def __init__(self, what: str, hint: str, code: int = EXIT_STARTUP) -> None:
        super().__init__(what)
        self.what = what
        self.hint = hint
        self.code = code

    def lines(self) -> list[str]:
        return [f"error: {self.what}", f"hint: {self.hint}"]


def _one_line(text: str, limit: int = 300) -> str:
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 1] + "…"


def _where(field: str, given: Mapping[str, Any]) -> str:
    """How the user set `field`: the flag when it came from the command line, else its variable."""
    return FLAGS[field] if field in given and field in FLAGS else f"APO_{field.upper()}"


def load_settings(overrides: Mapping[str, Any], env_file: Path | None = None) -> Settings:
    """Settings from the command line, `env_file` and `APO_*` variables; errors name the variable."""
    if env_file is not None and not env_file.is_file():
        raise StartupError(
            f"env file {env_file} not found", f"copy {ENV_EXAMPLE} there and fill it in", code=EXIT_CONFIG
        )
    try:
        return Settings(_env_file=env_file, **overrides)
    except SettingsError as exc:
        # pydantic-settings: 'error parsing value for field "opcua_users" from source "EnvSettingsSource"'
        m = re.search(r'field "(\w+)"', str(exc))
        field = m.group(1) if m else "?"
        cause = exc.__cause__
        why = f": {cause}" if isinstance(cause, json.JSONDecodeError) else ""
        raise StartupError(
            f"APO_{field.upper()} is not valid JSON{why}",
            f"write it as in {ENV_EXAMPLE}, e.g. "
            + ('[{"username": "scada", "password": "...", "role": "operator"}]' if field == "opcua_users" else "[...]"),
            code=EXIT_CONFIG,
        ) from exc
    except ValidationError as exc:
        err = exc.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else "?"
        inner = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"][1:])
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise StartupError(
            f"{_where(field, overrides)}{inner}: {_one_line(err['msg'])}, got {_one_line(repr(err.get('input')), 80)}"
            + more,
            f"see the table of settings in {SETTINGS_DOC}",
            code=EXIT_CONFIG,
        ) from exc


def check_secrets(settings: Settings) -> None:
    """Outside --dev: real keys and OPC UA users, or a refusal that says where to put them."""
    try:
        settings.check_secrets()
    except ValueError as exc:
        raise StartupError(
            str(exc),
            f"copy {ENV_EXAMPLE}, replace every CHANGE_ME and pass it with --env-file; "
            "or try it out with --dev (docs/deploy.md)",
            code=EXIT_CONFIG,
        ) from exc


def check_data_dir(path: Path, given: Mapping[str, Any]) -> None:
    """The data directory exists (or can be made) and the service can write files in it."""
    where = _where("data_dir", given)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise StartupError(
            f"data directory {path} is not usable: {exc.strerror or exc}",
            f"choose a writable directory with {where}, or give this user write access to it",
        ) from exc


def check_tls(settings: Settings, given: Mapping[str, Any]) -> None:
    """HTTPS: a certificate and its key, both readable, that load together (as uvicorn will load them)."""
    if not settings.tls:
        return
    cert, key = settings.tls_certfile, settings.tls_keyfile
    both = f"{_where('tls_certfile', given)} and {_where('tls_keyfile', given)}"
    if cert is None or key is None:
        missing = "tls_keyfile" if key is None else "tls_certfile"
        raise StartupError(
            f"HTTPS needs a certificate and its key; {_where(missing, given)} is not set",
            f"set both {both}, or neither for plain HTTP ({TLS_DOC})",
            code=EXIT_CONFIG,
        )
    for field, path in (("tls_certfile", cert), ("tls_keyfile", key)):
        try:
            with path.open("rb"):
                pass
        except OSError as exc:
            raise StartupError(
                f"TLS {'certificate' if field == 'tls_certfile' else 'key'} {path} is not readable: "
                f"{exc.strerror or exc}",
                f"point {_where(field, given)} at a PEM file this user can read ({TLS_DOC})",
                code=EXIT_CONFIG,
            ) from exc
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
    except (ssl.SSLError, ValueError) as exc:
        raise StartupError(
            f"TLS certificate {cert} and key {key} do not load: {_one_line(str(exc))}",
            f"give {both} a PEM certificate and its unencrypted private key ({TLS_DOC})",
            code=EXIT_CONFIG,
        ) from exc


def check_port(host: str, port: int, what: str, flag: str) -> None:
    """Bind the port as the server will (SO_REUSEADDR, like asyncio) and let it go again."""
    if port == 0:
        return  # the OS picks a free one
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise StartupError(
                    f"{what} port {port} on {host} is already in use",
                    f"stop the other process or choose another port with {flag}",
                ) from exc
            raise StartupError(
                f"cannot listen for {what} on {host}:{port}: {exc.strerror or exc}",
                f"choose another address or port ({flag}, docs/service.md#settings)",
            ) from exc


def check_ports(settings: Settings) -> None:
    check_port(settings.http_host, settings.http_port, "HTTP", "--http-port (APO_HTTP_PORT)")
    check_port(settings.opcua_host, settings.opcua_port, "OPC UA", "--opcua-port (APO_OPCUA_PORT)")
    if settings.stop_port:  # 0: no stop port (not "any free port")
        check_port(settings.http_host, settings.stop_port, "stop", "--stop-port (APO_STOP_PORT)")


def archive_error(path: Path, exc: Exception, given: Mapping[str, Any]) -> StartupError:
    """A refused archive: the loader's message (which names the file and the reason) and what to do."""
    where = _where("archive", given)
    return StartupError(
        f"archive refused: {_one_line(str(exc))}",
        f"point {where} at an archive from `apo-morl export`, or leave it unset for the embedded one",
    )
