"""Selection episodes kept on disk: a second pool over the same store replays them exactly, runs only
what is new, and a record cut short by a kill is dropped without losing the ones before it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sim_client.config import CellConfig
from sim_client.scripted import scripted_action
from training import episode_store
from training.episode_store import EpisodeStore, episode_key
from training.nets import Actor
from training.selection_pool import SelectionPool

CELL = CellConfig(time_cap=6.0)
W = np.full(6, 1 / 6)


def _actor_spec(seed: int) -> tuple[object, ...]:
    torch.manual_seed(seed)
    actor = Actor((16, 16))
    return ("actor", (16, 16), {k: v.detach().numpy() for k, v in actor.state_dict().items()})


def test_the_key_tells_apart_what_fixes_an_episode() -> None:
    const = ("constant", scripted_action())
    base = episode_key(const, W, 1, "cell")
    assert base == episode_key(("constant", scripted_action().copy()), W.copy(), 1, "cell")
    nudged = scripted_action().copy()
    nudged[0] += 1e-6
    others = [
        episode_key(("constant", nudged), W, 1, "cell"),
        episode_key(const, W, 2, "cell"),
        episode_key(const, np.roll(W + np.arange(6) / 100, 1), 1, "cell"),
        episode_key(const, W, 1, "another cell"),
    ]
    assert len({base, *others}) == 5
    assert episode_key(_actor_spec(0), W, 1) == episode_key(_actor_spec(0), W, 1)
    assert episode_key(_actor_spec(0), W, 1) != episode_key(_actor_spec(1), W, 1)


def test_a_second_pool_replays_the_stored_episodes_and_runs_only_new_ones(tmp_path: Path) -> None:
    path = tmp_path / "episodes.pkl"
    spec = ("constant", scripted_action())
    first = SelectionPool(CELL, store=EpisodeStore(path))
    try:
        ran = first.run(spec, W, [20000, 20001])
    finally:
        first.close()
    store = EpisodeStore(path)
    assert len(store) == 2
    again = SelectionPool(CELL, store=store)
    try:
        got = again.run_jobs([(spec, W, 20001), (spec, W, 20002), (spec, W, 20000)])
    finally:
        again.close()
    assert store.hits == 2 and len(store) == 3
    for (s1, k1, n1), (s2, k2, n2) in zip([ran[1], ran[0]], [got[0], got[2]], strict=True):
        np.testing.assert_array_equal(s1, s2)
        assert k1 == k2 and n1 == n2 > 0
    # The new seed really ran: a fresh pool without a store gives the same episode.
    plain = SelectionPool(CELL)
    try:
        ((s3, k3, n3),) = plain.run(spec, W, [20002])
    finally:
        plain.close()
    np.testing.assert_array_equal(got[1][0], s3)
    assert got[1][1] == k3 and got[1][2] == n3


def test_a_torn_last_record_is_dropped_and_appending_goes_on(tmp_path: Path) -> None:
    path = tmp_path / "episodes.pkl"
    store = EpisodeStore(path)
    for i in range(3):
        store.put(f"k{i}", (np.full(6, float(i)), {"collisions": 0}, 100 + i))
    store.close()
    whole = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(whole - 7)  # killed while writing the third record
    torn = EpisodeStore(path)
    assert torn.keys() == ["k0", "k1"]
    torn.put("k3", (np.zeros(6), {"collisions": 1}, 7))
    torn.close()
    back = EpisodeStore(path)
    assert back.keys() == ["k0", "k1", "k3"]
    got = back.get("k1")
    assert got is not None and got[2] == 101 and back.hits == 1
    back.clear()
    assert len(back) == 0 and EpisodeStore(path).get("k1") is None
    back.close()


@pytest.mark.parametrize(
    "tail",
    [b"cbuiltins\nnoattr\n.", b"\x80\x05\x95\xff\xff\xff\xff\xff\xff\x00\x00", b"\x80\x05K\x07.", b"\x00" * 64],
    ids=["unknown name", "huge length", "not a record", "zeros"],
)
def test_an_unreadable_record_ends_the_load_without_an_error(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "episodes.pkl"
    store = EpisodeStore(path)
    store.put("k0", (np.zeros(6), {"collisions": 0}, 1))
    store.close()
    with path.open("ab") as f:
        f.write(tail)
    back = EpisodeStore(path)
    assert back.keys() == ["k0"]
    back.put("k1", (np.ones(6), {"collisions": 0}, 2))  # cuts the tail off, then appends
    back.close()
    assert EpisodeStore(path).keys() == ["k0", "k1"]


def test_two_writers_on_one_file_are_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "episodes.pkl"
    one, two = EpisodeStore(path), EpisodeStore(path)
    one.put("k0", (np.zeros(6), {"collisions": 0}, 1))
    with pytest.raises(RuntimeError, match="in use by another process: is another run training into"):
        two.put("k1", (np.zeros(6), {"collisions": 0}, 1))
    one.close()
    two.put("k1", (np.zeros(6), {"collisions": 0}, 1))  # free once the first is closed
    assert len(EpisodeStore(path)) == 2


def test_a_write_that_fails_turns_the_store_off_and_the_run_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "episodes.pkl"
    store = EpisodeStore(path)
    store.put("k0", (np.zeros(6), {"collisions": 0}, 1))

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(episode_store.pickle, "dump", full)  # the disk fills up
    store.put("k1", (np.ones(6), {"collisions": 0}, 2))
    assert "No space left on device; selection episodes are no longer kept" in caplog.text
    store.put("k2", (np.ones(6), {"collisions": 0}, 3))  # off: no second attempt, no error
    monkeypatch.undo()
    assert store.get("k1") is not None  # still served from memory for this run
    assert len(EpisodeStore(path)) == 1
