"""Failed-login throttle, per client: after N failures in a window the client is locked out for a while.

One instance guards REST keys and one guards OPC UA activations. A locked-out
client is refused without its credentials being checked, even correct ones:
otherwise the answer itself would tell a guesser which guess was right. Each
further lockout of the same client doubles, up to a cap. A success clears
nothing: a guesser sharing an address with a working client (NAT, a proxy) must
not have its count reset by the other's logins; failures age out of the window.
The REST throttle is also used by the stop port's threads, so its methods take a lock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

#: Clients remembered at most; the oldest unlocked ones are dropped first (a flood of
#: source addresses must not grow memory without bound).
MAX_CLIENTS = 10_000


@dataclass
class _Client:
    failures: list[float] = field(default_factory=list)
    locked_until: float = 0.0
    lockouts: int = 0
    last: float = 0.0
    noted: bool = False


class FailureThrottle:
    """Counts failed authentications per client key (an IP address) and locks out repeat offenders."""

    def __init__(
        self,
        max_failures: int,
        window_s: float,
        lockout_s: float,
        max_lockout_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self.lockout_s = lockout_s
        self.max_lockout_s = max_lockout_s
        self._clock = clock
        self._clients: dict[str, _Client] = {}
        self._lock = threading.Lock()

    def retry_after(self, client: str) -> float:
        """Seconds until `client` may try again; 0 when it may try now."""
        with self._lock:
            c = self._clients.get(client)
            return 0.0 if c is None else max(0.0, c.locked_until - self._clock())

    def failure(self, client: str) -> float:
        """Count one failure; returns the lockout it starts, s (0 when none starts)."""
        with self._lock:
            return self._failure(client)

    def _failure(self, client: str) -> float:
        now = self._clock()
        c = self._clients.get(client)
        if c is None:
            self._prune(now)
            c = self._clients[client] = _Client()
        if c.lockouts and now - c.last > self.max_lockout_s:
            c.lockouts = 0  # a long quiet spell forgives earlier lockouts
        c.last = now
        c.failures = [t for t in c.failures if now - t < self.window_s] + [now]
        if len(c.failures) < self.max_failures:
            return 0.0
        lock = min(self.max_lockout_s, self.lockout_s * 2**c.lockouts)
        c.lockouts += 1
        c.failures.clear()
        c.locked_until = now + lock
        c.noted = False
        return lock

    def first_refusal(self, client: str) -> bool:
        """True once per lockout: for the one audit row of the attempts a lockout refuses."""
        with self._lock:
            c = self._clients.get(client)
            if c is None or c.noted:
                return False
            c.noted = True
            return True

    def _prune(self, now: float) -> None:
        if len(self._clients) < MAX_CLIENTS:
            return
        stale = [k for k, c in self._clients.items() if c.locked_until <= now and now - c.last > self.window_s]
        for k in stale or sorted(self._clients, key=lambda k: self._clients[k].last)[: MAX_CLIENTS // 10]:
            del self._clients[k]
