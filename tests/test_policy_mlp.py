"""The policy network, its numpy fast path and its safetensors file format."""

import json
import struct

import numpy as np
import pytest
import torch

from llpl.policy.mlp import (
    CELL,
    MAX_HEADER_BYTES,
    Normaliser,
    Policy,
    PolicyFileError,
    PolicyNet,
    coverage_cells,
    tensors_sha256,
)


def _policy(seed=0, steer_max=0.5):
    torch.manual_seed(seed)
    net = PolicyNet(steer_max)
    rng = np.random.default_rng(seed)
    s = rng.normal([12.0, 0.0, 0.0, 0.0], [5.0, 0.2, 0.3, 0.1], size=(500, 4))
    return Policy(net, Normaliser.fit(s), window=0.3, meta={"note": "test"})


def test_act_agrees_with_torch_predict():
    pol = _policy()
    s = np.random.default_rng(1).normal([12, 0, 0, 0], [5, 0.3, 0.5, 0.2], size=(50, 4))
    fast = np.array([pol.act(x) for x in s])
    np.testing.assert_allclose(fast, pol.predict(s), atol=1e-6)


def test_output_never_exceeds_steer_max_even_for_huge_inputs():
    pol = _policy(steer_max=0.3)
    s = np.random.default_rng(2).normal(0, 1e4, size=(200, 4))
    assert np.all(np.abs(pol.predict(s)) <= 0.3)
    assert all(abs(pol.act(x)) <= 0.3 for x in s)


def test_normaliser_standardises_to_zero_mean_unit_std_and_keeps_range():
    s = np.random.default_rng(3).normal([10, 1, 2, 3], [1, 2, 3, 4], size=(1000, 4))
    n = Normaliser.fit(s)
    z = n(s)
    np.testing.assert_allclose(z.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(z.std(axis=0), 1, atol=1e-12)
    np.testing.assert_allclose(n.lo, s.min(axis=0))
    np.testing.assert_allclose(n.z_hi, z.max(axis=0))


def test_normaliser_keeps_the_cells_its_samples_fall_in_and_widen_grows_range_and_cells():
    s = np.array([[10.0, 0.0, 0.0, 0.0], [12.0, 0.2, 0.1, 0.05], [14.0, -0.2, -0.1, -0.05]])
    n = Normaliser.fit(s)
    z = n(s)  # speed: mean 12, std 1.633 -> z = 0, 1.22, -1.22
    expected = np.unique(np.floor(z / CELL).astype(np.int16), axis=0)
    np.testing.assert_array_equal(n.cells, expected)
    assert n.cells.dtype == np.int16 and len(n.cells) == 3
    far = np.array([[30.0, 0.0, 0.0, 0.0]])  # z_v = 11.0: cell 44
    w = n.widen(far)
    np.testing.assert_array_equal(w.mean, n.mean)
    np.testing.assert_array_equal(w.std, n.std)
    assert w.hi[0] == 30.0 and w.lo[0] == 10.0 and len(w.cells) == 4
    assert [44, 0, 0, 0] in w.cells.tolist()
    assert n.widen(np.zeros((0, 4))) is n and len(n.widen(s).cells) == 3  # nothing new: the same cells
    old = Normaliser(n.mean, n.std, n.lo, n.hi)  # from a file without cells: the range grows, cells unknown
    assert old.widen(far).cells is None and old.widen(far).hi[0] == 30.0
    # non-finite samples have no cell (the normaliser refuses them when fitting; widen gets checked data)
    assert len(coverage_cells(np.array([[np.nan, 0, 0, 0], [0.1, 0, 0, 0]]))) == 1


def test_normaliser_refuses_non_finite_rows_naming_the_row():
    s = np.zeros((10, 4))
    s[7, 2] = np.nan
    with pytest.raises(ValueError, match="row 7"):
        Normaliser.fit(s)


def test_bytes_round_trip_gives_identical_outputs_and_settings():
    pol = _policy()
    back = Policy.from_bytes(pol.to_bytes())
    s = np.random.default_rng(4).normal(0, 1, size=(20, 4))
    np.testing.assert_array_equal(back.predict(s), pol.predict(s))
    assert back.window == 0.3 and back.steer_max == 0.5 and back.meta == {"note": "test"}
    np.testing.assert_array_equal(back.normaliser.hi, pol.normaliser.hi)
    np.testing.assert_array_equal(back.normaliser.cells, pol.normaliser.cells)


def test_a_file_without_cells_loads_with_the_range_only():
    pol = _policy()
    n = pol.normaliser
    pol.normaliser = Normaliser(n.mean, n.std, n.lo, n.hi)  # what files from before the cells hold
    back = Policy.from_bytes(pol.to_bytes())
    assert back.normaliser.cells is None
    np.testing.assert_array_equal(back.normaliser.lo, n.lo)


def test_a_cells_tensor_of_the_wrong_type_is_refused():
    from safetensors.numpy import save

    pol = _policy()
    tensors = pol.tensors()
    tensors["norm.cells"] = tensors["norm.cells"].astype(np.float32)
    (n,) = struct.unpack("<Q", pol.to_bytes()[:8])
    meta = json.loads(pol.to_bytes()[8 : 8 + n])["__metadata__"]
    data = save(tensors, {**meta, "sha256": tensors_sha256(tensors)})
    with pytest.raises(PolicyFileError, match="'norm.cells' is float32"):
        Policy.from_bytes(data, "p.safetensors")


def test_save_writes_atomically_and_load_reads_it_back(tmp_path):
    pol = _policy()
    fn = pol.save(tmp_path / "sub" / "p.safetensors")
    assert fn.is_file() and not list(fn.parent.glob("*.tmp"))
    back = Policy.load(fn)  # (safetensors orders header metadata freely: compare content, not bytes)
    assert (
        tensors_sha256(back.tensors()) == tensors_sha256(pol.tensors()) and back.settings() == pol.settings()
    )


def test_file_is_safetensors_not_pickle():
    data = _policy().to_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    assert header["__metadata__"]["format"] == "llpl-policy"
    assert "net.body.0.weight" in header and "norm.mean" in header


@pytest.mark.parametrize("cut", [0, 5, 8, 100, -1])
def test_truncated_data_is_refused(cut):
    data = _policy().to_bytes()
    with pytest.raises(PolicyFileError):
        Policy.from_bytes(data[:cut])


def test_a_flipped_weight_byte_fails_the_hash_check():
    data = bytearray(_policy().to_bytes())
    data[-3] ^= 0xFF  # inside the last tensor's bytes
    with pytest.raises(PolicyFileError, match="sha256"):
        Policy.from_bytes(bytes(data))


def test_oversized_header_is_refused_before_parsing():
    data = struct.pack("<Q", MAX_HEADER_BYTES + 1) + b"{}"
    with pytest.raises(PolicyFileError, match="exceeds"):
        Policy.from_bytes(data)


def test_other_safetensors_files_are_refused():
    from safetensors.numpy import save

    with pytest.raises(PolicyFileError, match="format"):
        Policy.from_bytes(save({"w": np.zeros(3, dtype=np.float32)}))


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        Policy.load(tmp_path / "nope.safetensors")
