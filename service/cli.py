"""`apo-morl serve`: one process, one event loop: uvicorn, the OPC UA server and the control loop."""

from __future__ import annotations

import asyncio
import logging
import signal
from pathlib import Path
from typing import Annotated, Any

import typer


def serve(
    archive: Annotated[Path | None, typer.Option(help="archive directory (default: the embedded one)")] = None,
    http_port: Annotated[int | None, typer.Option(help="REST port [default: 8000, APO_HTTP_PORT]")] = None,
    opcua_port: Annotated[int | None, typer.Option(help="OPC UA port [default: 4840, APO_OPCUA_PORT]")] = None,
    data_dir: Annotated[Path | None, typer.Option(help="certificates and audit log [APO_DATA_DIR]")] = None,
    dev: Annotated[bool, typer.Option("--dev", help="development keys, OPC UA None endpoint, anonymous reads")] = False,
) -> None:
    """Serve the archive: REST on --http-port, OPC UA on --opcua-port, the cell at 20 Hz."""
    import uvicorn
    from pydantic import ValidationError

    from service.app import create_app
    from service.settings import Settings

    given: dict[str, Any] = {"archive": archive, "http_port": http_port, "opcua_port": opcua_port, "data_dir": data_dir}
    overrides = {k: v for k, v in given.items() if v is not None}
    if dev:
        overrides["dev"] = True
    try:
        settings = Settings(**overrides)
        app = create_app(settings)
    except (ValidationError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # asyncua logs every session and subscription at INFO; keep it to warnings.
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    config = uvicorn.Config(
        app,
        host=settings.http_host,
        port=settings.http_port,
        log_level="info",
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=5,
    )
    server = uvicorn.Server(config)
    # uvicorn shuts down gracefully on SIGTERM, then re-raises it to the handler it
    # found. A no-op handler here makes a completed graceful stop exit with 0.
    signal.signal(signal.SIGTERM, lambda *_: None)
    asyncio.run(server.serve())
    if not server.started:
        # The lifespan failed (a missing or refused archive, a port in use): uvicorn
        # logged why. Exit 3 is uvicorn's own code for a failed start-up.
        raise typer.Exit(3)
