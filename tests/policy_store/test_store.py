"""PolicyStore: atomic hot swap under concurrent select(), rollback, history, pin/unpin."""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from policy_store import (
    ArchiveIndex,
    ChecksumMismatchError,
    Layouts,
    Mode,
    NoActiveArchiveError,
    NothingToRollBackError,
    PolicyStore,
    Selector,
    UnknownEntryError,
)
from policy_store.loader import reference_observation

from .conftest import ArchiveFactory, edit_manifest


@pytest.fixture()
def fast_switching() -> Iterator[None]:
    """Let the interpreter switch threads every microsecond, so races have every chance to show."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(old)


def test_empty_store(layouts: Layouts) -> None:
    s = PolicyStore(layouts)
    with pytest.raises(NoActiveArchiveError):
        s.select([1] * 6)
    with pytest.raises(NoActiveArchiveError):
        _ = s.active
    with pytest.raises(NothingToRollBackError):
        s.rollback()
    with pytest.raises(NoActiveArchiveError):
        s.pin("x")
    assert s.history() == [] and s.pinned is None
    s.unpin()  # harmless


@pytest.mark.usefixtures("fast_switching")
def test_hot_swap_never_shows_a_half_loaded_archive(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    # Disjoint id prefixes and different sizes: an entry paired with the wrong archive (or a row
    # index from the other archive's selector) is detected on the spot.
    paths = {"a": make_archive("A", n_entries=5, id_prefix="a"), "b": make_archive("B", n_entries=9, id_prefix="b")}
    store = PolicyStore(layouts, history=2)
    store.load(paths["a"])
    stop = threading.Event()
    errors: list[str] = []
    counts = {"selects": 0, "b": 0}
    obs = reference_observation(layouts.observation)
    rng = np.random.default_rng(0)
    requests = list(rng.dirichlet(np.ones(6), 256))

    reference: dict[ArchiveIndex, Selector] = {}  # archive object (hashed by identity) -> its own selector

    def reader(k: int) -> None:
        try:
            read(k)
        except Exception as exc:  # a reader that dies must fail the test, not only warn
            errors.append(f"reader {k} raised {exc!r}")

    def read(k: int) -> None:
        i = 0
        while not stop.is_set():
            w = requests[(i + k) % 256]
            mode: Mode = "nearest" if i % 2 else "utility"
            sel = store.select(w, mode)
            prefix = sel.archive.entries[0].id[0]
            if not sel.id.startswith(prefix) or sel.archive.by_id.get(sel.id) is not sel.entry:
                errors.append(f"{sel.id} served from archive {prefix} ({sel.archive.archive_id})")
            # ... and chosen by that archive's selector, not by the other one's.
            ref = reference.get(sel.archive) or reference.setdefault(sel.archive, sel.archive.selector())
            if sel.archive.entries[ref.select(w, mode)] is not sel.entry:
                errors.append(f"{sel.id} is not the {mode} choice of archive {prefix}")
            if i % 16 == 0:
                sel.act(obs)
            counts["selects"] += 1
            counts["b"] += prefix == "b"
            i += 1

    threads = [threading.Thread(target=reader, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    try:
        for n in range(24):
            store.load(paths["b" if n % 2 == 0 else "a"])
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    assert not errors, errors[:5]
    assert not any(t.is_alive() for t in threads), "a reader is still running"
    assert counts["selects"] > 100 and 0 < counts["b"] < counts["selects"]  # both archives were served
    assert store.version == 25


def test_failed_load_under_concurrent_selects_keeps_serving(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    store = PolicyStore(layouts)
    good = store.load(make_archive("good", id_prefix="g"))
    bad = make_archive("bad", id_prefix="x")
    edit_manifest(bad, lambda d: d["entries"][-1].update(sha256="0" * 64))  # fails late, after some sessions exist
    stop = threading.Event()
    seen: set[str] = set()

    def reader() -> None:
        while not stop.is_set():
            seen.add(store.select([1, 2, 3, 4, 5, 6]).archive.archive_id)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(5):
            with pytest.raises(ChecksumMismatchError):
                store.load(bad)
    finally:
        stop.set()
        t.join(timeout=30)
    assert seen == {good.archive_id} and store.active is good and store.history()[0].active


def test_rollback_and_history(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    store = PolicyStore(layouts, history=2)
    archives = [store.load(make_archive(f"v{k}", n_entries=2, id_prefix=f"v{k}_")) for k in range(4)]
    hist = store.history()
    assert [h.version for h in hist] == [4, 3, 2]  # active + 2 kept; v1 fell off
    assert [h.active for h in hist] == [True, False, False]
    assert [h.archive_id for h in hist] == [a.archive_id for a in archives[:0:-1]]
    assert hist[0].path == archives[3].path and hist[0].entries == 2
    assert hist[0].loaded_at >= hist[1].loaded_at and hist[0].created_at == archives[3].created_at
    assert set(hist[0].to_dict()) == {"version", "archive_id", "path", "created_at", "loaded_at", "entries", "active"}

    assert store.rollback() is archives[2] and store.active is archives[2] and store.version == 3
    assert store.select([1] * 6).id.startswith("v2_")
    assert store.rollback() is archives[1]
    with pytest.raises(NothingToRollBackError):
        store.rollback()
    assert store.active is archives[1]  # a refused rollback changes nothing
    assert [h.version for h in store.history()] == [2]


def test_history_zero_keeps_nothing(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    store = PolicyStore(layouts, history=0)
    store.load(make_archive("a", n_entries=1))
    store.load(make_archive("b", n_entries=1))
    with pytest.raises(NothingToRollBackError):
        store.rollback()


def test_pin_unpin(store: PolicyStore) -> None:
    ids = store.active.ids
    target = ids[-1]
    assert store.pin(target).id == target and store.pinned == target
    for w in np.random.default_rng(1).dirichlet(np.ones(6), 20):
        sel = store.select(w)
        assert sel.id == target and sel.mode == "pinned"
        assert store.select(w, "utility").id == target
    with pytest.raises(UnknownEntryError, match="no entry 'nope'"):
        store.pin("nope")
    assert store.pinned == target  # a refused pin keeps the old one
    store.unpin()
    assert store.pinned is None and store.select([1] * 6).mode == "nearest"


def test_pinned_select_still_validates_weights(store: PolicyStore) -> None:
    from policy_store import InvalidWeightsError

    store.pin(store.active.ids[0])
    with pytest.raises(InvalidWeightsError):
        store.select([-1, 1, 1, 1, 1, 1])


def test_pin_survives_swap_only_if_the_id_exists(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    store = PolicyStore(layouts)
    store.load(make_archive("one", n_entries=3, id_prefix="p"))
    store.pin("p002")
    new = store.load(make_archive("two", n_entries=4, id_prefix="p", seed=5))
    assert store.pinned == "p002" and store.select([1] * 6).entry is new.by_id["p002"]
    store.load(make_archive("three", n_entries=2, id_prefix="q"))
    assert store.pinned is None and store.select([1] * 6).mode == "nearest"
    store.pin("q001")
    store.rollback()
    assert store.pinned is None  # rollback clears the pin


def test_default_mode_and_bad_arguments(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    s = PolicyStore(layouts, mode="utility")
    a = s.load(make_archive(n_entries=6))
    w = [0.1, 0.1, 0.1, 0.1, 0.1, 0.5]
    assert s.select(w).mode == "utility"
    assert s.select(w).entry is a.entries[int(np.argmax(a.objective_matrix @ np.asarray(w)))]
    with pytest.raises(ValueError, match="unknown selection mode"):
        PolicyStore(layouts, mode="best")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown selection mode"):
        s.select(w, "best")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="history"):
        PolicyStore(layouts, history=-1)
