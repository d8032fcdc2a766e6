"""`apo-morl certs` (the OPC UA trust list, client certificates) and `apo-morl keys` (API keys)."""

from __future__ import annotations

import socket
import sys
from pathlib import Path
from typing import Annotated

import typer

DataDir = Annotated[Path, typer.Option(envvar="APO_DATA_DIR", help="the service's data directory (pki/ lives there)")]

certs = typer.Typer(no_args_is_help=True, help="OPC UA client certificates: the trust list and new client pairs.")
keys = typer.Typer(no_args_is_help=True, help="API keys: new random keys and their sha256 form for the settings.")


@certs.command("list")
def list_certs(data_dir: DataDir = Path("data")) -> None:
    """Trusted and rejected client certificates: status, thumbprint, expiry, application URI, subject."""
    from service.opcua_security import TrustList

    rows = TrustList(data_dir / "pki").listing()
    if not rows:
        typer.echo(f"no client certificates in {data_dir / 'pki'} (trusted/ and rejected/ are empty)", err=True)
    for c in rows:
        typer.echo(f"{c.status:<8}  {c.thumbprint}  {c.not_after:%Y-%m-%d}  {c.uri or '-'}  {c.subject}")


@certs.command("promote")
def promote(
    what: Annotated[str, typer.Argument(help="a certificate file, or the thumbprint (8+ digits) of a rejected one")],
    data_dir: DataDir = Path("data"),
) -> None:
    """Trust a client certificate: from rejected/ by thumbprint, or any DER/PEM file. Takes effect at once."""
    from service.opcua_security import TrustList

    try:
        info = TrustList(data_dir / "pki").promote(what)
    except (OSError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"trusted {info.thumbprint}  {info.uri or '-'}  {info.subject}  (until {info.not_after:%Y-%m-%d})")


@certs.command("client")
def client(
    uri: Annotated[str, typer.Option(help="the client's application URI, e.g. urn:example:scada-client")],
    out: Annotated[Path, typer.Option(help="directory for cert.der and key.pem (0600)")],
    hostname: Annotated[str | None, typer.Option(help="DNS name in the certificate [default: this host]")] = None,
    days: Annotated[int, typer.Option(min=1, help="validity")] = 365,
) -> None:
    """A self-signed client application certificate and key for URI; promote it on the server to use it."""
    from service.opcua_security import make_client_certificate, thumbprint

    cert, key = make_client_certificate(uri, out, hostname or socket.gethostname(), days)
    typer.echo(f"{cert}\n{key}")
    typer.echo(
        f"thumbprint {thumbprint(cert.read_bytes())}; on the server: apo-morl certs promote {cert.name} "
        "(or after a first refused connection: apo-morl certs list, then promote its thumbprint)",
        err=True,
    )


@keys.command("new")
def new() -> None:
    """Print a random 256-bit key (and, on stderr, its sha256 form for the settings)."""
    from service.credentials import hashed_form, new_key

    key = new_key()
    typer.echo(key)
    typer.echo(f"settings form: {hashed_form(key)}", err=True)


@keys.command("hash")
def hash_key(
    key: Annotated[str | None, typer.Argument(help="the key; default: read one line from stdin")] = None,
) -> None:
    """Print the sha256:<hex> form of a key, to put in APO_API_KEY_* instead of the key itself."""
    from service.credentials import hashed_form, key_problem

    value = key if key is not None else sys.stdin.readline().strip()
    if (why := key_problem(value)) is not None:
        typer.echo(f"error: the key {why}; make one with `apo-morl keys new`", err=True)
        raise typer.Exit(1)
    typer.echo(hashed_form(value))
