"""Safe configuration loading: TOML (standard library `tomllib`) or JSON into the project's frozen config
dataclasses, with a schema.

Nothing here executes code from a file: TOML and JSON are data-only formats (no YAML tags, no pickle). The
schema is the dataclass itself plus `RANGES` (limits per `Class.field`):

- an unknown key is an error naming its key path (`lifelong.agem.lrr`), with the known keys listed;
- a value of the wrong type (a string for a float, a float for an int, a bool for a number) is an error;
- a value outside its range is an error naming the key path and the range;
- null (JSON's; TOML has none) is an error where the setting's default is not None: `render_toml` could
  not write it back, and it would read back as the default;
- whatever the dataclass's own `__post_init__` refuses is re-raised with the key path in front.

No setting of a config is a path (the knowledge store refuses its own files resolving outside its folder).

`ConfigError` is a ValueError, so the CLI reports it like any other bad input.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
import types
import typing
from pathlib import Path as FsPath

INF = math.inf


class ConfigError(ValueError):
    """A config file or value that does not fit the schema; the message names the file and the key path."""


# Class.field -> (lo, hi, lo_open, hi_open): the allowed interval. Limits are physical or algorithmic:
# a tolerance is a share, a period is positive, a learning rate is positive and below 1.
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    # learn.lifelong
    "LifelongConfig.t_update": (0.0, INF, True, False),  # [s]
    "LifelongConfig.min_samples": (1, INF, False, True),
    "LifelongConfig.holdout_fraction": (0.0, 1.0, False, True),
    "LifelongConfig.holdout_block": (0.0, INF, True, True),  # [s]
    "LifelongConfig.memory_fraction": (0.0, 1.0, False, False),
    "LifelongConfig.eta_D": (0.0, INF, True, True),
    "LifelongConfig.eta_M": (0.0, INF, True, True),
    "LifelongConfig.road_tol": (0.0, 10.0, False, False),  # a share of the parent's drive's mean |e_lat|
    "EvolveConfig.iterations": (0, 1000, False, False),
    "EvolveConfig.closed_loop_tol": (-1.0, 10.0, True, False),  # negative: the candidate must be better
    "EvolveConfig.closed_loop_abs": (0.0, 10.0, False, False),  # [m]
    # policy.controller
    "TargetConfig.lookahead": (0.0, 10.0, False, False),  # [s]
    "TargetConfig.min_lookahead": (0.0, 100.0, False, False),  # [m]
    "TargetConfig.predict": (0.0, 2.0, False, False),  # [s]
    "TargetConfig.extrapolate": (0.0, 10.0, False, False),
    "TargetConfig.flatten_margin": (0.0, 100.0, False, False),  # [std]
    "TargetConfig.slip_filter": (0.0, 10.0, False, False),  # [s]
    # learn.agem
    "AgemConfig.epochs": (0, 10_000, False, False),
    "AgemConfig.batch_size": (1, 1 << 20, False, False),
    "AgemConfig.memory_batch_size": (1, 1 << 20, False, False),
    "AgemConfig.lr": (0.0, 1.0, True, False),
    "AgemConfig.weight_decay": (0.0, 1.0, False, False),
    # learn.imitation
    "ILConfig.lr": (0.0, 1.0, True, False),
    "ILConfig.batch": (1, 1 << 20, False, False),
    "ILConfig.max_epochs": (1, 100_000, False, False),
    "ILConfig.patience": (1, 100_000, False, False),
    "ILConfig.stride": (1, 1000, False, False),
    "ILConfig.val_fraction": (0.0, 1.0, True, True),
    "ILConfig.block": (0.0, INF, True, True),  # [s]
    "ILConfig.weight_decay": (0.0, 1.0, False, False),
    "ILConfig.monotone": (0.0, 1e6, False, False),
    "ILConfig.monotone_extent": (0.0, 10.0, False, False),
    # learn.gate
    "GateConfig.overall_rel_tol": (0.0, 1.0, False, False),
    "GateConfig.overall_abs_tol": (0.0, 1.0, False, False),  # [rad^2]
    "GateConfig.memory_rel_tol": (0.0, 1.0, False, False),
    "GateConfig.slice_rel_tol": (0.0, 10.0, False, False),
    "GateConfig.slice_abs_tol": (0.0, 1.0, False, False),  # [rad^2]
    "GateConfig.min_slice_samples": (1, INF, False, True),
    "GateConfig.min_speed": (0.0, 80.0, True, False),  # [m/s]
    "GateConfig.steer_margin": (0.0, 0.1, False, False),  # [rad]
}


def _where(file, path: str) -> str:
    return f"{file}: key '{path}'" if path else f"{file}"


def _in_range(value: float, spec: tuple[float, float, bool, bool]) -> bool:
    lo, hi, lo_open, hi_open = spec
    above = value > lo if lo_open else value >= lo
    below = value < hi if hi_open else value <= hi
    return above and below


def _range_text(spec) -> str:
    lo, hi, lo_open, hi_open = spec
    bound = lambda x: str(int(x)) if math.isfinite(x) and float(x).is_integer() else f"{x:g}"  # noqa: E731
    return f"{'(' if lo_open else '['}{bound(lo)}, {bound(hi)}{')' if hi_open else ']'}"


def _convert(value, tp, file, path: str):
    """value (from TOML/JSON) -> an instance of the annotation tp, or ConfigError naming the key path."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, file, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{_where(file, path)}: {value!r} fits no type")
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, file, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{_where(file, path)}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], file, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{_where(file, path)}: expected {len(args)} entries, got {len(value)}")
        return tuple(
            _convert(v, a, file, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_where(file, path)}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_where(file, path)}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{_where(file, path)}: expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{_where(file, path)}: NaN is not a setting")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_where(file, path)}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{_where(file, path)}: type {tp} cannot be read from a config file")


