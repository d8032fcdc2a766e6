"""The interface process's handle on the control core: start it, command it, read its reports.

The core is a plain child process (`python -m service.core CMD_FD REPORT_FD`, its config
pickled on stdin), not a multiprocessing one: the two pipe ends it needs are passed to it
explicitly (`pass_fds`) and nothing else is, and no resource-tracker process is started.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import pickle
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from policy_store.errors import ArchiveError, rebuild
from service.channel import ChannelClosedError, Reader, Writer, pipe
from service.core import CoreConfig, Load, Loaded, Quit, Ready, Report

log = logging.getLogger(__name__)

START_TIMEOUT = 60.0  # s: importing MuJoCo and ONNX Runtime and loading the archive, on a busy box
LOAD_TIMEOUT = 60.0  # s for the core to load an archive (its sessions: the ONNX checks the interface leaves to it)
EXIT_TIMEOUT = 5.0  # s for the core to exit after Quit before it is killed


class CoreError(Exception):
    """The control core failed to start, to load an archive, or has died."""


class CoreRefusedError(CoreError):
    """The core could not load an archive: `error` is the ArchiveError it met (same class and message)."""

    def __init__(self, message: str, error: ArchiveError) -> None:
        super().__init__(message)
        self.error = error


def _refusal(reply: Loaded, what: str) -> CoreError:
    if reply.kind is not None and reply.reason is not None:
        error = rebuild(reply.kind, reply.reason, reply.file)
        return CoreRefusedError(f"{what}: {error}", error)
    return CoreError(f"{what}: {reply.error}")


#: Where `service` is importable from: the child imports the same code as this process.
_ROOT = Path(__file__).resolve().parent.parent


def child_env() -> dict[str, str]:
    """This process's environment, with this code first on the child's PYTHONPATH."""
    path = os.pathsep.join(filter(None, [str(_ROOT), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path}


def spawn_child(module: str) -> tuple[subprocess.Popen[bytes], int, int]:
    """`python -m module CMD_FD REPORT_FD`, a plain child (fork+exec, never a fork of this threaded
    process) that gets exactly its two pipe ends; returns it with our command-write and
    report-read ends. Its config goes on its stdin."""
    cmd_r, cmd_w = pipe()
    rep_r, rep_w = pipe()
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", module, str(cmd_r), str(rep_w)],
            stdin=subprocess.PIPE,
            pass_fds=(cmd_r, rep_w),
            env=child_env(),
        )
    except BaseException:
        for fd in (cmd_w, rep_r):
            os.close(fd)
        raise
    finally:
        os.close(cmd_r)  # our copies: the child's end closing must read as EOF here
        os.close(rep_w)
    return process, cmd_w, rep_r


class CoreProcess:
    """Starts `python -m service.core` and carries commands to it and reports back.

    `on_report` runs on the event loop for every tick the core reports. `send` writes one
    command frame (atomic: commands are small), so it is safe from a signal handler.
    """

    def __init__(self, config: CoreConfig, on_report: Callable[[Report], None], on_lost: Callable[[], None]) -> None:
        self.config = config
        self.on_report = on_report
        self.on_lost = on_lost
        self.process: subprocess.Popen[bytes] | None = None
        self.ready: Ready | None = None
        self._commands: Writer | None = None
        self._reports: Reader | None = None
        self._ready: asyncio.Future[Ready] | None = None
        self._loads: dict[str, list[asyncio.Future[Loaded]]] = {}
        self._quitting = False
        self.lost = False

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None and not self.lost

    @property
    def exitcode(self) -> int | None:
        """The core's exit status once reaped (-N: killed by signal N), else None."""
        return self.process.poll() if self.process is not None else None

    def wait(self, timeout: float) -> int | None:
        """Reap the core, waiting up to `timeout` s; its exit status, None if it still runs."""
        if self.process is None:
            return None
        with contextlib.suppress(subprocess.TimeoutExpired):
            return self.process.wait(timeout)
        return None

    async def start(self) -> Ready:
        loop = asyncio.get_running_loop()
        process, cmd_w, rep_r = spawn_child("service.core")
        assert process.stdin is not None
        # A few kB: the pipe holds it whether the core reads yet or not. An OSError: it died before
        # reading it, and its reports pipe closing says so below.
        with contextlib.suppress(OSError):
            self._send_config(process.stdin)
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
            raise _refusal(reply, f"the control core could not load {path}")
        return reply.archive

    def _send_config(self, stdin: Any) -> None:
        with stdin:
            stdin.write(pickle.dumps(self.config, protocol=pickle.HIGHEST_PROTOCOL))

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
                    self._ready.set_exception(_refusal(m, "the control core failed to start"))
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
            code = self.exitcode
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
        await asyncio.to_thread(self.wait, EXIT_TIMEOUT)
        if process.poll() is None:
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
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.wait(EXIT_TIMEOUT)
