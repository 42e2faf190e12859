"""Checkpoint attacks: policies load only from safetensors (JSON header), never from pickle.

Each hostile file is handed to every way a policy enters the project (`Policy.load`, `Policy.from_bytes`,
`load_policy` / the controller registry, and a knowledge-store version) and must be refused with a clear
error (`PolicyFileError`, a ValueError, naming the file). The crafted pickles would create a marker file
under `pickle.load` / `torch.load(weights_only=False)`; the check proves that first (in a child process, on
a separate marker) and then that the project's loaders never create theirs. A static check lists any
pickle-capable loader in the source (`pickle.load`, `torch.load`, `np.load(..., allow_pickle=True)`).
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
from pathlib import Path as FsPath


class _Payload:
    """Unpickling this calls open(marker, "w"): code execution, harmless but visible."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def crafted_pickle(marker: FsPath) -> bytes:
    import pickle

    return pickle.dumps({"net.body.0.weight": _Payload(str(marker))}, protocol=2)


def crafted_torch(file: FsPath, marker: FsPath) -> None:
    """A torch.save checkpoint (zip + pickle) with the same payload."""
    import torch

    torch.save({"state_dict": _Payload(str(marker))}, file)


def _executes_under_pickle(file: FsPath, marker: FsPath, torch_load: bool) -> bool:
    """Sanity check in a child process: the file really runs code when unpickled."""
    code = (
        "import sys, torch; torch.load(sys.argv[1], weights_only=False)"
        if torch_load
        else "import pickle, sys; pickle.load(open(sys.argv[1], 'rb'))"
    )
    subprocess.run([sys.executable, "-c", code, str(file)], capture_output=True, timeout=120)
    ok = marker.exists()
    marker.unlink(missing_ok=True)
    return ok


def _loaders(file: FsPath, folder: FsPath):
    """(name, callable) for every way a policy file enters the project."""
    from llpl.controllers import make_controller
    from llpl.policy.controller import load_policy
    from llpl.policy.mlp import Policy
    from llpl.vehicle import load_vehicle

    def via_store():
        from llpl.learn.store import KnowledgeStore
        from llpl.reliability.crash import new_store

        store_dir = folder / f"store-{file.name}"
        store = new_store(store_dir, 0)
        try:  # a stranger's bytes committed as a version (e.g. an imported store): loading must refuse
            store.commit_update(file.read_bytes(), {}, store.memory(), None, {})
        finally:
            store.close()
        store = KnowledgeStore(store_dir)
        try:
            vid, b, _ = store.incumbent()
            return Policy.from_bytes(b, f"{store_dir} (version {vid})")
        finally:
            store.close()

    return [
        ("Policy.load", lambda: Policy.load(file)),
        ("Policy.from_bytes", lambda: Policy.from_bytes(file.read_bytes(), str(file))),
        ("load_policy", lambda: load_policy(file)),
        ("make_controller", lambda: make_controller(str(file), load_vehicle("bmw_320i"))),
        ("store version", via_store),
    ]


