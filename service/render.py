"""The cell view: the latest tick's state rendered to JPEG off the control path, only while someone watches.

The control thread leaves an immutable copy of the state after each tick
(`Runtime.render_state`). A relay thread here hands that copy to a render
*process*, which builds its own model from the cell's config (the interface
process holds no MuJoCo model, nor MuJoCo), keeps its MjData and EGL/OSMesa
context, runs mj_forward, draws and JPEG-encodes, and sends the bytes back.
It is a plain child (`python -m service.render CMD_FD REPLY_FD`, the config
pickled on stdin), talking over two pipes (service/channel.py): no
multiprocessing, so no resource-tracker process either.

Why a process and not just a thread: on a busy two-core box, a render thread
either competes with the control thread for the CPU (normal priority) or, at low
priority, gets preempted while holding the GIL, and the control loop then waits
for it (priority inversion); both cost deadlines (docs/operator-page.md has the
numbers). A process has its own GIL and runs at SCHED_IDLE, so it only ever gets
CPU time that nothing else wants. The relay thread does almost nothing: it sends
three small arrays, waits on a pipe and publishes the frame.

Rendering starts on the first `want()` and pauses `idle_after` seconds after the
last one, so a service nobody watches pays nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from prometheus_client import Counter, Gauge, Histogram

from service.channel import ChannelClosedError, Reader, Writer

if TYPE_CHECKING:  # the render process imports this module: keep it free of the service's heavy imports
    import mujoco

    from service.runtime import Runtime
    from sim_client.config import CellConfig

log = logging.getLogger(__name__)

#: Per-frame cost of the cell view lives in the 5 ms - 500 ms range on a software rasteriser.
RENDER_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0)
START_TIMEOUT = 60.0  # s for the render process to import MuJoCo and make its GL context
FRAME_TIMEOUT = 10.0  # s for one frame before the render process counts as wedged
RETRY_FIRST, RETRY_MAX = 5.0, 60.0  # s between attempts to bring a failed render process back


@dataclass(frozen=True)
class Frame:
    """One encoded picture of the cell."""

    seq: int
    sim_time: float  # simulated time of the tick it shows
    jpeg: bytes
    made_at: float  # time.monotonic() when it was ready
    render_s: float  # in the render process: mj_forward + draw + read-back + JPEG encode


@dataclass(frozen=True)
class RenderStats:
    """What the page and /metrics show about the renderer."""

    active: bool
    target_fps: float
    fps: float  # achieved, over the last two seconds
    render_ms_p50: float
    render_ms_p95: float
    frames: int
    width: int
    height: int
    error: str | None


class RenderError(RuntimeError):
    """The render process failed or went quiet."""


class CellRenderService:
    """Renders `runtime.render_state` at up to `fps` frames per second, off the control path."""

    def __init__(
        self,
        runtime: Runtime,
        fps: float = 8.0,
        width: int = 640,
        height: int = 480,
        quality: int = 80,
        idle_after: float = 3.0,
    ) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.runtime = runtime
        self.fps = fps
        self.width, self.height, self.quality = width, height, quality
        self.idle_after = idle_after
        self.latest: Frame | None = None
        self.error: str | None = None
        self._listeners: list[Callable[[Frame], None]] = []
        self._thread: threading.Thread | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: tuple[Writer, Reader] | None = None  # (commands, replies)
        self._replies: deque[Any] = deque()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._wanted_at = -1e9
        self._active = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._frame_event = asyncio.Event()  # set (and replaced) on the event loop after each frame
        self._frame_times: deque[float] = deque(maxlen=64)
        self._render_times: deque[float] = deque(maxlen=64)
        self._frames = 0
        r = runtime.metrics.registry
        self._m_seconds = Histogram(
            "apo_render_seconds", "cell view: one frame (forward, draw, JPEG)", buckets=RENDER_BUCKETS, registry=r
        )
        self._m_frames = Counter("apo_render_frames_total", "cell view frames rendered", registry=r)
        self._m_fps = Gauge("apo_render_fps", "cell view frames per second, last 2 s", registry=r)
        self._m_fps.set_function(lambda: self.stats().fps)
        self._m_active = Gauge("apo_render_active", "1 while someone watches the cell view", registry=r)

    # --- lifecycle (event loop) ------------------------------------------------------
    def start(self) -> None:
        """Start the relay thread; call on the event loop that listeners should run on."""
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._run, name="cell-render", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():  # a wedged render process must not hold up SIGTERM
                log.warning("cell renderer did not stop within %.1f s", timeout)
        self._close_process()
        self._m_active.set(0)

    def want(self) -> None:
        """Someone watches: keep rendering for the next `idle_after` seconds. Cheap, call often."""
        self._wanted_at = time.monotonic()
        if not self._active:
            self._wake.set()

    def add_listener(self, callback: Callable[[Frame], None]) -> None:
        """`callback(frame)` runs on the event loop after each new frame."""
        self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[Frame], None]) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(callback)

    async def next_frame(self, after: int, timeout: float) -> Frame | None:
        """A fresh frame with seq > `after`, waiting up to `timeout` s for one; None if there is none."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            frame = self.latest
            if frame is not None and frame.seq > after and time.monotonic() - frame.made_at < max(1.0, 2.0 / self.fps):
                return frame
            remaining = deadline - loop.time()
            if self.error is not None or remaining <= 0:
                return None
            try:
                await asyncio.wait_for(self._frame_event.wait(), remaining)
            except TimeoutError:
                return None

    def stats(self) -> RenderStats:
        now = time.monotonic()
        recent = [t for t in self._frame_times if now - t <= 2.0]
        fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        times = np.asarray(self._render_times, dtype=np.float64) * 1000.0
        return RenderStats(
            active=self._active,
            target_fps=self.fps,
            fps=fps,
            render_ms_p50=float(np.percentile(times, 50)) if times.size else 0.0,
            render_ms_p95=float(np.percentile(times, 95)) if times.size else 0.0,
            frames=self._frames,
            width=self.width,
            height=self.height,
            error=self.error,
        )

    # --- the relay thread --------------------------------------------------------------
    def _run(self) -> None:
        backoff = RETRY_FIRST
        while not self._stop.is_set():
            if time.monotonic() - self._wanted_at > self.idle_after:
                self._set_active(False)
                self._wake.wait(1.0)
                self._wake.clear()
                continue
            try:
                if self._conn is None:
                    self._open()
                self._set_active(True)
                due = time.monotonic() + 1.0 / self.fps
                self._frame()
                self.error, backoff = None, RETRY_FIRST
                self._stop.wait(max(0.0, due - time.monotonic()))
            except (RenderError, EOFError, OSError) as exc:
                # No GL, or the render process died: the service runs on without a cell view, and retries.
                log.error("cell view unavailable (retry in %.0f s): %s", backoff, exc)
                self.error = f"cell view unavailable: {exc}"
                self._close_process()
                self._set_active(False)
                self._call_on_loop(None)
                self._stop.wait(backoff)
                backoff = min(2 * backoff, RETRY_MAX)
        self._set_active(False)

    def _open(self) -> None:
        """Start the render process (fork+exec: never a fork of this threaded process running on).

        It gets its two pipe ends and nothing else; when the service exits, its command pipe
        reads EOF and it ends.
        """
        from service.core_client import spawn_child

        process, cmd_w, rep_r = spawn_child("service.render")
        # Idle priority from the start: importing MuJoCo and compiling shaders is a CPU burst too.
        # (The process is single-threaded until then; its threads inherit the policy.)
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setscheduler(process.pid, os.SCHED_IDLE, os.sched_param(0))
        self._process, self._conn = process, (Writer(cmd_w), Reader(rep_r))
        self._replies.clear()
        assert process.stdin is not None
        with contextlib.suppress(OSError), process.stdin as stdin:  # OSError: it died; _recv says so
            stdin.write(pickle.dumps((self.runtime.cell_config, self.width, self.height, self.quality)))
        reply = self._recv(START_TIMEOUT)
        if reply[0] != "ready":
            raise RenderError(f"render process failed to start: {reply[1]}")
        log.info("cell renderer: pid %d, %dx%d at up to %g fps", process.pid, self.width, self.height, self.fps)

    def _recv(self, timeout: float) -> tuple[str, Any, float]:
        """The next reply, polling in slices so that stop() is never kept waiting."""
        assert self._conn is not None
        replies = self._conn[1]
        deadline = time.monotonic() + timeout
        while not self._replies:
            if self._stop.is_set():
                raise RenderError("stopping")
            if time.monotonic() > deadline:
                raise RenderError(f"no answer from the render process within {timeout:g} s")
            select.select([replies.fd], [], [], 0.25)
            self._replies.extend(replies.read())
            if replies.closed and not self._replies:
                raise EOFError("the render process exited")
        reply: tuple[str, Any, float] = self._replies.popleft()
        return reply

    def _frame(self) -> None:
        assert self._conn is not None
        state = self.runtime.render_state  # immutable; replaced (not mutated) by the control thread
        if state is None:  # the core has not reported yet
            self._stop.wait(0.1)
            return
        try:
            self._conn[0].send((state.qpos, state.mocap_pos, state.mocap_quat))
        except ChannelClosedError as exc:
            raise EOFError(f"the render process exited: {exc}") from None
        kind, payload, elapsed = self._recv(FRAME_TIMEOUT)
        if kind != "frame":
            raise RenderError(str(payload))
        self._frames += 1
        frame = Frame(self._frames, state.time, payload, time.monotonic(), elapsed)
        self.latest = frame
        self._frame_times.append(frame.made_at)
        self._render_times.append(elapsed)
        self._m_seconds.observe(elapsed)
        self._m_frames.inc()
        self._call_on_loop(frame)

    def _close_process(self) -> None:
        if self._conn is not None:
            commands, replies = self._conn
            with contextlib.suppress(ChannelClosedError):
                commands.send(None)
            for end in (commands, replies):
                with contextlib.suppress(OSError):
                    end.close()
            self._conn = None
        if self._process is not None:
            try:
                self._process.wait(2.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self._process.wait(2.0)
            self._process = None

    def _call_on_loop(self, frame: Frame | None) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self._notify, frame)

    def _notify(self, frame: Frame | None) -> None:
        """On the event loop: wake `next_frame` waiters and run the listeners (None: the renderer failed)."""
        event, self._frame_event = self._frame_event, asyncio.Event()
        event.set()
        if frame is None:
            return
        for callback in list(self._listeners):
            try:
                callback(frame)
            except Exception:  # pragma: no cover - a listener must not stop the others
                log.exception("frame listener failed")

    def _set_active(self, active: bool) -> None:
        if active != self._active:
            self._active = active
            self._m_active.set(1 if active else 0)
            log.info("cell renderer %s", "started: someone is watching" if active else "idle: nobody watching")


