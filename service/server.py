"""The HTTP server: uvicorn, except that a stop signal brakes the arm before anything else."""

from __future__ import annotations

import signal
from types import FrameType

import uvicorn


class BrakingServer(uvicorn.Server):
    """uvicorn, except that SIGTERM/SIGINT brake the arm at the next tick.

    uvicorn's graceful shutdown waits for open requests (up to
    `timeout_graceful_shutdown`, 5 s) before the lifespan's shutdown runs: with one
    request in flight the arm kept moving for 4.8 s (93 ticks). The brake must not
    wait for HTTP clients; the rest of the shutdown may.
    """

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        state = getattr(self.config.app, "state", None)  # the FastAPI app (service.app.create_app)
        runtime = getattr(state, "runtime", None)
        if runtime is not None:
            runtime.brake_now(signal.Signals(sig).name)
        super().handle_exit(sig, frame)