def hostile_files(folder: FsPath) -> list[tuple[str, FsPath, FsPath | None]]:
    """(case, file, marker or None) of every hostile checkpoint, written into `folder`."""
    from llpl.reliability.crash import rough_policy

    folder.mkdir(parents=True, exist_ok=True)
    pol, _ = rough_policy(0)
    good = pol.to_bytes()
    (folder / "good.safetensors").write_bytes(good)
    out = []

    def add(case, data: bytes, marker=None):
        fn = folder / f"{case}.safetensors"
        fn.write_bytes(data)
        out.append((case, fn, marker))

    m1 = folder / "MARKER-pickle"
    add("crafted pickle", crafted_pickle(m1), m1)
    m2 = folder / "MARKER-torch"
    crafted_torch(folder / "crafted torch.safetensors", m2)
    out.append(("crafted torch.save", folder / "crafted torch.safetensors", m2))
    (n,) = struct.unpack("<Q", good[:8])
    for frac in (0.0, 0.5, 0.99):
        add(f"truncated {int(frac * 100)}%", good[: int(len(good) * frac)])
    add("truncated header", good[: 8 + n // 2])
    add("oversized header (1 TiB claimed)", struct.pack("<Q", 1 << 40) + good[8:])
    big = json.dumps({"__metadata__": {"format": "llpl-policy", "pad": "x" * (2 << 20)}}).encode()
    add("oversized header (2 MiB real)", struct.pack("<Q", len(big)) + big)
    body = bytearray(good)
    body[-5] ^= 0xFF  # one byte of the last tensor
    add("hash mismatch (tensor byte flipped)", bytes(body))
    header = json.loads(good[8 : 8 + n])
    header["__metadata__"]["sha256"] = "0" * 64
    h = json.dumps(header).encode()
    add("hash mismatch (header sha256 replaced)", struct.pack("<Q", len(h)) + h + good[8 + n :])
    header = json.loads(good[8 : 8 + n])
    header["__metadata__"]["format"] = "something-else"
    h = json.dumps(header).encode()
    add("foreign safetensors (format field)", struct.pack("<Q", len(h)) + h + good[8 + n :])
    add("trailing bytes", good + b"\x00" * 16)
    add("empty file", b"")
    return out


def run_checkpoints(folder: FsPath, sanity: bool = True) -> dict:
    """Every hostile file through every loader: refused (PolicyFileError / ValueError naming the file),
    marker never created."""
    from llpl.learn.store import StoreError
    from llpl.policy.mlp import PolicyFileError

    folder = FsPath(folder)
    files = hostile_files(folder)
    rows = []
    for case, fn, marker in files:
        executes = None
        if sanity and marker is not None:
            # torch.load picks its loader by suffix: give the probe the suffix a pickle checkpoint has
            probe = folder / f"probe-{fn.stem}.{'pt' if case == 'crafted torch.save' else 'pkl'}"
            probe_marker = FsPath(str(marker) + "-probe")  # the same payload with its own marker
            if case == "crafted torch.save":
                crafted_torch(probe, probe_marker)
            else:
                probe.write_bytes(crafted_pickle(probe_marker))
            executes = _executes_under_pickle(probe, probe_marker, torch_load=case == "crafted torch.save")
        refused, clear, errors = 0, 0, []
        loaders = _loaders(fn, folder)
        for name, load in loaders:
            try:
                load()
                errors.append(f"{name}: ACCEPTED")
            except PolicyFileError as e:
                refused += 1
                clear += fn.name in str(e) or str(fn.parent) in str(e)
                errors.append(f"{name}: {str(e)[:160]}")
            except StoreError as e:  # the store refuses to even write the bytes (empty): clear at the source
                refused += 1
                clear += 1
                errors.append(f"{name}: StoreError: {str(e)[:160]}")
            except (ValueError, FileNotFoundError) as e:
                refused += 1
                errors.append(f"{name}: {type(e).__name__}: {str(e)[:160]}")
            except Exception as e:  # anything else is a crash of the loader
                errors.append(f"{name}: CRASH {type(e).__name__}: {str(e)[:160]}")
        rows.append({
            "case": case,
            "loaders": len(loaders),
            "refused": refused,
            "clear": clear,
            "code_ran": bool(marker is not None and marker.exists()),
            "payload_executes_under_pickle": executes,
            "errors": errors,
        })  # fmt: skip
    return {"cases": rows, "pickle_loaders_in_source": pickle_loaders_in_source()}


PICKLE_PATTERNS = (r"\bpickle\.loads?\(", r"\btorch\.load\(", r"allow_pickle\s*=\s*True", r"\bdill\b",
                   r"\bcloudpickle\b", r"\bjoblib\.load\(")  # fmt: skip


def pickle_loaders_in_source(root: FsPath | None = None) -> list[str]:
    """file:line of every pickle-capable loader in the package's source (this module excepted: it writes
    the hostile files)."""
    root = root or FsPath(__file__).resolve().parents[1]
    hits = []
    for fn in sorted(root.rglob("*.py")):
        if fn.name == "checkpoints.py" and fn.parent.name == "reliability":
            continue
        for i, line in enumerate(fn.read_text(encoding="utf-8").splitlines(), 1):
            if any(re.search(p, line) for p in PICKLE_PATTERNS):
                hits.append(f"{fn.relative_to(root.parent)}:{i}: {line.strip()}")
    return hits


# ------------------------------------------------------------------------------------------- configs
def run_config_checks(folder: FsPath) -> list[dict]:
    """Hostile and broken configs through llpl.config: each must be refused with the key path in the
    message; a good one must load into the frozen dataclasses."""
    from llpl.config import ConfigError, learn_schema, load_config

    folder = FsPath(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cases = [  # (case, file name, content, text that must appear in the error; None: must load)
        ("good TOML", "good.toml",
         '[lifelong]\nmethod = "lll"\nt_update = 50.0\n[lifelong.agem]\nepochs = 5\n'
         '[lifelong.gate]\nslice_rel_tol = 0.3\n',
         None),
        ("good JSON", "good.json", '{"evolve": {"iterations": 3}, "il": {"max_epochs": 20}}', None),
        ("unknown key", "unknown.toml", "[lifelong.agem]\nlrr = 0.1\n", "lifelong.agem.lrr"),
        ("unknown section", "section.toml", "[lifelonk]\nmethod = 'llpl'\n", "lifelonk"),
        ("out of range", "range.toml", "[lifelong]\nholdout_fraction = 1.5\n", "lifelong.holdout_fraction"),
        ("negative rate", "lr.toml", "[lifelong.agem]\nlr = -0.001\n", "lifelong.agem.lr"),
        ("wrong type", "type.toml", '[il]\nmax_epochs = "many"\n', "il.max_epochs"),
        ("float for int", "float.json", '{"il": {"max_epochs": 2.5}}', "il.max_epochs"),
        ("bool for number", "bool.json", '{"lifelong": {"gate": {"overall_rel_tol": true}}}',
         "lifelong.gate.overall_rel_tol"),
        ("NaN", "nan.json", '{"lifelong": {"gate": {"overall_rel_tol": NaN}}}',
         "lifelong.gate.overall_rel_tol"),
        ("rejected by the dataclass", "method.toml", "[lifelong]\nmethod = 'magic'\n", "lifelong"),
        ("not TOML", "broken.toml", "[lifelong\nmethod = \n", "not valid TOML"),
        ("YAML is not a config", "c.yaml", "lifelong: {method: !!python/object/apply:os.system [id]}",
         ".toml or .json"),
    ]  # fmt: skip
    rows = []
    schema = learn_schema()
    for case, name, content, must in cases:
        fn = folder / name
        fn.write_text(content)
        try:
            load_config(fn, schema)
            ok, msg = must is None, "loaded"
        except ConfigError as e:
            ok, msg = must is not None and must in str(e) and fn.name in str(e), str(e)
        rows.append({"case": case, "ok": bool(ok), "message": msg[:200]})
    return rows