# --- the render process ------------------------------------------------------------------
def render_process(commands: Reader, out: Writer, config: CellConfig, width: int, height: int, quality: int) -> None:
    """Loop: receive (qpos, mocap_pos, mocap_quat), answer ("frame", jpeg, seconds); None or EOF ends it."""
    # The service decides when this process ends (None, or EOF when the service is gone), not a
    # SIGTERM/SIGINT sent to the whole process group.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        # The whole process, and the rasteriser threads it starts, only run when a CPU is otherwise idle.
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux
        os.nice(19)
    try:
        draw = _Drawer(config, width, height, quality)
    except Exception as exc:
        out.send(("error", f"{type(exc).__name__}: {exc}", 0.0))
        return
    out.send(("ready", None, 0.0))
    pending: deque[Any] = deque()
    while True:
        while not pending:
            select.select([commands.fd], [], [])
            pending.extend(commands.read())
            if commands.closed and not pending:
                return  # the service is gone
        msg = pending.popleft()
        if msg is None:
            draw.close()
            return
        t0 = time.perf_counter()
        try:
            jpeg = draw(*msg)
        except Exception as exc:
            out.send(("error", f"{type(exc).__name__}: {exc}", 0.0))
            return
        out.send(("frame", jpeg, time.perf_counter() - t0))


