"""The steering policy pi_theta(s) of eq. (8): a 2x64 tanh MLP on standardised features.

Three pieces:
- `PolicyNet` (torch): trained and updated (imitation, A-GEM). It sees *standardised* inputs
  z = (s - mean) / std and outputs steer_max * tanh(.), so its output can never leave the steering range.
- `Normaliser`: mean and std of the training features (stored with the weights, so a policy file is
  self-contained), plus what the policy learned from: the training range [lo, hi] of each feature, used to
  limit targets far off the path, and the cells of a grid over the standardised inputs that hold training
  samples (`cells`), with the range what the out-of-distribution flag looks at (`llpl.policy.safety`).
- `Policy`: net + normaliser + settings. `predict` (batches, torch) and `act` (one sample, compiled float64
  copy of the weights: a control step must cost microseconds; on one sample `predict` took 99 us and `act`
  4.9 us, one torch thread, hand-run).

Files are safetensors (never pickle): the tensors, and in the header metadata the settings, the free-form
meta and a sha256, checked on load. Format 2 (written now): the sha256 covers the tensors and every other
header field (settings, meta, format), so a damaged steer_max or window is refused like a damaged weight;
format 1 files (the sha256 of the tensors only) still load. Either way the header's structure and types
and the values are checked (steer_max and window within their ranges, std finite > 0, lo <= hi, every
tensor finite): a bad file raises `PolicyFileError` naming the field. `save` writes a temp file and
renames it (atomic).
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, replace
from pathlib import Path as FsPath

import numba
import numpy as np
import torch
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from llpl.data.features import DEFAULT_WINDOW, FEATURES, MAX_WINDOW
from llpl.data.schema import STEER_MAX_RANGE
from llpl.files import atomic_write

FORMAT = "llpl-policy"
FORMAT_VERSION = "2"  # 1: the sha256 covers the tensors only (still read); 2: and the header
MAX_HEADER_BYTES = 1 << 20  # a 2x64 policy's header is ~2 kB; anything near this is not a policy file
HIDDEN = (64, 64)  # the paper's network: two hidden layers of 64 units
CELL = 0.25  # edge of the coverage grid's cells over the standardised inputs [std]


class PolicyFileError(ValueError):
    """A policy file (or bytes) that is truncated, tampered with, oversized or not a policy."""


class PolicyNet(torch.nn.Module):
    """z (N, 4) standardised features -> delta (N,) [rad], |delta| < steer_max by construction."""

    def __init__(self, steer_max: float, n_in: int = len(FEATURES), hidden: tuple[int, ...] = HIDDEN):
        super().__init__()
        layers: list[torch.nn.Module] = []
        width = n_in
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.Tanh()]
            width = h
        layers.append(torch.nn.Linear(width, 1))
        self.body = torch.nn.Sequential(*layers)
        self.steer_max = float(steer_max)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.steer_max * torch.tanh(self.body(z).squeeze(-1))


@dataclass(frozen=True)
class Normaliser:
    """Feature standardisation z = (s - mean) / std and what the policy learned from: the training range
    [lo, hi] (raw units) and the coverage `cells`."""

    mean: np.ndarray  # (4,) in FEATURES order [m/s, rad/s, m, rad]
    std: np.ndarray  # (4,), > 0
    lo: np.ndarray  # (4,) smallest training value of each feature
    hi: np.ndarray  # (4,) largest
    # (K, 4) int16, sorted unique rows: the cells floor(z / CELL) that hold a training sample; None: not
    # known (a policy file from before they were kept), and the out-of-distribution flag has the range only
    cells: np.ndarray | None = None

    @staticmethod
    def fit(s: np.ndarray, min_std: float = 1e-6) -> Normaliser:
        s = np.asarray(s, dtype=float)
        if s.ndim != 2 or s.shape[1] != len(FEATURES) or len(s) < 2:
            raise ValueError(f"need samples of shape (N >= 2, {len(FEATURES)}), got {s.shape}")
        if not np.isfinite(s).all():
            row = int(np.argwhere(~np.isfinite(s))[0, 0])
            raise ValueError(f"non-finite feature value in row {row}")
        # a constant feature (e.g. one speed only) gets std `min_std` (1e-6) instead of a division by zero,
        # not a unit-ish scale: the OOD margin of 1 std is then 1e-6 raw units of it, so every request off
        # that one value is flagged out of distribution (and the clip holds the network's input at the value)
        with np.errstate(over="ignore"):  # an overflow is what the check below reports
            std = np.maximum(s.std(axis=0), min_std)
        if not np.isfinite(std).all():
            col = int(np.flatnonzero(~np.isfinite(std))[0])
            raise ValueError(f"feature '{FEATURES[col]}' is too large to standardise (its std overflows)")
        mean = s.mean(axis=0)
        return Normaliser(mean, std, s.min(axis=0), s.max(axis=0), coverage_cells((s - mean) / std))

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return (np.asarray(s, dtype=float) - self.mean) / self.std

    def widen(self, s: np.ndarray) -> Normaliser:
        """The same standardisation (the weights depend on it) with the range and the cells grown to cover
        the samples s (N, 4): what a policy learned from after it was also trained on s."""
        s = np.asarray(s, dtype=float)
        if len(s) == 0:
            return self
        cells = self.cells
        if cells is not None:
            cells = np.unique(np.concatenate([cells, coverage_cells(self(s))]), axis=0)
        return replace(self, lo=np.minimum(self.lo, s.min(axis=0)), hi=np.maximum(self.hi, s.max(axis=0)),
                       cells=cells)  # fmt: skip

    @property
    def z_lo(self) -> np.ndarray:  # training range in standardised units
        return (self.lo - self.mean) / self.std

    @property
    def z_hi(self) -> np.ndarray:
        return (self.hi - self.mean) / self.std


def coverage_cells(z: np.ndarray) -> np.ndarray:
    """The sorted unique cells floor(z / CELL) (K, 4) int16 that the standardised samples z (N, 4) fall in
    (finite samples only; a cell index is clamped to the int16 range)."""
    z = np.asarray(z, dtype=float)
    z = z[np.isfinite(z).all(axis=1)]
    k = np.clip(np.floor(z / CELL), -32768, 32767).astype(np.int16)
    return np.unique(k.reshape(-1, len(FEATURES)), axis=0)


class Policy:
    """A trained steering policy: `predict(s (N, 4)) -> (N,)`, `act(s (4,)) -> float` [rad]."""

    def __init__(
        self,
        net: PolicyNet,
        normaliser: Normaliser,
        window: float = DEFAULT_WINDOW,
        meta: dict | None = None,
    ):
        self.net = net.eval()
        self.normaliser = normaliser
        self.steer_max = net.steer_max
        self.window = float(window)  # dt of eq. (5) [s]: the features' window
        self.meta = dict(meta or {})
        self.refresh()

    def refresh(self) -> None:
        """Copy the torch weights into the numpy fast path (call after the net was trained in place)."""
        lin = [m for m in self.net.body if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            self._w = [m.weight.detach().double().numpy().copy() for m in lin]
            self._b = [m.bias.detach().double().numpy().copy() for m in lin]
        self._wt, self._bt = tuple(self._w), tuple(self._b)  # the compiled step takes tuples
        n = self.normaliser
        # mean, 1 / std and the training range in standardised units, as the rows of one array: the control
        # step takes them as one argument (`llpl.policy.controller.policy_step`)
        self._norm = np.stack([n.mean, 1.0 / n.std, n.z_lo, n.z_hi]).astype(float)
        self._mean, self._inv_std, self._z_lo, self._z_hi = self._norm

    # ------------------------------------------------------------------ inference
    def predict(self, s: np.ndarray) -> np.ndarray:
        """delta* = pi_theta(s), eq. (8), for a batch s (N, 4) -> (N,) [rad]."""
        z = torch.as_tensor(self.normaliser(np.atleast_2d(s)), dtype=torch.float32)
        with torch.no_grad():
            return self.net(z).double().numpy()

    def act(self, s: np.ndarray) -> float:
        """One sample through the float64 copy of the weights (compiled; agrees with predict to ~1e-6)."""
        return mlp_forward(
            (np.asarray(s, float) - self._mean) * self._inv_std, self._wt, self._bt, self.steer_max
        )

    def copy(self) -> Policy:
        return Policy.from_bytes(self.to_bytes())

    # ------------------------------------------------------------------ files
    def settings(self) -> dict:
        hidden = [m.out_features for m in self.net.body if isinstance(m, torch.nn.Linear)][:-1]
        return {
            "features": list(FEATURES),
            "hidden": hidden,
            "activation": "tanh",
            "output": "steer_max * tanh",
            "steer_max": self.steer_max,
            "window": self.window,
        }

    def tensors(self) -> dict[str, np.ndarray]:
        out = {f"net.{k}": v.detach().cpu().numpy().copy() for k, v in self.net.state_dict().items()}
        n = self.normaliser
        out.update({"norm.mean": n.mean, "norm.std": n.std, "norm.lo": n.lo, "norm.hi": n.hi})
        if n.cells is not None:
            out["norm.cells"] = n.cells
        return {k: np.ascontiguousarray(v) for k, v in out.items()}

    def to_bytes(self) -> bytes:
        tensors = self.tensors()
        metadata = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "settings": json.dumps(self.settings()),
            "meta": json.dumps(self.meta, default=str),
        }
        metadata["sha256"] = tensors_sha256(tensors, metadata)
        return _sorted_header(st_save(tensors, metadata))

    @staticmethod
    def from_bytes(data: bytes, source: str = "<bytes>") -> Policy:
        metadata = _checked_metadata(data, source)
        try:
            tensors = st_load(bytes(data))
        except Exception as exc:  # safetensors raises its own error types
            raise PolicyFileError(f"{source}: unreadable safetensors data ({exc})") from exc
        header = None if metadata["format_version"] == "1" else metadata  # format 1: the tensors only
        if tensors_sha256(tensors, header) != metadata.get("sha256"):
            covered = "tensors" if header is None else "tensors and header"
            raise PolicyFileError(f"{source}: sha256 of the {covered} does not match the header (corrupted?)")
        settings = _checked_settings(metadata, source)
        meta = _json_object(metadata, "meta", source, "{}")
        hidden = tuple(settings["hidden"])
        _check_tensors(tensors, hidden, source)
        net = PolicyNet(float(settings["steer_max"]), hidden=hidden)
        net.load_state_dict(
            {k[4:]: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith("net.")}
        )
        norm = Normaliser(*(tensors[f"norm.{k}"].astype(float) for k in ("mean", "std", "lo", "hi")))
        cells = tensors.get("norm.cells")
        if cells is not None:
            if cells.dtype != np.int16 or cells.ndim != 2 or cells.shape[1] != len(FEATURES):
                raise PolicyFileError(f"{source}: tensor 'norm.cells' is {cells.dtype} {cells.shape}, "
                                      f"expected int16 (K, {len(FEATURES)})")  # fmt: skip
            norm = replace(norm, cells=cells)
        return Policy(net, norm, float(settings["window"]), meta)

    def save(self, filename: str | FsPath) -> FsPath:
        """Atomic write: a temp file in the same folder, fsync, rename."""
        return atomic_write(filename, self.to_bytes())

    @staticmethod
    def load(filename: str | FsPath) -> Policy:
        fn = FsPath(filename)
        if not fn.is_file():
            raise FileNotFoundError(f"no policy file at {fn}")
        return Policy.from_bytes(fn.read_bytes(), str(fn))


@numba.njit(cache=True)
def mlp_forward(z, ws, bs, steer_max):
    """The network on one standardised input: tanh hidden layers, steer_max * tanh output [rad]."""
    h = z
    last = len(ws) - 1
    for i in range(len(ws)):
        h = np.dot(ws[i], h) + bs[i]
        if i < last:
            h = np.tanh(h)
    return steer_max * np.tanh(h[0])


def _sorted_header(data: bytes) -> bytes:
    """safetensors writes `__metadata__` from a Rust HashMap, in a different key order on every call: the
    same policy gave different bytes (and store sha256s). Rewrite the header with sorted metadata keys so a
    policy's file is a pure function of its content; the tensor bytes and their offsets are unchanged."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    h = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    h += b" " * (-len(h) % 8)  # safetensors aligns the tensor data to 8 bytes
    return struct.pack("<Q", len(h)) + h + data[8 + n :]


