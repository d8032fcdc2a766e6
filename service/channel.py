"""Length-prefixed pickled frames over a pipe: the channel between the control core and the interfaces.

Two one-way pipes, one per direction, each with one writer. Commands to the core are
small (well under PIPE_BUF), so each is one atomic write even when a signal handler
writes a brake between two other commands. Reports from the core are larger, so the
core never writes one that the pipe has no room for (`try_send`): a stalled reader
costs it a report, never a deadline.
"""

from __future__ import annotations

import array
import contextlib
import fcntl
import os
import pickle
import struct
import termios
from typing import Any

HEADER = struct.Struct("<I")
F_SETPIPE_SZ = 1031  # Linux fcntl commands (not in the fcntl module before 3.10 on every build)
F_GETPIPE_SZ = 1032
PIPE_SIZE = 1 << 20  # 1 MiB: about 20 s of reports at 20 Hz, the default /proc/sys/fs/pipe-max-size
ATOMIC = 4096  # PIPE_BUF on Linux: a write up to this size never interleaves with another


class ChannelClosedError(Exception):
    """The other end has gone (its process exited)."""


def encode(message: Any) -> bytes:
    body = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return HEADER.pack(len(body)) + body


def pipe() -> tuple[int, int]:
    """A pipe (read fd, write fd) with room for PIPE_SIZE bytes where the host allows it."""
    r, w = os.pipe()
    with contextlib.suppress(OSError):  # above pipe-max-size unprivileged: keep the default 64 KiB
        fcntl.fcntl(w, F_SETPIPE_SZ, PIPE_SIZE)
    return r, w


class Writer:
    """The writing end of a pipe."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.capacity = fcntl.fcntl(fd, F_GETPIPE_SZ)

    def queued(self) -> int:
        """Bytes written and not yet read."""
        n = array.array("i", [0])
        fcntl.ioctl(self.fd, termios.FIONREAD, n)
        return n[0]

    def send(self, message: Any) -> None:
        """Write one frame, waiting for room (commands: small, and the core reads every tick)."""
        self._write(encode(message))

    def try_send(self, message: Any) -> bool:
        """Write one frame only if the pipe has room for all of it now; False when it was dropped.

        The one writer checks the room, so it can only grow before the write: the write
        never waits on the reader.
        """
        data = encode(message)
        if self.queued() + len(data) > self.capacity:
            return False
        self._write(data)
        return True

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self.fd, view) :]
        except (BrokenPipeError, OSError) as exc:
            raise ChannelClosedError(str(exc)) from exc

    def close(self) -> None:
        os.close(self.fd)


class Reader:
    """The reading end of a pipe, non-blocking: `read()` returns the whole frames that have arrived."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        self._buf = bytearray()
        self.closed = False

    def read(self) -> list[Any]:
        """Every complete frame available now (none if nothing came); `closed` once the writer is gone."""
        while True:
            try:
                chunk = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                break
            if not chunk:
                self.closed = True
                break
            self._buf += chunk
        out: list[Any] = []
        buf = self._buf
        start = 0
        while len(buf) - start >= HEADER.size:
            (n,) = HEADER.unpack_from(buf, start)
            end = start + HEADER.size + n
            if len(buf) < end:
                break
            out.append(pickle.loads(buf[start + HEADER.size : end]))
            start = end
        del buf[:start]
        return out

    def close(self) -> None:
        os.close(self.fd)
