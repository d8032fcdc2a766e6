"""`apo-morl`: one command line with a group of subcommands per package.

Each group is imported lazily from its own package, so `apo-morl serve` never
imports the trainer (or torch) and `apo-morl sim` never imports the service.
"""

from __future__ import annotations

import typer
from typer.core import TyperGroup

from sim_client.cli import app as sim_app

app = typer.Typer(
    name="apo-morl",
    help="Adaptive multi-objective control of a UR5 sorting cell.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(sim_app, name="sim", help="Run, benchmark and render the simulated cell.")


def main() -> None:
    """Console entry point."""
    app()


__all__ = ["TyperGroup", "app", "main"]
