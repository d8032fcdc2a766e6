"""Selection episodes kept on disk, so that a run killed in mid-race resumes without re-running them.

A checkpoint is written between training episodes. The second stage (racing the
best constant set points into the archive), the final round and the certification
run for tens of minutes each without one, and a run stopped inside them used to run
all of their episodes again. Each selection episode is fixed by its policy, its
preference weights and its seed (common random numbers), so its result can be kept
under a digest of exactly those and replayed: a resumed run gets the same results
(and the same tick accounting) as if it had run them again.

The file is append-only, one pickled record per episode; a record cut short by a
kill is dropped on load.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

#: The code that runs a selection episode: the cell and its controller, the episode loop, the policies.
_EPISODE_CODE = ("sim_client", "training/evaluate.py", "training/agent.py", "training/nets.py", "training/apo_morl.py")

#: (scores, KPI summary, ticks) of one episode, as training.selection_pool returns it
EpisodeResult = tuple[NDArray[np.float64], dict[str, Any], int]


def code_digest() -> str:
    """A digest of the source that runs an episode: a resumed run whose code changed replays nothing."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for name in _EPISODE_CODE:
        p = root / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def episode_key(spec: tuple[Any, ...], weights: NDArray[np.float64], seed: int, salt: str = "") -> str:
    """A digest of everything that fixes a selection episode: the policy, the weights, the seed."""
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
    h.update(np.ascontiguousarray(weights, dtype=np.float64).tobytes())
    h.update(int(seed).to_bytes(8, "little", signed=True))
    return h.hexdigest()


class EpisodeStore:
    """Episode results by key, read from `path` at start and appended to as they come."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.results: dict[str, EpisodeResult] = {}
        self.hits = 0
        if self.path.exists():
            self._load()
        self._file: BinaryIO | None = None

    def _load(self) -> None:
        good = 0
        with self.path.open("rb") as f:
            while True:
                try:
                    key, result = pickle.load(f)
                except EOFError:
                    break
                except (pickle.UnpicklingError, ValueError, TypeError):
                    log.warning("%s: dropped a record cut short, and everything after it", self.path)
                    break
                self.results[key] = result
                good = f.tell()
        # Cut a torn tail off, so that the next appends follow whole records.
        if good < self.path.stat().st_size:
            with self.path.open("r+b") as f:
                f.truncate(good)

    def get(self, key: str) -> EpisodeResult | None:
        got = self.results.get(key)
        if got is not None:
            self.hits += 1
        return got

    def put(self, key: str, result: EpisodeResult) -> None:
        self.results[key] = result
        if self._file is None:
            self._file = self.path.open("ab")
        pickle.dump((key, result), self._file, protocol=pickle.HIGHEST_PROTOCOL)
        self._file.flush()

    def clear(self) -> None:
        """Forget every episode (a fresh run: the code that produced them may have changed since)."""
        self.close()
        self.results.clear()
        self.path.unlink(missing_ok=True)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __len__(self) -> int:
        return len(self.results)
