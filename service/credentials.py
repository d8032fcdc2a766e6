"""API keys as SHA-256 digests: parsing, strength rules, constant-time lookup, and new keys.

A role's setting holds one or more comma-separated keys, each either the key
itself or `sha256:<64 hex digits>` of it (what `apo-morl keys hash` prints). Two
keys for a role let a client move to a new key while the old one still works.
The service keeps only digests and compares a presented key's digest against
every stored digest with `hmac.compare_digest`.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass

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