def _main(command_fd: int, reply_fd: int) -> None:
    """`python -m service.render CMD_FD REPLY_FD`; (cell config, width, height, quality) pickled on stdin."""
    config, width, height, quality = pickle.load(sys.stdin.buffer)
    with contextlib.suppress(ChannelClosedError):  # the service went first
        render_process(Reader(command_fd), Writer(reply_fd), config, width, height, quality)


class _Drawer:
    """Model, data and GL context of the render process."""

    def __init__(self, config: CellConfig, width: int, height: int, quality: int) -> None:
        import mujoco

        from sim_client.cell import build_model
        from sim_client.mjlog import route_warnings_to_logging
        from sim_client.render import CellRenderer

        route_warnings_to_logging()

        model: mujoco.MjModel = build_model(config)
        # Multisampling, shadows and reflections cost ~8x on Mesa's software rasteriser.
        model.vis.quality.offsamples = 0
        self.model, self.data, self.quality = model, mujoco.MjData(model), quality
        self.renderer = CellRenderer(model, width, height)
        flags = self.renderer.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def __call__(self, qpos: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray) -> bytes:
        import mujoco
        from PIL import Image

        d = self.data
        d.qpos[:] = qpos
        d.mocap_pos[:] = mocap_pos
        d.mocap_quat[:] = mocap_quat
        mujoco.mj_forward(self.model, d)
        buf = io.BytesIO()
        Image.fromarray(self.renderer.render(d)).save(buf, format="JPEG", quality=self.quality)
        return buf.getvalue()

    def close(self) -> None:
        self.renderer.close()


if __name__ == "__main__":
    _main(int(sys.argv[1]), int(sys.argv[2]))
