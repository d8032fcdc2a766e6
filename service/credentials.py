"""API keys as SHA-256 digests: parsing, strength rules, constant-time lookup, and new keys.

A role's setting holds one or more comma-separated keys, each either the key
itself or `sha256:<64 hex digits>` of it (what `apo-morl keys hash` prints). Two
keys for a role let a client move to a new key while the old one still works.
The service keeps only digests and compares a presented key's digest against
every stored digest with `hmac.compare_digest`.

Keys may also live in a keys file (`APO_API_KEYS_FILE`, one `ROLE ENTRY` per
line), which the service rereads when it changes: a rotation without a restart.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

PREFIX = "sha256:"
_HEX64 = re.compile(r"[0-9a-f]{64}")
_HEX = re.compile(r"[0-9a-fA-F]+")
#: At least 128 bits: 32 hex digits (4 bits each) or 22 characters of anything richer (6 bits each).
MIN_KEY_BITS = 128
MIN_DISTINCT_CHARS = 10
#: OPC UA passwords outside --dev.
MIN_PASSWORD_LENGTH = 12


def digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def hashed_form(key: str) -> str:
    """The `sha256:<hex>` form of a key, to put in the settings instead of the key."""
    return PREFIX + digest(key).hex()


def new_key() -> str:
    """A random key of 256 bits, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def split_keys(value: str) -> list[str]:
    """The entries of a comma-separated key setting, blanks dropped."""
    return [k.strip() for k in value.split(",") if k.strip()]


def key_problem(key: str) -> str | None:
    """Why `key` (plaintext) is too weak, or None. A heuristic: length for its alphabet, and variety."""
    bits_per_char = 4 if _HEX.fullmatch(key) else 6
    need = -(-MIN_KEY_BITS // bits_per_char)
    if len(key) < need:
        kind = "hex digits" if bits_per_char == 4 else "characters"
        return f"is {len(key)} {kind}, needs at least {need} ({MIN_KEY_BITS} bits)"
    if len(set(key)) < MIN_DISTINCT_CHARS:
        return f"uses only {len(set(key))} distinct characters (a pattern, not a random key)"
    return None


def entry_problem(entry: str) -> str | None:
    """Why one settings entry is unusable: a malformed digest or a weak plaintext key."""
    if entry.startswith(PREFIX):
        return None if _HEX64.fullmatch(entry[len(PREFIX) :]) else "is not sha256: and 64 lower-case hex digits"
    return key_problem(entry)


def entry_digest(entry: str) -> bytes:
    """The digest a settings entry stands for."""
    if entry.startswith(PREFIX):
        return bytes.fromhex(entry[len(PREFIX) :])
    return digest(entry)


@dataclass(frozen=True)
class KeyEntry:
    """One configured key: where it was set (for messages), the entry as written, its role."""

    where: str
    entry: str
    role: str


def read_keys_file(path: Path, roles: Iterable[str]) -> tuple[list[KeyEntry], list[str]]:
    """The entries of a keys file (`ROLE ENTRY` per line, `#` comments) and what is wrong with its lines."""
    allowed = set(roles)
    entries: list[KeyEntry] = []
    problems: list[str] = []
    try:
        text = path.read_text()
    except OSError as exc:
        return [], [f"APO_API_KEYS_FILE {path}: {exc.strerror or exc}"]
    for n, raw in enumerate(text.splitlines(), 1):
        parts = raw.split("#", 1)[0].split()
        if not parts:
            continue
        if len(parts) != 2 or parts[0] not in allowed:
            problems.append(f"{path} line {n} is not `ROLE KEY` with ROLE one of {', '.join(sorted(allowed))}")
            continue
        entries.append(KeyEntry(f"{path} line {n}", parts[1], parts[0]))
    return entries, problems


def entries_problems(entries: list[KeyEntry], roles: Iterable[str], placeholders: Iterable[str]) -> list[str]:
    """Each role has a key; none is a placeholder, weak, malformed or given to two roles."""
    have = {e.role for e in entries}
    problems = [f"APO_API_KEY_{role.upper()} is missing" for role in roles if role not in have]
    banned = set(placeholders)
    owner: dict[bytes, str] = {}
    for e in entries:
        if e.entry in banned:
            problems.append(f"{e.where} is a placeholder")
        elif (why := entry_problem(e.entry)) is not None:
            problems.append(f"{e.where} {why}")
        elif owner.setdefault(entry_digest(e.entry), e.role) != e.role:
            problems.append(f"{e.where} is also a key of {owner[entry_digest(e.entry)]}: each role needs its own keys")
    return problems


@dataclass(frozen=True)
class KeyRing:
    """Digest -> role for every configured key; looks up a presented key in constant time per entry."""

    entries: tuple[tuple[bytes, str], ...]

    @classmethod
    def from_entries(cls, pairs: Iterable[tuple[str, str]]) -> KeyRing:
        """From (settings entry, role) pairs."""
        return cls(tuple((entry_digest(e), role) for e, role in pairs))

    def get(self, key: str) -> str | None:
        """The role of `key`, or None. Every entry is compared, so the time does not depend on which matched."""
        d = digest(key)
        found: str | None = None
        for stored, role in self.entries:
            if hmac.compare_digest(stored, d):
                found = role
        return found

    def __len__(self) -> int:
        return len(self.entries)


class KeySource:
    """The key ring in use, rebuilt when the keys file changes (looked at at most once per `every` s).

    `load` builds a ring and lists what is wrong; a reload with problems keeps the old ring,
    so a typo in the file locks nobody out.
    """

    def __init__(
        self,
        load: Callable[[], tuple[KeyRing, list[str]]],
        path: Path | None,
        every: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._load, self.path, self._every, self._clock = load, path, every, clock
        self.ring, _ = load()
        self._stamp = self._stat()
        self._next = clock() + every

    def _stat(self) -> tuple[int, int, int] | None:
        if self.path is None:
            return None
        try:
            st = os.stat(self.path)  # follows symlinks: a Kubernetes Secret update swaps one
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def current(self) -> tuple[KeyRing, str | None]:
        """The ring, and a note when it was just reloaded or a reload was refused (for the audit log)."""
        if self.path is None or self._clock() < self._next:
            return self.ring, None
        self._next = self._clock() + self._every
        stamp = self._stat()
        if stamp == self._stamp:
            return self.ring, None
        self._stamp = stamp
        ring, problems = self._load()
        if problems:
            return self.ring, f"keys file {self.path} not applied, the old keys stay: " + "; ".join(problems)
        self.ring = ring
        return ring, f"keys reloaded from {self.path}: {len(ring)} keys"
