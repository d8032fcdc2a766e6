"""Load-time validation: every corruption is refused with its own error while the active archive serves on."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from policy_store import (
    ArchiveError,
    ChecksumMismatchError,
    ConfigMismatchError,
    GraphLoadError,
    GraphShapeError,
    InvalidWeightsError,
    LayoutMismatchError,
    Layouts,
    LoadedArchive,
    ManifestError,
    MissingFileError,
    NonFiniteOutputError,
    OutputOutOfBoundsError,
    Policy,
    PolicyStore,
    UnsupportedSchemaError,
    load_archive,
    read_manifest,
)
from policy_store.loader import reference_observation, weight_field_index
from policy_store.manifest import MANIFEST_NAME
from policy_store.synthetic import mlp_model

from .conftest import HIDDEN, ArchiveFactory, edit_manifest, replace_model


def _assert_still_serving(store: PolicyStore, before: LoadedArchive) -> None:
    assert store.active is before
    sel = store.select([1, 1, 1, 1, 1, 1])
    assert sel.archive is before and sel.id.startswith("g")
    out = sel.act(np.zeros(before.manifest.layouts.observation.size, np.float32))
    assert out.shape == (before.manifest.layouts.action.size,) and np.all(np.isfinite(out))


def _refused(store: PolicyStore, path: Path, error: type[ArchiveError], match: str) -> ArchiveError:
    before = store.active
    assert isinstance(before, LoadedArchive)  # a store with sessions serves archives that can act
    with pytest.raises(error, match=match) as exc:
        store.load(path)
    _assert_still_serving(store, before)
    return exc.value


def test_valid_archive_loads_preloaded_and_acts(make_archive: ArchiveFactory, layouts: Layouts) -> None:
    arch = load_archive(make_archive(n_entries=5), layouts)
    assert len(arch.entries) == 5 and len(arch.sessions) == 5
    assert arch.weight_matrix.shape == (5, 6) and not arch.weight_matrix.flags.writeable
    obs = reference_observation(layouts.observation)
    for e in arch.entries:
        assert isinstance(e, Policy)
        a = e.act(obs)
        assert a.dtype == np.float32 and a.shape == (layouts.action.size,)
        assert np.all(np.abs(a) <= 1.0)
    batch = arch.entries[0].act_batch(np.stack([obs, obs, obs]))
    np.testing.assert_allclose(batch, np.stack([arch.entries[0].act(obs)] * 3), rtol=1e-6)
    with pytest.raises(ValueError, match="observation shape"):
        arch.entries[0].act(obs[:-1])


def test_shared_files_share_one_session_and_entries_differ_by_weights(
    make_archive: ArchiveFactory, layouts: Layouts
) -> None:
    arch = load_archive(make_archive(n_entries=6, share_files=2), layouts)
    assert len(arch.sessions) == 2
    a, b = arch.entries[0], arch.entries[2]  # round-robin: same file
    assert a.file == b.file and a.session is b.session
    obs = reference_observation(layouts.observation)
    # act() writes each entry's own weights into weights.0..5; act_raw() feeds obs unchanged.
    assert not np.allclose(a.act(obs), b.act(obs))
    np.testing.assert_array_equal(a.act_raw(obs), b.act_raw(obs))
    idx = weight_field_index(layouts.observation)
    conditioned = obs.copy()
    conditioned[idx] = np.asarray(a.entry.weights, np.float32)
    np.testing.assert_array_equal(a.act(obs), b.act_raw(conditioned))


def test_flipped_byte_is_a_checksum_mismatch(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")
    m = read_manifest(bad)
    f = bad / m.entries[2].file
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    err = _refused(store, bad, ChecksumMismatchError, r"sha256 mismatch \(entries p002\): manifest says [0-9a-f]{12}…")
    assert err.path == f
    assert isinstance(err, ChecksumMismatchError) and err.expected == m.entries[2].sha256


def test_missing_file(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad", n_entries=4, share_files=2)
    f = bad / read_manifest(bad).entries[1].file
    f.unlink()
    err = _refused(store, bad, MissingFileError, r"policy file missing \(entries p001, p003\)")
    assert err.path == f
    _refused(store, bad / "nowhere", MissingFileError, "archive directory not found")
    (bad / MANIFEST_NAME).unlink()
    _refused(store, bad, MissingFileError, "manifest not found")


def test_layout_mismatch_shows_a_readable_diff(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")

    def scramble(d: dict[str, Any]) -> None:
        obs = d["layouts"]["observation"]
        obs["names"][0] = "rogue"  # x.0 missing, rogue unexpected
        obs["names"][3], obs["names"][4] = obs["names"][4], obs["names"][3]
        obs["high"][5] = 2.0
        d["layouts"]["action"]["physical_high"][1] = 9.0
        d["layouts"]["objectives"][0], d["layouts"]["objectives"][1] = "cycle_time", "throughput"

    edit_manifest(bad, scramble)
    err = _refused(store, bad, LayoutMismatchError, "observation layout differs")
    msg = str(err)
    assert "missing [x.0]" in msg
    assert "unexpected [rogue]" in msg
    assert "order differs at index 3: expected 'x.3', got 'x.4'" in msg
    assert "high differs for 'x.5': expected 1, got 2" in msg
    assert "action layout differs: physical_high differs for 'a.1': expected 1, got 9" in msg
    assert "objectives differ: order differs at index 0: expected 'throughput', got 'cycle_time'" in msg
    assert err.path == bad / MANIFEST_NAME


def test_layout_length_difference(tmp_path: Path, layouts: Layouts, make_archive: ArchiveFactory) -> None:
    from policy_store.synthetic import synthetic_layouts

    s = PolicyStore(layouts)
    s.load(make_archive("good", id_prefix="g"))
    longer = make_archive("longer", layouts=synthetic_layouts(n_obs=18, n_action=4))
    err = _refused(s, longer, LayoutMismatchError, "observation layout differs")
    assert "unexpected [x.10, x.11]" in str(err) and "length 18, expected 16" in str(err)


def test_nan_output_graph(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    _refused(store, make_archive("bad", nan_output=True), NonFiniteOutputError, r"entry 'p000': warm-up action")


def test_out_of_bounds_graph(store: PolicyStore, make_archive: ArchiveFactory, layouts: Layouts) -> None:
    bad = make_archive("bad")
    model = mlp_model(layouts.observation.size, layouts.action.size, HIDDEN, np.random.default_rng(1), output_scale=1e3)
    file = replace_model(bad, 3, model)
    err = _refused(store, bad, OutputOutOfBoundsError, r"entry 'p003': warm-up action outside \[-1, 1\]")
    assert err.path == bad / file


def _double_input_model(n_obs: int, n_action: int) -> onnx.ModelProto:
    w = numpy_helper.from_array(np.zeros((n_obs, n_action), np.float32), "W")
    nodes = [
        helper.make_node("Cast", ["obs"], ["x"], to=TensorProto.FLOAT),
        helper.make_node("MatMul", ["x", "W"], ["h"]),
        helper.make_node("Tanh", ["h"], ["action"]),
    ]
    g = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, ["batch", n_obs])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", n_action])],
        initializer=[w],
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def _two_output_model(n_obs: int, n_action: int) -> onnx.ModelProto:
    m = mlp_model(n_obs, n_action, HIDDEN)
    m.graph.output.append(helper.make_tensor_value_info("h0", TensorProto.FLOAT, ["batch", HIDDEN[0]]))
    return m


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda o, a: mlp_model(o + 1, a, HIDDEN), r"input 'obs' has shape \['batch', 17\], expected \[batch, 16\]"),
        (lambda o, a: mlp_model(o, a + 2, HIDDEN), r"output 'action' has shape \['batch', 6\], expected \[batch, 4\]"),
        (lambda o, a: mlp_model(o, a, HIDDEN, batch=4), r"has shape \[4, 16\]"),
        (_double_input_model, r"input 'obs' is tensor\(double\), expected tensor\(float\)"),
        (_two_output_model, r"graph has 2 outputs"),
    ],
)
def test_wrong_graph_shapes(
    store: PolicyStore,
    make_archive: ArchiveFactory,
    layouts: Layouts,
    build: Callable[[int, int], onnx.ModelProto],
    match: str,
) -> None:
    bad = make_archive("bad")
    file = replace_model(bad, 1, build(layouts.observation.size, layouts.action.size))
    err = _refused(store, bad, GraphShapeError, match)
    assert err.path == bad / file


def test_fixed_batch_of_one_is_accepted(make_archive: ArchiveFactory, layouts: Layouts) -> None:
    arch = make_archive()
    replace_model(arch, 0, mlp_model(layouts.observation.size, layouts.action.size, HIDDEN, batch=1))
    load_archive(arch, layouts)


def test_unloadable_graph(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")
    m = onnx.ModelProto()
    m.ParseFromString(b"")  # an empty model: no graph, no opset
    replace_model(bad, 0, m)
    _refused(store, bad, GraphLoadError, "ONNX Runtime cannot load the graph")


def test_unsupported_schema_major(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")
    edit_manifest(bad, lambda d: d.update(schema_version="2.0"))
    _refused(store, bad, UnsupportedSchemaError, r"schema_version '2.0' has major 2")


def test_other_minor_is_accepted(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    newer = make_archive("newer", id_prefix="g")
    edit_manifest(newer, lambda d: d.update(schema_version="1.3"))
    assert store.load(newer).manifest.schema_version == "1.3"


def test_invalid_manifest_weights(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")
    edit_manifest(bad, lambda d: d["entries"][0].update(weights=[0.2, 0.2, 0.2, 0.2, 0.2, -0.0001]))
    _refused(store, bad, InvalidWeightsError, r"entries\[0\]\(id='p000'\)\.weights: negative weight")


def test_invalid_manifest_field(store: PolicyStore, make_archive: ArchiveFactory) -> None:
    bad = make_archive("bad")
    edit_manifest(bad, lambda d: d["entries"][0]["objectives"].update(ci95=[0.1] * 3))
    _refused(store, bad, ManifestError, r"entries\[0\]\(id='p000'\)\.objectives\.ci95")


def test_config_hash(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    good = make_archive("good", id_prefix="g", env_config_hash="abc123")
    s = PolicyStore(layouts, expected_config_hash="abc123")
    s.load(good)
    _refused(s, make_archive("other", env_config_hash="zzz"), ConfigMismatchError, "'zzz' differs from the expected")


def test_symlink_escaping_the_archive(store: PolicyStore, make_archive: ArchiveFactory, tmp_path: Path) -> None:
    bad = make_archive("bad")
    outside = make_archive("outside")
    m = read_manifest(bad)
    target = bad / m.entries[0].file
    target.unlink()
    target.symlink_to(outside / m.entries[0].file)
    _refused(store, bad, ManifestError, "resolves outside the archive")


def test_manifest_file_path_accepted(make_archive: ArchiveFactory, layouts: Layouts) -> None:
    arch = make_archive()
    assert load_archive(arch / MANIFEST_NAME, layouts).path == arch


def test_expected_layouts_as_dict(make_archive: ArchiveFactory, layouts: Layouts) -> None:
    as_dict = layouts.model_dump()
    as_dict["observation"]["kind"] = "observation"  # sim_client.layout.layouts_dict() style
    s = PolicyStore(as_dict)
    s.load(make_archive())
    with pytest.raises(ValueError, match="expected layouts are invalid"):
        PolicyStore({"observation": {}})
