"""The policy network, its numpy fast path and its safetensors file format."""

import json
import re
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
    data = save(tensors, {**meta, "sha256": tensors_sha256(tensors, meta)})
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


def _header(data: bytes) -> dict:
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n])


def _file(version="2", fields=None, tensors=None, settings=None):
    """A policy file written as `to_bytes` does, with `fields` (header strings), `settings` (keys of the
    settings; None values removed) or `tensors` (a function editing them) changed and the sha256 of
    `version` computed over the result: a consistent file, as a tool (or an attacker) would rewrite it."""
    from safetensors.numpy import save

    pol = _policy()
    ts = pol.tensors()
    if tensors is not None:
        tensors(ts)
    st = {k: v for k, v in {**pol.settings(), **(settings or {})}.items() if v is not None}
    md = {"format": "llpl-policy", "format_version": version, "settings": json.dumps(st), "meta": "{}"}
    md.update(fields or {})
    md["sha256"] = tensors_sha256(ts, None if version == "1" else md)
    return save(ts, md)


def _rebuilt(data: bytes, edit) -> bytes:
    """The file with its JSON header edited (tensor bytes unchanged)."""
    (n,) = struct.unpack("<Q", data[:8])
    header = edit(json.loads(data[8 : 8 + n]))
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + data[8 + n :]


def test_a_changed_setting_fails_the_hash_check():
    """The sha256 covered the tensors only: a steer_max of -0.5 (every command flipped) loaded silently."""
    data = _policy().to_bytes()
    assert _header(data)["__metadata__"]["format_version"] == "2"

    def flip(h):
        st = json.loads(h["__metadata__"]["settings"])
        h["__metadata__"]["settings"] = json.dumps({**st, "steer_max": -st["steer_max"]})
        return h

    with pytest.raises(PolicyFileError, match="p.safetensors: sha256 of the tensors and header"):
        Policy.from_bytes(_rebuilt(data, flip), "p.safetensors")
    with pytest.raises(PolicyFileError, match="sha256"):  # the free-form meta too (it names the vehicle)
        Policy.from_bytes(
            _rebuilt(data, lambda h: {**h, "__metadata__": {**h["__metadata__"], "meta": "{}"}})
        )


def test_format_1_files_still_load_and_newer_formats_are_refused():
    pol = _policy()
    old = Policy.from_bytes(_file(version="1"), "old.safetensors")  # sha256 of the tensors only
    s = np.random.default_rng(5).normal(0, 1, size=(10, 4))
    np.testing.assert_array_equal(old.predict(s), pol.predict(s))
    assert old.steer_max == pol.steer_max and old.window == pol.window
    # a format 1 file's settings are outside its hash, but their values are still checked
    with pytest.raises(PolicyFileError, match="old.safetensors: field 'settings.steer_max' is -0.5"):
        Policy.from_bytes(_file(version="1", settings={"steer_max": -0.5}), "old.safetensors")
    with pytest.raises(PolicyFileError, match="'format_version' is '3', newer than this llpl reads"):
        Policy.from_bytes(_file(version="3"))
    with pytest.raises(PolicyFileError, match="'format_version' is None"):
        Policy.from_bytes(
            _rebuilt(pol.to_bytes(), lambda h: {**h, "__metadata__": {"format": "llpl-policy"}})
        )


def _nan_weight(t):
    t["net.body.0.weight"][0, 0] = np.nan


