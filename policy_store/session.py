"""ONNX Runtime sessions tuned for a tiny MLP on a small CPU, and the per-entry fast path.

One inference is ~0.15 M multiply-adds: far too little work to share between
threads, so every thread pool is size 1, sequential, and not spinning (a
spinning pool burns a core of a 2-core edge box between control ticks). The
memory arena is off: the tensors are a few kB, and with the arena each session
keeps its own growing pool (see docs/policy_store.md for the measurement).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from policy_store.index import ArchiveEntry
from policy_store.manifest import Entry

PROVIDERS = ["CPUExecutionProvider"]


def session_options(*, enable_cpu_mem_arena: bool = False) -> ort.SessionOptions:
    """The tuned options (the arena switch exists only so the bench can compare)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_cpu_mem_arena = enable_cpu_mem_arena
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only: warnings about unused initialisers are noise here
    return so


def session_settings() -> dict[str, Any]:
    """The settings above, for logs and the benchmark report."""
    return {
        "onnxruntime": ort.__version__,
        "providers": PROVIDERS,
        "intra_op_num_threads": 1,
        "inter_op_num_threads": 1,
        "execution_mode": "ORT_SEQUENTIAL",
        "graph_optimization_level": "ORT_ENABLE_ALL",
        "allow_spinning": "0 (intra and inter)",
        "enable_cpu_mem_arena": False,
    }


def create_session(model: str | Path | bytes, *, enable_cpu_mem_arena: bool = False) -> ort.InferenceSession:
    """A CPU session from a model file (preferred) or model bytes.

    From a path, ONNX Runtime drops the parsed proto once the initialisers are in
    place; from bytes it keeps both, doubling the resident size of an archive.
    """
    src = str(model) if isinstance(model, Path) else model
    return ort.InferenceSession(
        src, sess_options=session_options(enable_cpu_mem_arena=enable_cpu_mem_arena), providers=PROVIDERS
    )


class LoadedEntry(ArchiveEntry):
    """One archive entry with its (possibly shared) session, ready to act.

    `act` writes the entry's own conditioning weights into the observation's
    `weights.0..5` fields (when the layout has them): entries sharing one file
    differ only by those weights, and the manifest's objective estimates were
    measured with them. Not re-entrant per entry without the lock, so it takes
    one (uncontended cost ~0.1 µs).
    """

    __slots__ = (
        "_buf",
        "_feed",
        "_lock",
        "_n_obs",
        "_out_names",
        "_run",
        "_w_index",
        "_w_values",
        "session",
    )

    def __init__(
        self,
        entry: Entry,
        session: ort.InferenceSession,
        n_obs: int,
        weight_index: slice | NDArray[np.intp] | None,
    ) -> None:
        super().__init__(entry)
        self.session = session
        w = self.weights
        self._n_obs = n_obs
        self._w_index = weight_index
        self._w_values = w.astype(np.float32)
        self._buf = np.zeros((1, n_obs), dtype=np.float32)
        self._feed = {session.get_inputs()[0].name: self._buf}
        self._out_names = [session.get_outputs()[0].name]
        self._run = session.run
        self._lock = threading.Lock()

    @property
    def n_obs(self) -> int:
        return self._n_obs

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """One observation (n_obs,) -> the bounded action (n_action,), float32."""
        if obs.shape != (self._n_obs,):
            raise ValueError(f"observation shape {obs.shape}, expected ({self._n_obs},)")
        with self._lock:
            buf = self._buf
            buf[0] = obs
            if self._w_index is not None:
                buf[0, self._w_index] = self._w_values
            out: NDArray[np.float32] = self._run(self._out_names, self._feed)[0][0]
        return out

    def act_raw(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """Like `act` but feeds the observation unchanged (the caller sets the weights fields)."""
        if obs.shape != (self._n_obs,):
            raise ValueError(f"observation shape {obs.shape}, expected ({self._n_obs},)")
        with self._lock:
            self._buf[0] = obs
            out: NDArray[np.float32] = self._run(self._out_names, self._feed)[0][0]
        return out

    def act_batch(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """A batch (B, n_obs) -> (B, n_action); conditions every row like `act`."""
        x = np.array(obs, dtype=np.float32, copy=True, ndmin=2)
        if x.ndim != 2 or x.shape[1] != self._n_obs:
            raise ValueError(f"observation batch shape {np.shape(obs)}, expected (B, {self._n_obs})")
        if self._w_index is not None:
            x[:, self._w_index] = self._w_values
        out: NDArray[np.float32] = self._run(self._out_names, {next(iter(self._feed)): x})[0]
        return out

    def __repr__(self) -> str:
        return f"LoadedEntry(id={self.id!r}, file={self.file!r}, weights={self.entry.weights})"
