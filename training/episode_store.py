"""Selection episodes kept on disk, so that a run killed in mid-race resumes without re-running them.

A checkpoint is written between training episodes. The second stage (racing the
best constant set points into the archive), the final round and the certification
run for tens of minutes each without one, and a run stopped inside them used to run
all of their episodes again. Each selection episode is fixed by its policy, its
preference weights, its seed, the cell and the code and libraries that run it
(common random numbers), so its result can be kept under a digest of exactly those
and replayed: a resumed run gets the same results (and the same tick accounting) as
if it had run them again.

The file is append-only, one pickled record per episode. It is a cache: a record
that cannot be read (cut short by a kill, or written by other library versions) ends
the load there, and a write that fails turns the store off with a warning.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import pickle
from importlib.metadata import version
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

#: The code that runs a selection episode: the cell and its controller, the episode loop, the policies,
#: the pool that runs them and this store.
_EPISODE_CODE = (
    "sim_client",
    "training/evaluate.py",
    "training/agent.py",
    "training/nets.py",
    "training/apo_morl.py",
    "training/selection_pool.py",
    "training/episode_store.py",
)
#: The libraries whose release can change an episode's numbers.
_EPISODE_LIBRARIES = ("mujoco", "numpy", "torch")

#: (scores, KPI summary, ticks) of one episode, as training.selection_pool returns it
EpisodeResult = tuple[NDArray[np.float64], dict[str, Any], int]


def code_digest() -> str:
    """A digest of the source and library versions that run an episode: a resumed run whose code
    or libraries changed replays nothing."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for name in _EPISODE_CODE:
        p = root / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    for lib in _EPISODE_LIBRARIES:
        h.update(f"{lib}=={version(lib)}".encode())
    return h.hexdigest()


def policy_digest(spec: tuple[Any, ...], salt: str = "") -> Any:
    """The part of an episode's key that the policy fixes: `salt` (the cell and code), then the
    policy (a constant action, or an actor's layer sizes and weights). A hashlib object to copy."""
    h = hashlib.sha256(salt.encode())
    h.update(str(spec[0]).encode())
    if spec[0] == "constant":
        h.update(np.ascontiguousarray(spec[1], dtype=np.float32).tobytes())
    else:
        h.update(repr(tuple(spec[1])).encode())
        for name in sorted(spec[2]):
            arr = np.ascontiguousarray(spec[2][name])
            h.update(name.encode())
            h.update(str(arr.dtype).encode() + repr(arr.shape).encode())
            h.update(arr.tobytes())
    return h


def key_from(policy: Any, weights: NDArray[np.float64], seed: int) -> str:
    """An episode's key from its policy's digest (policy_digest), preference weights and seed."""
    h = policy.copy()
    h.update(np.ascontiguousarray(weights, dtype=np.float64).tobytes())
    h.update(int(seed).to_bytes(8, "little", signed=True))
    return str(h.hexdigest())


def episode_key(spec: tuple[Any, ...], weights: NDArray[np.float64], seed: int, salt: str = "") -> str:
    """A digest of everything that fixes a selection episode: the policy (a constant action, or an
    actor's layer sizes and weights), the preference weights, the seed, and `salt` (the cell and code)."""
    return key_from(policy_digest(spec, salt), weights, seed)


def _is_record(obj: object) -> bool:
    return (
        isinstance(obj, tuple)
        and len(obj) == 2
        and isinstance(obj[0], str)
        and isinstance(obj[1], tuple)
        and len(obj[1]) == 3
        and isinstance(obj[1][1], dict)
    )


class EpisodeStore:
    """Episode results by key, in `path`: read on first use, appended to as they come.

    The first write (or a clear) takes an exclusive lock on the file for as long as the
    store is open, so that two processes training into one run directory fail at once
    instead of losing each other's episodes.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.results: dict[str, EpisodeResult] = {}
        self.hits = 0
        self._loaded = False
        self._file: BinaryIO | None = None
        self._off = False

    def _read(self, f: BinaryIO) -> int:
        """Load the whole records of `f` from its start; returns where the last one ends."""
        f.seek(0)
        good = 0
        while True:
            try:
                rec = pickle.load(f)
            except EOFError:
                break
            except Exception as e:
                log.warning("%s: a record could not be read (%r); it and the rest are dropped", self.path, e)
                break
            if not _is_record(rec):
                log.warning("%s: a record is not an episode; it and the rest are dropped", self.path)
                break
            self.results[rec[0]] = rec[1]
            good = f.tell()
        self._loaded = True
        return good

    def _load(self) -> None:
        if not self._loaded:
            if self.path.exists():
                with self.path.open("rb") as f:
                    self._read(f)
            self._loaded = True

    def _writer(self, read: bool = True) -> BinaryIO | None:
        """The file, open for appending under the lock, with any unreadable tail cut off (`read`)."""
        if self._file is not None or self._off:
            return self._file
        try:
            f = self.path.open("a+b")
        except OSError as e:
            self._disable(e)
            return None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise RuntimeError(
                f"{self.path} is in use by another process: is another run training into "
                f"{self.path.parent}? Stop it, or train into another --out"
            ) from None
        if read:
            # Read again under the lock (another process may have written since), then cut off
            # an unreadable tail, so that the next appends follow whole records.
            good = self._read(f)
            f.seek(0, 2)
            if good < f.tell():
                f.truncate(good)
        self._file = f
        return f

    def _disable(self, e: OSError) -> None:
        log.warning("%s: %s; selection episodes are no longer kept for a resume", self.path, e)
        self._off = True
        self.close()

    def get(self, key: str) -> EpisodeResult | None:
        self._load()
        got = self.results.get(key)
        if got is not None:
            self.hits += 1
        return got

    def put(self, key: str, result: EpisodeResult) -> None:
        f = self._writer()
        self.results[key] = result
        if f is None:
            return
        try:
            pickle.dump((key, result), f, protocol=pickle.HIGHEST_PROTOCOL)
            f.flush()
        except OSError as e:  # a full or read-only disk: the run goes on without its cache
            self._disable(e)

    def clear(self) -> None:
        """Forget every episode without reading them (a fresh run in a used directory), under the lock."""
        f = self._writer(read=False)
        if f is not None:
            f.truncate(0)
        self.results.clear()
        self._loaded = True

    def close(self) -> None:
        if self._file is not None:
            self._file.close()  # releases the lock
            self._file = None

    def keys(self) -> list[str]:
        self._load()
        return sorted(self.results)

    def __len__(self) -> int:
        self._load()
        return len(self.results)
