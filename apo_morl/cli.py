"""`apo-morl`: one command line with a group of subcommands per package.

Each package's commands import their heavy dependencies only when they run, so
`apo-morl serve` never imports the trainer (or torch) and `apo-morl sim` never
imports the service.
"""

from __future__ import annotations

import typer

from policy_store import cli as store_cli
from service import cli as service_cli
from service import security_cli
from sim_client.cli import app as sim_app
from training import cli as training_cli

app = typer.Typer(
    name="apo-morl",
    help="Adaptive multi-objective control of a UR5 sorting cell.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(sim_app, name="sim", help="Run, benchmark and render the simulated cell.")
app.command("train")(training_cli.train)
app.command("certify")(training_cli.certify)
app.command("export")(training_cli.export)
app.command("compare")(training_cli.compare)
app.command("assess")(training_cli.assess)
app.command("serve")(service_cli.serve)

bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print numbers.")
bench_app.command("store")(store_cli.store)
bench_app.command("latency")(service_cli.latency)
bench_app.command("stress")(service_cli.stress)
bench_app.command("soak")(service_cli.soak)
app.add_typer(bench_app, name="bench")
app.add_typer(security_cli.certs, name="certs")
app.add_typer(security_cli.keys, name="keys")

audit_app = typer.Typer(no_args_is_help=True, help="The service's audit log.")
audit_app.command("verify")(service_cli.audit_verify)
app.add_typer(audit_app, name="audit")


def main() -> None:
    """Console entry point."""
    import sys

    # No MUJOCO_LOG.TXT in the user's working directory. Not for `serve`: its process does not
    # import MuJoCo at all (docs/service.md), its control core and renderer install the hook.
    if sys.argv[1:2] != ["serve"]:
        from sim_client.mjlog import route_warnings_to_logging

        route_warnings_to_logging()
    app()