def _field_default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _build(cls, data, file, path: str = "", base=None):
    """A frozen dataclass `cls` from a mapping, checking keys, types and RANGES. Keys the mapping leaves out
    keep `base`'s values (None: the class defaults). A nested table overrides its field's default in the
    enclosing class, not the nested class's own defaults: `[lifelong.agem] epochs = 5` changes the epochs
    of the lineage's A-GEM settings and keeps the rest of them."""
    if not isinstance(data, dict):
        raise ConfigError(f"{_where(file, path)}: expected a table of {cls.__name__} settings, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(
            f"{file}: unknown key '{key}' (known keys of {cls.__name__}: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, value in data.items():
        key = f"{path}.{name}" if path else name
        default = getattr(base, name) if base is not None else _field_default(fields[name])
        if value is None and default is not None:
            raise ConfigError(
                f"{file}: key '{key}' is null, but its default is {default!r}, not unset: give a value, or "
                "leave the key out for the default"
            )
        if isinstance(value, dict) and dataclasses.is_dataclass(default) and not isinstance(default, type):
            v = _build(type(default), value, file, key, base=default)
        else:
            v = _convert(value, hints[name], file, key)
        spec = RANGES.get(f"{cls.__name__}.{name}")
        if spec is not None and isinstance(v, int | float) and not isinstance(v, bool):
            if not _in_range(v, spec):
                raise ConfigError(f"{file}: key '{key}' = {v!r} is outside {_range_text(spec)}")
        kwargs[name] = v
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (ValueError, TypeError) as e:  # the dataclass's own checks (__post_init__)
        raise ConfigError(f"{_where(file, path)}: {e}") from e


def read_config_file(file: str | os.PathLike) -> dict:
    """The raw table of a .toml or .json file (data only: no code runs)."""
    fn = FsPath(file)
    if not fn.is_file():
        raise ConfigError(f"{fn}: no such config file")
    suffix = fn.suffix.lower()
    try:
        if suffix == ".toml":
            with fn.open("rb") as f:
                data = tomllib.load(f)
        elif suffix == ".json":
            data = json.loads(fn.read_text(encoding="utf-8"))
        else:
            raise ConfigError(f"{fn}: a config is .toml or .json, not {suffix or 'a file without suffix'}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{fn}: not valid {suffix[1:].upper()}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{fn}: the top level must be a table")
    return data


def load_config(file: str | os.PathLike, schema: dict[str, type]) -> dict:
    """Sections of a config file as dataclass instances: schema maps a top-level key to its dataclass, e.g.
    {"lifelong": LifelongConfig, "gate": GateConfig}. Missing sections get the dataclass defaults; unknown
    sections and keys, wrong types and out-of-range values are ConfigErrors naming the key path."""
    data = read_config_file(file)
    unknown = [k for k in data if k not in schema]
    if unknown:
        nested = [f"[{n}.{unknown[0]}]" for n, c in schema.items() if unknown[0] in _field_names(c)]
        hint = f"; did you mean {nested[0]}?" if nested else ""
        raise ConfigError(
            f"{file}: unknown section '{unknown[0]}' (known: {', '.join(sorted(schema))}){hint}"
        )
    return {name: _build(cls, data.get(name, {}), file, name) for name, cls in schema.items()}


def _field_names(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def learn_schema() -> dict[str, type]:
    """The sections `llpl train --config` and `llpl evolve --config` read (the gate's settings are the
    lineage's: `[lifelong.gate]`)."""
    from llpl.learn.imitation import ILConfig
    from llpl.learn.lifelong import EvolveConfig, LifelongConfig

    return {"il": ILConfig, "lifelong": LifelongConfig, "evolve": EvolveConfig}


# ------------------------------------------------------------------------------------------------ writing
def _field_notes(cls) -> dict[str, str]:
    """Each field's note from the class's source: its trailing comment, else the first sentence of the
    comment block above it."""
    import inspect
    import re

    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    notes, block = {}, []
    for line in lines[1:]:
        text = line.strip()
        if text.startswith("#"):
            block.append(text.lstrip("# ").strip())
            continue
        m = re.match(r"([A-Za-z_]\w*)\s*:[^#]*?(#\s*(.*))?$", text)
        if m and not text.startswith(("def ", "@")):
            if m.group(3):
                notes[m.group(1)] = m.group(3).strip()
            elif block:
                first = " ".join(block)
                notes[m.group(1)] = re.split(r"\. (?=[A-Z])", first, maxsplit=1)[0].rstrip(".")
        block = []
    return notes


def _toml_value(v) -> str | None:
    """v as a TOML value, or None where TOML has none (None, or a type config files do not hold)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, tuple | list):
        items = [_toml_value(x) for x in v]
        return None if any(i is None for i in items) else "[" + ", ".join(items) + "]"
    return None


def render_toml(sections: dict[str, object], header: str = "") -> str:
    """Settings as a TOML file that `load_config` reads back to the same values: `sections` maps a
    top-level key to a dataclass instance; a nested dataclass is a subtable ([lifelong.agem]); every key
    has its field's note and allowed range as a comment. A field's note is its class's source comment, which
    may describe that class's own default: where the value written is another (a lineage's gate settings),
    the comment says whose note it is and on which default. A setting that is None is written commented out
    (TOML has no null), so it reads back as its field's default (`_build` refuses a null whose default is
    not None, so that is the value it had)."""
    out: list[str] = [f"# {line}".rstrip() for line in header.splitlines()] + ([""] if header else [])

    def table(name: str, obj, note: str = "") -> None:
        cls = type(obj)
        notes = _field_notes(cls)
        if note:
            out.append(f"# {note}")
        out.append(f"[{name}]")
        nested = []
        for f in dataclasses.fields(cls):
            if not f.init:
                continue
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v) and not isinstance(v, type):
                nested.append((f"{name}.{f.name}", v, notes.get(f.name, "")))
                continue
            text = _toml_value(v)
            spec = RANGES.get(f"{cls.__name__}.{f.name}")
            note, own = notes.get(f.name, ""), _field_default(f)
            if note and v != own:  # the note may be about the class's own default, not this value
                note += f" ({cls.__name__}'s note, on its own default {_toml_value(own) or 'unset'})"
            comment = "; ".join(x for x in (note, spec and f"in {_range_text(spec)}") if x)
            if text is None:  # None, or a value no config file holds (a callable): not a key to write
                if v is None:
                    out.append(f"# {f.name} = ...  # unset" + (f"; {comment}" if comment else ""))
                continue
            out.append(f"{f.name} = {text}" + (f"  # {comment}" if comment else ""))
        out.append("")
        for sub, v, note in nested:
            table(sub, v, note)

    for name, obj in sections.items():
        table(name, obj)
    return "\n".join(out)
