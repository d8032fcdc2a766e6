"""The interface process's handle on the control core: spawn it, command it, read its reports."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing as mp
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from service.channel import ChannelClosedError, Reader, Writer, pipe
from service.core import CoreConfig, Load, Loaded, Quit, Ready, Report, main

log = logging.getLogger(__name__)

START_TIMEOUT = 60.0  # s: importing MuJoCo and ONNX Runtime and loading the archive, on a busy box
LOAD_TIMEOUT = 60.0  # s for the core to load an archive the interface process already validated
EXIT_TIMEOUT = 5.0  # s for the core to exit after Quit before it is killed


class CoreError(Exception):
    """The control core failed to start, to load an archive, or has died."""


class CoreProcess:
    """Spawns `service.core.main` and carries commands to it and reports back.

    `on_report` runs on the event loop for every tick the core reports. `send` writes one
    command frame (atomic: commands are small), so it is safe from a signal handler.
    """

    def __init__(self, config: CoreConfig, on_report: Callable[[Report], None], on_lost: Callable[[], None]) -> None:
        self.config = config
        self.on_report = on_report
        self.on_lost = on_lost
        self.process: mp.process.BaseProcess | None = None
        self.ready: Ready | None = None
        self._commands: Writer | None = None
        self._reports: Reader | None = None
        self._ready: asyncio.Future[Ready] | None = None
        self._loads: dict[str, list[asyncio.Future[Loaded]]] = {}
        self._quitting = False
        self.lost = False

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive() and not self.lost

    async def start(self) -> Ready:
        loop = asyncio.get_running_loop()
        cmd_r, cmd_w = pipe()
        rep_r, rep_w = pipe()
        # The child's two ends travel as Connections: multiprocessing passes their fds to the
        # spawned process (spawn, since forking a process with running threads is unsafe).
        child_cmd, child_rep = Connection(cmd_r, writable=False), Connection(rep_w, readable=False)
        ctx = mp.get_context("spawn")
        process = ctx.Process(target=main, args=(self.config, child_cmd, child_rep), name="apo-morl-core")
        process.start()
        child_cmd.close()  # our copies: the core's end closing must read as EOF here
        child_rep.close()
        self.process = process
        self._commands = Writer(cmd_w)
        self._reports = Reader(rep_r)
        self._ready = loop.create_future()
        loop.add_reader(rep_r, self._readable)
        try:
            self.ready = await asyncio.wait_for(asyncio.shield(self._ready), START_TIMEOUT)
        except TimeoutError as exc:
            self.kill()
            raise CoreError(f"the control core did not start within {START_TIMEOUT:g} s") from exc
        return self.ready

    def send(self, command: Any) -> None:
        """One command to the core; CoreError if it has gone."""
        if self._commands is None:
            return  # not started yet: the start config carries the state
        try:
            self._commands.send(command)
        except ChannelClosedError as exc:
            raise CoreError(f"the control core has gone: {exc}") from exc

    async def load(self, path: str) -> str:
        """Have the core load (or find) the archive at `path`; its archive id, or CoreError."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Loaded] = loop.create_future()
        self._loads.setdefault(path, []).append(fut)
        self.send(Load(path))
        try:
            reply = await asyncio.wait_for(fut, LOAD_TIMEOUT)
        except TimeoutError as exc:
            raise CoreError(f"the control core did not load {path} within {LOAD_TIMEOUT:g} s") from exc
        if reply.archive is None:
            raise CoreError(f"the control core could not load {path}: {reply.error}")
        return reply.archive

    def _readable(self) -> None:
        assert self._reports is not None
        try:
            messages = self._reports.read()
        except Exception:  # pragma: no cover - a corrupt frame is a bug: say so, keep reading
            log.exception("control core: unreadable report")
            return
        for m in messages:
            if isinstance(m, Report):
                self.on_report(m)
            elif isinstance(m, Ready):
                if self._ready is not None and not self._ready.done():
                    self._ready.set_result(m)
            elif isinstance(m, Loaded):
                if self._ready is not None and not self._ready.done() and m.archive is None:
                    self._ready.set_exception(CoreError(f"the control core failed to start: {m.error}"))
                for fut in self._loads.pop(m.path, []):
                    if not fut.done():
                        fut.set_result(m)
        if self._reports.closed:
            self._closed()

    def _closed(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._reports is not None
        loop.remove_reader(self._reports.fd)
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(CoreError("the control core exited during start-up (its log says why)"))
        for futs in self._loads.values():
            for fut in futs:
                if not fut.done():
                    fut.set_exception(CoreError("the control core has gone"))
        self._loads.clear()
        if not self._quitting:
            self.lost = True
            code = self.process.exitcode if self.process is not None else None
            log.critical("control core exited unexpectedly (exit code %s): the cell is not controlled", code)
            self.on_lost()

    async def stop(self) -> None:
        """Quit the core (after the caller has braked the arm) and reap it."""
        if self.process is None:
            return
        self._quitting = True
        with contextlib.suppress(CoreError):
            self.send(Quit())
        process = self.process
        await asyncio.to_thread(process.join, EXIT_TIMEOUT)
        if process.is_alive():
            log.error("control core did not exit within %g s; killing it", EXIT_TIMEOUT)
            self.kill()
        if self._reports is not None:
            with contextlib.suppress(Exception):
                self._readable()  # the last reports
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._reports.fd)
            with contextlib.suppress(OSError):
                self._reports.close()
        if self._commands is not None:
            with contextlib.suppress(OSError):
                self._commands.close()
            self._commands = None

    def kill(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.kill()
            self.process.join(EXIT_TIMEOUT)
