"""The stop port: stops and e-stops on a listener of their own, off the interface's event loop.

Industrial controllers keep the stop channel apart from the data channel: a busy data
channel (here: hundreds of REST clients, OPC UA sessions, big bodies on one asyncio event
loop) must not delay a stop. Under 200 REST clients an e-stop over REST waited up to a
second for the loop before the service even saw it; this listener's threads take the
request, check the key and write the Run command into the control core's pipe without
waiting on the loop. The loop records it afterwards (the record, the state gauge, the
audit row): a stop never waits on, or fails with, the audit log.

It accepts `POST /estop` and `POST /stop` and nothing else (404 for other paths, 405 for
other methods), with an operator (or admin) API key as a bearer key, checked like REST's
(the same key ring and the same failed-login throttle per client address). TLS when REST
has TLS, with the same certificate. Bounded: a request of at most MAX_REQUEST bytes (a body
at most MAX_BODY), each read waits at most IO_TIMEOUT, the whole request (TLS handshake
included) must arrive within REQUEST_DEADLINE, and at most MAX_CONNECTIONS are open at
once: one more closes the oldest, so idle connections cannot lock a real stop out.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import socketserver
import ssl
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from service.api.deps import RANK, check_key
from service.core_client import CoreError
from service.runtime import Actor, ControlCommand, Runtime, ShuttingDownError
from service.settings import Settings

log = logging.getLogger(__name__)

PATHS: dict[str, ControlCommand] = {"/estop": "estop", "/stop": "stop"}
MAX_BODY = 4096  # bytes: a stop needs no body; a small JSON one is read and ignored
MAX_REQUEST = 16384  # request line, headers and body together
IO_TIMEOUT = 2.0  # s any one read or write may wait
REQUEST_DEADLINE = 5.0  # s from accept to the whole request read (TLS handshake included)
MAX_CONNECTIONS = 64  # open at once; one more closes the oldest
POLL = 0.2  # s between the accept thread's deadline sweeps


class _TooLargeError(Exception):
    pass


class _Capped:
    """A read-only file that raises _TooLargeError past `cap` bytes: bounds headers and body together."""

    def __init__(self, f: Any, cap: int) -> None:
        self.f = f
        self.left = cap

    def _take(self, data: bytes) -> bytes:
        self.left -= len(data)
        if self.left < 0:
            raise _TooLargeError
        return data

    def readline(self, limit: int = -1) -> bytes:
        n = self.left + 1 if limit < 0 else min(limit, self.left + 1)
        return self._take(self.f.readline(n))

    def read(self, n: int = -1) -> bytes:
        return self._take(self.f.read(self.left + 1 if n < 0 else min(n, self.left + 1)))

    def close(self) -> None:
        self.f.close()


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = IO_TIMEOUT
    # HTTP/1.0 (the default): one request per connection, closed after the answer.

    def version_string(self) -> str:
        return "apo-morl-stop"

    def setup(self) -> None:
        self.raw = self.request
        self.raw.settimeout(IO_TIMEOUT)
        tls = self.server.tls
        if tls is not None:
            # Here, not on the listening socket: a client that never finishes its handshake
            # holds this thread (until the deadline sweep shuts it), never the accept loop.
            conn = tls.wrap_socket(self.raw, server_side=True, do_handshake_on_connect=False)
            self.server.replace(self.raw, conn)
            try:
                conn.do_handshake()
            except BaseException:
                self.server.forget(self.raw)
                conn.close()
                raise
            self.request = conn
        super().setup()
        self.rfile = _Capped(self.rfile, MAX_REQUEST)  # type: ignore[assignment]

    def finish(self) -> None:
        with contextlib.suppress(OSError):
            super().finish()
        if self.server.tls is not None:  # the TLS socket is ours; socketserver closes the raw one
            self.server.forget(self.raw)  # before the close: the sweep must not shut a reused fd
            with contextlib.suppress(OSError):
                self.connection.close()

    def handle(self) -> None:
        try:
            super().handle()
        except _TooLargeError:
            with contextlib.suppress(OSError):
                self._answer(431, {"detail": f"request larger than {MAX_REQUEST} bytes"})
        except (OSError, ssl.SSLError):
            pass  # timed out, reset, or closed by the deadline sweep

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("stop port %s: " + format, self.client_address[0], *args)

    def _answer(self, status: int, body: dict[str, Any], headers: dict[str, str] | None = None) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)
        self.close_connection = True

    def _refuse_method(self) -> None:
        if self.path.split("?", 1)[0] not in PATHS:
            self._answer(404, {"detail": "not found: the stop port takes POST /estop and POST /stop"})
        else:
            self._answer(405, {"detail": "method not allowed: POST only"}, {"Allow": "POST"})

    def do_GET(self) -> None:
        self._refuse_method()

    def do_HEAD(self) -> None:
        self._refuse_method()

    def do_PUT(self) -> None:
        self._refuse_method()

    def do_DELETE(self) -> None:
        self._refuse_method()

    def do_PATCH(self) -> None:
        self._refuse_method()

    def do_OPTIONS(self) -> None:
        self._refuse_method()

    def do_TRACE(self) -> None:
        self._refuse_method()

    def do_CONNECT(self) -> None:
        self._refuse_method()

    def do_POST(self) -> None:
        command = PATHS.get(self.path.split("?", 1)[0])
        if command is None:
            self._refuse_method()
            return
        if "Transfer-Encoding" in self.headers:
            self._answer(411, {"detail": "a Content-Length (or no body) is required"})
            return
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if length < 0 or length > MAX_BODY:
            self._answer(413, {"detail": f"body larger than {MAX_BODY} bytes (a stop needs none)"})
            return
        if length:
            self.rfile.read(length)  # read and ignored
        self.server.stop.serve(self, command)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    allow_reuse_address = True
    request_queue_size = 128

    def __init__(self, address: tuple[str, int], stop: StopPort, tls: ssl.SSLContext | None) -> None:
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self.stop = stop
        self.tls = tls
        self._lock = threading.Lock()
        # Open connections, oldest first: the raw socket (or its TLS socket) and its deadline.
        self._open: dict[int, list[Any]] = {}
        super().__init__(address, _Handler)

    def server_bind(self) -> None:
        # Not HTTPServer's: it resolves the host's FQDN, which can hang on a box without DNS.
        socketserver.TCPServer.server_bind(self)
        host, port = self.server_address[:2]
        self.server_name, self.server_port = str(host), int(port)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._lock:
            while len(self._open) >= MAX_CONNECTIONS:
                oldest = next(iter(self._open))
                self._drop_locked(oldest, self._open[oldest][0])
            self._open[id(request)] = [request, time.monotonic() + REQUEST_DEADLINE]
        super().process_request(request, client_address)

    def replace(self, raw: Any, sock: Any) -> None:
        """The connection is TLS now: the sweep shuts that socket (the raw one is detached)."""
        with self._lock:
            entry = self._open.get(id(raw))
            if entry is not None:
                entry[0] = sock

    def forget(self, raw: Any) -> None:
        with self._lock:
            self._open.pop(id(raw), None)

    def shutdown_request(self, request: Any) -> None:
        self.forget(request)  # before socketserver closes it
        super().shutdown_request(request)

    def _drop_locked(self, key: int, sock: Any) -> None:
        """Shut a connection's socket at the kernel (its thread's read fails at once; it closes it)."""
        self._open.pop(key, None)
        fd = sock.fileno()
        if fd < 0:
            return
        # A plain socket object on the fd, not the TLS one: SSLSocket.shutdown would tear down
        # its TLS state under the thread reading it. The fd is still open: it is closed only
        # after forget(), which takes the lock held here.
        s = socket.socket(fileno=fd)
        try:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        finally:
            s.detach()

    def service_actions(self) -> None:
        """Between accepts: shut connections past their deadline (slow or idle clients)."""
        now = time.monotonic()
        with self._lock:
            for key, (sock, deadline) in list(self._open.items()):
                if deadline < now:
                    self._drop_locked(key, sock)

    def close_all(self) -> None:
        with self._lock:
            for key, (sock, _) in list(self._open.items()):
                self._drop_locked(key, sock)

    def handle_error(self, request: Any, client_address: Any) -> None:
        log.debug("stop port: request from %s failed", client_address, exc_info=True)


class StopPort:
    """The listener: its accept thread and one short-lived thread per connection."""

    def __init__(self, settings: Settings, state: Any, loop: asyncio.AbstractEventLoop) -> None:
        self.settings = settings
        self.state = state  # the app's state: runtime, key_source, key_throttle
        self.loop = loop
        self.runtime: Runtime = state.runtime
        tls: ssl.SSLContext | None = None
        if settings.tls_certfile is not None and settings.tls_keyfile is not None:
            tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            tls.load_cert_chain(settings.tls_certfile, settings.tls_keyfile)
        self.server = _Server((settings.http_host, settings.stop_port), self, tls)
        self.port = int(self.server.server_address[1])
        self._thread = threading.Thread(target=self.server.serve_forever, args=(POLL,), name="stop-port", daemon=True)

    @property
    def scheme(self) -> str:
        return "https" if self.server.tls is not None else "http"

    def start(self) -> None:
        self._thread.start()
        log.info("stop port: POST /estop and /stop on %s://%s:%d", self.scheme, self.settings.http_host, self.port)

    def close(self) -> None:
        """Stop accepting, shut every open connection; blocks for up to POLL (call it off the loop)."""
        self.server.shutdown()
        self.server.close_all()
        self.server.server_close()
        self._thread.join(5.0)

    def _later(self, fn: Any, *args: Any) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
            self.loop.call_soon_threadsafe(fn, *args)

    def _audit_later(self, row: dict[str, Any]) -> None:
        self._later(self.runtime._background, self.runtime.audit.record(**row))

    def serve(self, h: _Handler, command: ControlCommand) -> None:
        """Authenticate, halt, answer: on this connection's thread, never waiting on the event loop."""
        auth = h.headers.get("Authorization") or ""
        scheme, _, key = auth.partition(" ")
        key = key.strip()
        if scheme.lower() != "bearer" or not key:
            h._answer(
                401,
                {"detail": "missing bearer API key (Authorization: Bearer <key>)"},
                {"WWW-Authenticate": "Bearer"},
            )
            return
        client = str(h.client_address[0])
        check = check_key(self.state, key, client, "stop")
        for row in check.rows:
            self._audit_later(row)
        if check.refusal is not None:
            self._later(self.runtime.reject, "stop")
            r = check.refusal
            headers = {"Retry-After": str(r.retry_after)} if r.retry_after else {"WWW-Authenticate": "Bearer"}
            h._answer(r.status_code, {"detail": r.detail}, headers)
            return
        role = check.role
        assert role is not None
        if RANK[role] < RANK["operator"]:
            self._later(self.runtime.reject, "stop")
            h._answer(403, {"detail": f"{role} may not do this: requires operator"})
            return
        actor = Actor(f"{role}-key", role, "stop")
        try:
            state, halt = self.runtime.halt_now(command, actor, self.loop)
        except ShuttingDownError as exc:
            h._answer(503, {"detail": str(exc)})
            return
        except CoreError as exc:
            log.critical("%s from the stop port not delivered: %s", command, exc)
            h._answer(503, {"detail": f"the control core has gone: {exc}"})
            return
        h._answer(200, {"state": state, "command": command, "halt": halt})