def tensors_sha256(tensors: dict[str, np.ndarray], header: dict[str, str] | None = None) -> str:
    """sha256 over name, dtype, shape and bytes of every tensor, in sorted name order; with `header` (format
    2), then over every header field but "sha256" itself, in sorted key order (key, length, value)."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    for key in sorted(header or {}):
        if key != "sha256":
            value = header[key].encode()
            h.update(f"{key}|{len(value)}|".encode() + value)
    return h.hexdigest()


def _checked_metadata(data: bytes, source: str) -> dict:
    """Parse the safetensors header ourselves first: refuse truncated data, oversized headers and a header of
    the wrong shape before handing anything to the parser. Layout: u64 little-endian header length, JSON
    header {tensor name: {dtype, shape, data_offsets}, "__metadata__": {str: str}}, tensor bytes."""
    if len(data) < 8:
        raise PolicyFileError(f"{source}: {len(data)} bytes, too short for a safetensors file (truncated?)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > MAX_HEADER_BYTES:
        raise PolicyFileError(f"{source}: header of {n} bytes exceeds the limit of {MAX_HEADER_BYTES}")
    if 8 + n > len(data):
        raise PolicyFileError(f"{source}: header says {n} bytes but the file ends first (truncated)")
    try:
        header = json.loads(data[8 : 8 + n])
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise PolicyFileError(f"{source}: header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise PolicyFileError(f"{source}: header is a JSON {type(header).__name__}, expected an object")
    ends = []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
        if not (
            isinstance(offsets, list)
            and len(offsets) == 2
            and all(type(o) is int and o >= 0 for o in offsets)
        ):
            raise PolicyFileError(f"{source}: tensor '{name}': field 'data_offsets' is {repr(offsets)[:40]}, "
                                  "expected two byte offsets")  # fmt: skip
        ends.append(offsets[1])
    need = 8 + n + max(ends, default=0)
    if len(data) != need:
        kind = "truncated" if len(data) < need else "has trailing bytes"
        raise PolicyFileError(f"{source}: {len(data)} bytes, expected {need}: file {kind}")
    metadata = header.get("__metadata__") or {}
    if not isinstance(metadata, dict):
        raise PolicyFileError(
            f"{source}: field '__metadata__' is a JSON {type(metadata).__name__}, expected an object"
        )
    for key, value in metadata.items():
        if not isinstance(value, str):
            raise PolicyFileError(f"{source}: field '{key}' is {repr(value)[:40]}, expected a string")
    if metadata.get("format") != FORMAT:
        raise PolicyFileError(f"{source}: field 'format' is {metadata.get('format')!r}, not {FORMAT!r}")
    version = metadata.get("format_version")
    if version not in ("1", FORMAT_VERSION):
        newer = version is not None and version.isdigit() and int(version) > int(FORMAT_VERSION)
        why = (
            f"newer than this llpl reads ({FORMAT_VERSION}): update llpl" if newer else "expected '1' or '2'"
        )
        raise PolicyFileError(f"{source}: field 'format_version' is {version!r}, {why}")
    return metadata


def _json_object(metadata: dict, key: str, source: str, default: str | None = None) -> dict:
    """The header field `key` parsed as a JSON object."""
    text = metadata.get(key, default)
    if text is None:
        raise PolicyFileError(f"{source}: field '{key}' is missing")
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise PolicyFileError(f"{source}: field '{key}' is not valid JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise PolicyFileError(f"{source}: field '{key}' is a JSON {type(value).__name__}, expected an object")
    return value


def _checked_settings(metadata: dict, source: str) -> dict:
    """The settings: the network `settings()` describes, a steer_max and window finite and > 0."""
    settings = _json_object(metadata, "settings", source)
    for key, want in (("features", list(FEATURES)), ("activation", "tanh"), ("output", "steer_max * tanh")):
        if settings.get(key) != want:
            raise PolicyFileError(
                f"{source}: field 'settings.{key}' is {settings.get(key)!r}, expected {want!r}"
            )
    hidden = settings.get("hidden")
    if not (isinstance(hidden, list) and hidden and all(type(h) is int and h >= 1 for h in hidden)):
        raise PolicyFileError(f"{source}: field 'settings.hidden' is {repr(hidden)[:40]}, "
                              "expected a list of layer widths >= 1")  # fmt: skip
    # the ranges a log's steer_max and a feature window may take (a steering limit in degrees: not a policy)
    for key, top, unit in (("steer_max", STEER_MAX_RANGE[1], "rad"), ("window", MAX_WINDOW, "s")):
        v = settings.get(key)
        if not (type(v) in (int, float) and 0 < v <= top):  # (NaN too)
            raise PolicyFileError(f"{source}: field 'settings.{key}' is {v!r}, expected a number in "
                                  f"(0, {top:g}] {unit}")  # fmt: skip
    return settings


def _check_tensors(tensors: dict[str, np.ndarray], hidden: tuple[int, ...], source: str) -> None:
    """Every tensor the network of `hidden` and the normaliser need, of its shape, floating point and finite,
    std > 0; no other net.* tensor."""
    d = len(FEATURES)
    want, width = {}, d
    for i, h in enumerate((*hidden, 1)):  # the body's Linear layers sit at 0, 2, 4, ... (Tanh between)
        want[f"net.body.{2 * i}.weight"], want[f"net.body.{2 * i}.bias"] = (h, width), (h,)
        width = h
    want.update({f"norm.{k}": (d,) for k in ("mean", "std", "lo", "hi")})
    extra = sorted(k for k in tensors if k.startswith("net.") and k not in want)
    if extra:
        raise PolicyFileError(f"{source}: tensor '{extra[0]}' does not fit the network of 'settings.hidden' "
                              f"{list(hidden)}")  # fmt: skip
    for name, shape in want.items():
        a = tensors.get(name)
        if a is None:
            raise PolicyFileError(f"{source}: tensor '{name}' is missing")
        if a.shape != shape or a.dtype.kind != "f":
            of = f" (the network of 'settings.hidden' {list(hidden)})" if name.startswith("net.") else ""
            raise PolicyFileError(
                f"{source}: tensor '{name}' is {a.dtype} {a.shape}, expected floating point {shape}{of}"
            )
        if not np.isfinite(a).all():
            raise PolicyFileError(f"{source}: tensor '{name}' holds a non-finite value (NaN or Inf)")
    if not (tensors["norm.std"] > 0).all():
        raise PolicyFileError(
            f"{source}: tensor 'norm.std' holds a value <= 0 ({tensors['norm.std'].tolist()})"
        )
    if not (
        tensors["norm.lo"] <= tensors["norm.hi"]
    ).all():  # the training range, which the targets are held to
        raise PolicyFileError(f"{source}: tensors 'norm.lo' and 'norm.hi' are no range (lo above hi: "
                              f"{tensors['norm.lo'].tolist()}, {tensors['norm.hi'].tolist()})")  # fmt: skip
