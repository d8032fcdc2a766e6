"""`apo-morl serve`: one process, one event loop: uvicorn, the OPC UA server and the control loop."""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    import uvicorn


def serve(
    archive: Annotated[Path | None, typer.Option(help="archive directory (default: the embedded one)")] = None,
    http_port: Annotated[int | None, typer.Option(help="REST port (default 8000; APO_HTTP_PORT)")] = None,
    opcua_port: Annotated[int | None, typer.Option(help="OPC UA port (default 4840; APO_OPCUA_PORT)")] = None,
    stop_port: Annotated[
        int | None,
        typer.Option(
            help="stop port: POST /estop and /stop only, off the REST event loop (e.g. 8002; default 0: off; "
            "APO_STOP_PORT)"
        ),
    ] = None,
    data_dir: Annotated[Path | None, typer.Option(help="certificates, audit log (./data; APO_DATA_DIR)")] = None,
    env_file: Annotated[
        Path | None, typer.Option(help="APO_* settings file, e.g. a copy of deploy/apo-morl.env.example")
    ] = None,
    dev: Annotated[
        bool,
        typer.Option(
            "--dev",
            help="development mode: the keys dev-viewer/-operator/-admin and, on OPC UA, the None "
            "endpoint where anonymous clients read and write as operator. Never on a cell network.",
        ),
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", envvar="APO_DEBUG", help="tracebacks for start-up errors")] = False,
    tls_certfile: Annotated[
        Path | None, typer.Option(help="PEM certificate: serve REST over HTTPS (APO_TLS_CERTFILE)")
    ] = None,
    tls_keyfile: Annotated[Path | None, typer.Option(help="its PEM private key (APO_TLS_KEYFILE)")] = None,
    discard_state: Annotated[
        bool,
        typer.Option(
            "--discard-state",
            help="start from --archive (or the embedded one) with uniform weights, not from the state saved in "
            "DATA_DIR/state.json (APO_RESTORE_STATE=false); audited. Without it a restart restores the saved state "
            "and a given --archive only applies to a first start.",
        ),
    ] = False,
) -> None:
    """Serve the archive: REST on --http-port, OPC UA on --opcua-port, the cell at 20 Hz."""
    from service.startup import StartupError

    try:
        server = _prepare(
            archive,
            http_port,
            opcua_port,
            data_dir,
            env_file,
            dev,
            tls_certfile,
            tls_keyfile,
            discard_state,
            stop_port=stop_port,
        )
    except StartupError as exc:
        if debug:
            raise
        for line in exc.lines():
            typer.echo(line, err=True)
        raise typer.Exit(exc.code) from None
    # The tick runs on a worker thread while the loop waits; a 1 ms GIL switch
    # interval (default 5 ms) lets the waking loop thread take the GIL sooner.
    sys.setswitchinterval(0.001)
    # uvicorn shuts down gracefully on SIGTERM, then re-raises it to the handler it
    # found. A no-op handler here makes a completed graceful stop exit with 0.
    signal.signal(signal.SIGTERM, lambda *_: None)
    asyncio.run(server.serve())
    if not server.started:
        # The lifespan failed after the checks passed (uvicorn logged why).
        # Exit 3 is uvicorn's own code for a failed start-up.
        raise typer.Exit(3)


def _prepare(
    archive: Path | None,
    http_port: int | None,
    opcua_port: int | None,
    data_dir: Path | None,
    env_file: Path | None,
    dev: bool,
    tls_certfile: Path | None = None,
    tls_keyfile: Path | None = None,
    discard_state: bool = False,
    stop_port: int | None = None,
) -> uvicorn.Server:
    """Settings, secrets, data directory, ports and archive, cheapest first; a uvicorn server ready to run.

    Each check raises a StartupError that says what to fix, before anything has started.
    """
    import uvicorn

    from policy_store import ArchiveError
    from service import startup
    from service.app import archive_path, create_app, load_planned, new_store, restore_plan

    given: dict[str, Any] = {
        "archive": archive,
        "http_port": http_port,
        "opcua_port": opcua_port,
        "stop_port": stop_port,
        "data_dir": data_dir,
        "tls_certfile": tls_certfile,
        "tls_keyfile": tls_keyfile,
    }
    overrides = {k: v for k, v in given.items() if v is not None}
    if dev:
        overrides["dev"] = True
    if discard_state:
        overrides["restore_state"] = False
    settings = startup.load_settings(overrides, env_file)
    startup.check_secrets(settings)
    startup.check_data_dir(settings.data_dir, overrides)
    startup.check_tls(settings, overrides)
    startup.check_ports(settings)
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # asyncua logs every session and subscription at INFO; keep it to warnings.
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    store = new_store(settings)
    path = archive_path(settings)
    plan = restore_plan(settings)
    if plan.saved is not None and plan.archive != path and "archive" in overrides:
        logging.getLogger(__name__).warning(
            "--archive %s not loaded: restoring the saved archive %s (serve --discard-state starts from --archive)",
            path,
            plan.archive,
        )
    try:
        # The saved archive, or the configured one if it is gone or refused (the plan notes the loss).
        load_planned(store, plan, path)
    except ArchiveError as exc:  # the configured archive is bad: there is nothing to fall back to
        raise startup.archive_error(path, exc, overrides) from exc
    config = uvicorn.Config(
        create_app(settings, store, plan),
        host=settings.http_host,
        port=settings.http_port,
        log_level="info",
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=5,
        ssl_certfile=str(settings.tls_certfile) if settings.tls_certfile else None,
        ssl_keyfile=str(settings.tls_keyfile) if settings.tls_keyfile else None,
    )
    from service.server import BrakingServer

    return BrakingServer(config)


def latency(
    url: Annotated[str | None, typer.Option(help="a running service; default: start one (--dev) here")] = None,
    opcua: Annotated[str | None, typer.Option(help="its OPC UA endpoint [default: HOST:4840]")] = None,
    duration: Annotated[float, typer.Option(help="measured seconds")] = 60.0,
    warmup: Annotated[float, typer.Option(help="seconds of the same load before measuring")] = 10.0,
    rate: Annotated[float, typer.Option(help="open-loop REST requests per second")] = 20.0,
    subscribers: Annotated[int, typer.Option(help="OPC UA subscribers")] = 5,
    switch_every: Annotated[float, typer.Option(help="seconds between priority changes, per interface")] = 1.0,
    api_key: Annotated[str, typer.Option(envvar="APO_BENCH_API_KEY", help="operator API key")] = "dev-operator",
    opcua_user: Annotated[str | None, typer.Option(help="OPC UA operator (Basic256Sha256); none: anonymous")] = None,
    opcua_password: Annotated[str | None, typer.Option(envvar="APO_BENCH_OPCUA_PASSWORD")] = None,
    opcua_cert: Annotated[
        Path | None, typer.Option(help="client pair from `apo-morl certs client`, trusted by the service")
    ] = None,
    archive: Annotated[Path | None, typer.Option(help="archive to time and to serve locally")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write raw percentiles here")] = None,
) -> None:
    """Latency of inference, ticks, switches and REST under load, beside the article's claims."""
    from service.bench import BenchConfig, format_table, run, write_json

    # asyncua warns about every revised subscription value; the table reports what matters.
    logging.getLogger("asyncua").setLevel(logging.ERROR)

    cfg = BenchConfig(
        url=url,
        opcua=opcua,
        duration=duration,
        warmup=warmup,
        rate=rate,
        subscribers=subscribers,
        switch_every=switch_every,
        api_key=api_key,
        opcua_user=opcua_user,
        opcua_password=opcua_password,
        opcua_cert=opcua_cert,
        archive=archive,
    )
    typer.echo(
        f"warm-up {warmup:g} s, then {duration:g} s at {rate:g} REST req/s with {subscribers} OPC UA "
        f"subscribers and a priority change every {switch_every:g} s per interface ...",
        err=True,
    )
    try:
        result = asyncio.run(run(cfg))
    except (RuntimeError, OSError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(format_table(result))
    if json_out is not None:
        write_json(result, json_out)
        typer.echo(f"raw results: {json_out}", err=True)


def stress(
    seconds: Annotated[float, typer.Option(help="length of each load phase, s")] = 30.0,
    archive: Annotated[Path | None, typer.Option(help="archive to serve (default: the embedded one)")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the raw figures here")] = None,
) -> None:
    """Hostile and busy clients against a local service, phase by phase, with e-stops throughout."""
    from service.stress import main

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    try:
        main(seconds, archive, json_out)
    except (RuntimeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


def soak(
    minutes: Annotated[float, typer.Option(help="length of the run, min")] = 30.0,
    archive: Annotated[Path | None, typer.Option(help="archive to serve (default: the embedded one)")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the raw figures here")] = None,
) -> None:
    """A long run of REST pollers and OPC UA clients that subscribe and drop: memory and deadlines."""
    from service.soak import main

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    try:
        main(minutes, archive, json_out)
    except (RuntimeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


def audit_verify(
    data_dir: Annotated[
        Path, typer.Option(envvar="APO_DATA_DIR", help="the service's data directory (holds audit.db)")
    ] = Path("data"),
) -> None:
    """Check the audit log's hash chain: OK with the row count, or the first bad row and exit 1."""
    import sqlite3

    from service.audit import verify

    path = data_dir / "audit.db"
    if not path.is_file():
        typer.echo(f"error: no audit log at {path}", err=True)
        typer.echo("hint: pass the service's --data-dir (APO_DATA_DIR)", err=True)
        raise typer.Exit(2)
    try:
        result = verify(path)
    except sqlite3.Error as exc:
        typer.echo(f"error: {path} is not a readable audit log: {exc}", err=True)
        raise typer.Exit(1) from exc
    if result.ok:
        typer.echo(f"OK: {result.rows} rows, chain intact; head {result.head}")
        return
    typer.echo(f"FAILED at row {result.bad_id}: {result.problem}")
    typer.echo(f"the {result.rows} rows before it chain correctly (head {result.head})")
    raise typer.Exit(1)