@pytest.mark.parametrize(
    "kw, message",
    [
        (
            {"settings": {"steer_max": None}},
            "field 'settings.steer_max' is None, expected a number in (0, 1.5] rad",
        ),
        ({"settings": {"steer_max": -0.5}}, "field 'settings.steer_max' is -0.5"),
        ({"settings": {"steer_max": float("nan")}}, "field 'settings.steer_max' is nan"),
        ({"settings": {"window": 0.0}}, "field 'settings.window' is 0.0"),
        ({"settings": {"window": "0.3"}}, "field 'settings.window' is '0.3'"),
        # resealed files that had loaded and driven 100 % out of distribution or lost the path
        (
            {"settings": {"window": 1e6}},
            "field 'settings.window' is 1000000.0, expected a number in (0, 2] s",
        ),
        (
            {"settings": {"steer_max": 57.3}},
            "field 'settings.steer_max' is 57.3, expected a number in (0, 1.5]",
        ),
        (
            {"tensors": lambda t: t.update({"norm.lo": t["norm.hi"] + 1.0})},
            "tensors 'norm.lo' and 'norm.hi' are no range (lo above hi",
        ),
        ({"settings": {"hidden": 5}}, "field 'settings.hidden' is 5, expected a list of layer widths"),
        ({"settings": {"hidden": [64, 32]}}, "tensor 'net.body.2.weight' is float32 (64, 64), expected"),
        (
            {"settings": {"hidden": [10**9]}},
            "tensor 'net.body.4.bias' does not fit the network of 'settings.hidden' [1000000000]",
        ),
        ({"settings": {"hidden": [64]}}, "tensor 'net.body.4.bias' does not fit the network"),
        ({"settings": {"activation": "relu"}}, "field 'settings.activation' is 'relu', expected 'tanh'"),
        ({"fields": {"settings": "[1, 2]"}}, "field 'settings' is a JSON list, expected an object"),
        ({"fields": {"settings": "{"}}, "field 'settings' is not valid JSON"),
        ({"fields": {"meta": "[1, 2]"}}, "field 'meta' is a JSON list, expected an object"),
        (
            {"tensors": lambda t: t.__setitem__("norm.std", np.zeros(4))},
            "tensor 'norm.std' holds a value <= 0",
        ),
        ({"tensors": lambda t: t["norm.std"].__setitem__(1, np.inf)}, "tensor 'norm.std' holds a non-finite"),
        ({"tensors": _nan_weight}, "tensor 'net.body.0.weight' holds a non-finite value"),
        ({"tensors": lambda t: t.pop("norm.mean")}, "tensor 'norm.mean' is missing"),
        (
            {"tensors": lambda t: t.__setitem__("norm.mean", np.zeros(3))},
            "tensor 'norm.mean' is float64 (3,)",
        ),
        (
            {"tensors": lambda t: t.__setitem__("norm.lo", np.zeros(4, np.int64))},
            "tensor 'norm.lo' is int64 (4,), expected floating point (4,)",
        ),
    ],
)
def test_a_consistent_file_with_bad_settings_or_tensors_is_refused_naming_the_field(kw, message):
    """A rewrite that keeps the hash consistent: these loaded silently (a negative steer_max, NaN weights,
    std 0) or raised KeyError / TypeError / a broadcast ValueError."""
    with pytest.raises(PolicyFileError, match="^p.safetensors: " + re.escape(message)):
        Policy.from_bytes(_file(**kw), "p.safetensors")


def _first_tensor(h, edit):
    name = next(k for k in h if k != "__metadata__")
    h[name] = edit(h[name])
    return h


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda h: [1, 2], "header is a JSON list, expected an object"),
        (lambda h: "x", "header is a JSON str, expected an object"),
        (
            lambda h: _first_tensor(h, lambda e: {k: v for k, v in e.items() if k != "data_offsets"}),
            "field 'data_offsets' is None, expected two byte offsets",
        ),
        (
            lambda h: _first_tensor(h, lambda e: {**e, "data_offsets": ["a", "b"]}),
            "'data_offsets' is ['a', 'b']",
        ),
        (lambda h: _first_tensor(h, lambda e: 7), "field 'data_offsets' is None"),
        (lambda h: {**h, "__metadata__": [1]}, "field '__metadata__' is a JSON list, expected an object"),
        (
            lambda h: {**h, "__metadata__": {**h["__metadata__"], "format_version": 2}},
            "field 'format_version' is 2, expected a string",
        ),
    ],
)
def test_a_malformed_header_is_refused_naming_the_field(edit, message):
    """These raised AttributeError, KeyError, TypeError or int()'s ValueError."""
    with pytest.raises(PolicyFileError, match="^p.safetensors: .*" + re.escape(message)):
        Policy.from_bytes(_rebuilt(_policy().to_bytes(), edit), "p.safetensors")


def test_simulate_with_a_bad_policy_file_prints_the_error(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(_file(settings={"steer_max": None}))
    r = CliRunner().invoke(app, ["simulate", "--controller", str(bad), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "error:" in r.output and "settings.steer_max" in r.output, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
