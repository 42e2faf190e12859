"""Safe config loading (llpl.config): TOML/JSON into the frozen config dataclasses, schema-checked, with
key paths in every error."""

from dataclasses import replace

import pytest

from llpl.config import ConfigError, learn_schema, load_config
from llpl.learn.agem import AgemConfig
from llpl.learn.gate import GateConfig
from llpl.learn.lifelong import LifelongConfig


def _write(tmp_path, name, text):
    fn = tmp_path / name
    fn.write_text(text)
    return fn


def _load(tmp_path, cls, data: dict):
    """One dataclass from a mapping, through a JSON config file of one section (what load_config reads)."""
    import json

    return load_config(_write(tmp_path, "one.json", json.dumps({"x": data})), {"x": cls})["x"]


def test_toml_loads_into_frozen_nested_dataclasses(tmp_path):
    fn = _write(tmp_path, "c.toml", '[lifelong]\nmethod = "lll"\nt_update = 50\n[lifelong.agem]\nepochs = 5\n'
                '[lifelong.gate]\nspeed_edges = [0.0, 10.0, 20.0]\n')  # fmt: skip
    cfg = load_config(fn, learn_schema())
    default_gate = LifelongConfig().gate
    assert cfg["lifelong"] == LifelongConfig(
        method="lll", t_update=50.0, agem=AgemConfig(epochs=5),
        gate=replace(default_gate, speed_edges=(0.0, 10.0, 20.0)),
    )  # fmt: skip
    assert isinstance(cfg["lifelong"].t_update, float)  # an integer in the file is a float setting
    # the keys the file leaves out keep the lineage's gate defaults, not GateConfig's own
    assert cfg["lifelong"].gate.slice_abs_tol == default_gate.slice_abs_tol != GateConfig().slice_abs_tol
    with pytest.raises(AttributeError):  # frozen
        cfg["lifelong"].method = "il"


def test_the_controllers_target_is_an_evolve_setting(tmp_path):
    from llpl.policy.controller import TargetConfig

    fn = _write(tmp_path, "c.toml", "[evolve.target]\npredict = 0.3\ncourse_frame = false\n")
    assert load_config(fn, learn_schema())["evolve"].target == TargetConfig(predict=0.3, course_frame=False)
    fn = _write(tmp_path, "f.toml", "[evolve.target]\nslip_filter = 0.1\n")
    assert load_config(fn, learn_schema())["evolve"].target == TargetConfig(slip_filter=0.1)


def test_the_closed_loop_tolerance_may_ask_for_a_gain_or_take_a_tie(tmp_path):
    from llpl.learn.lifelong import EvolveConfig

    assert EvolveConfig().closed_loop_tol < 0  # the default asks the candidate to drive better
    for tol in (-0.01, 0.0):
        fn = _write(tmp_path, "c.toml", f"[evolve]\nclosed_loop_tol = {tol}\n")
        assert load_config(fn, learn_schema())["evolve"].closed_loop_tol == tol


def test_json_and_toml_give_the_same_config(tmp_path):
    a = load_config(_write(tmp_path, "a.json", '{"lifelong": {"agem": {"lr": 0.001}}}'), learn_schema())
    b = load_config(_write(tmp_path, "b.toml", "[lifelong.agem]\nlr = 0.001\n"), learn_schema())
    assert a == b


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[lifelong.agem]\nlrr = 0.1\n", "unknown key 'lifelong.agem.lrr'"),
        ("[lifelong]\nholdout_fraction = 1.0\n", "'lifelong.holdout_fraction' = 1.0 is outside [0, 1)"),
        ("[lifelong.agem]\nlr = 0.0\n", "'lifelong.agem.lr' = 0.0 is outside (0, 1]"),
        ("[il]\nmax_epochs = 2.5\n", "'il.max_epochs': expected an integer"),
        ("[lifelong.gate]\noverall_rel_tol = true\n", "'lifelong.gate.overall_rel_tol': expected a number"),
        ("[lifelong.gate]\nspeed_edges = [0.0, 'x']\n", "'lifelong.gate.speed_edges[1]': expected a number"),
        (
            "[lifelong.gate]\nspeed_edges = [10.0, 0.0]\n",
            "key 'lifelong.gate': speed_edges must be increasing",
        ),
        (
            "[gate]\noverall_rel_tol = 0.1\n",
            "unknown section 'gate' (known: evolve, il, lifelong); did you mean [lifelong.gate]?",
        ),
        ("[lifelong]\nmethod = 'magic'\n", "key 'lifelong': method must be one of"),
        ("[evolve.target]\npredict = 5.0\n", "'evolve.target.predict' = 5.0 is outside [0, 2]"),
        ("[evolve.target]\nslip_filter = -0.1\n", "'evolve.target.slip_filter' = -0.1 is outside [0, 10]"),
        ("[lifelong]\nroad_tol = -0.01\n", "'lifelong.road_tol' = -0.01 is outside [0, 10]"),
        # a negative closed-loop tolerance asks for a gain (the default); -1 would ask for a perfect drive
        ("[evolve]\nclosed_loop_tol = -1.0\n", "'evolve.closed_loop_tol' = -1.0 is outside (-1, 10]"),
        ("[nope]\n", "unknown section 'nope'"),
        ("lifelong = 3\n", "'lifelong': expected a table of LifelongConfig settings"),
    ],
)
def test_bad_configs_are_refused_with_the_key_path(tmp_path, text, message):
    fn = _write(tmp_path, "bad.toml", text)
    with pytest.raises(ConfigError) as e:
        load_config(fn, learn_schema())
    assert message in str(e.value) and str(fn) in str(e.value)


def test_a_null_is_refused_where_the_default_is_a_value(tmp_path):
    """JSON's null where the setting's default is not None would be written back unset and read back as the
    default: refused with the key path. Where the default is None, null is that default."""
    null = '{"lifelong": {"gate": {"memory_rel_tol": null}}}'
    with pytest.raises(
        ConfigError, match="key 'lifelong.gate.memory_rel_tol' is null, but its default is 0.25"
    ):
        load_config(_write(tmp_path, "n.json", null), learn_schema())
    cfg = load_config(_write(tmp_path, "ok.json", '{"lifelong": {"eta_D": null}}'), learn_schema())
    assert cfg["lifelong"].eta_D is None


def test_nan_and_non_data_formats_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="NaN is not a setting"):
        nan = '{"lifelong": {"gate": {"slice_rel_tol": NaN}}}'
        load_config(_write(tmp_path, "n.json", nan), learn_schema())
    with pytest.raises(ConfigError, match=".toml or .json"):
        load_config(
            _write(tmp_path, "c.yaml", "lifelong: !!python/object/apply:os.system [id]"), learn_schema()
        )
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "c.toml", "[lifelong\n"), learn_schema())
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml", learn_schema())


def test_llpl_evolve_and_train_refuse_a_bad_config_with_the_key_path(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.data.logs import write_log
    from llpl.reliability.corpus import good_log

    write_log(good_log(), tmp_path / "demo.parquet")
    bad = _write(tmp_path, "bad.toml", "[lifelong.agem]\nlrr = 1\n")
    args = ["evolve", "--policy", str(tmp_path / "p.safetensors"), "--logs", str(tmp_path / "demo.parquet"),
            "--config", str(bad), "--out", str(tmp_path / "o")]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "lifelong.agem.lrr" in r.output
    r = CliRunner().invoke(app, [*args[:5], "--update", "replay", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "update must be one of" in r.output
    r = CliRunner().invoke(app, [*args[:5], "--update", "best", "--no-gate", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "needs the gate" in r.output
    bad = _write(tmp_path, "bad2.toml", "[il]\nmax_epochs = 0\n")
    r = CliRunner().invoke(app, ["train", "--logs", str(tmp_path / "demo.parquet"), "--out",
                                 str(tmp_path / "p.safetensors"), "--config", str(bad)])  # fmt: skip
    assert r.exit_code == 2 and "il.max_epochs" in r.output


def test_a_nested_table_overrides_its_fields_default_not_the_nested_class_defaults(tmp_path):
    from dataclasses import dataclass, field

    @dataclass(frozen=True)
    class Inner:
        a: int = 1
        b: int = 1

    @dataclass(frozen=True)
    class Outer:
        inner: Inner = field(default_factory=lambda: Inner(a=2))
        other: Inner = Inner(b=7)

    assert _load(tmp_path, Outer, {"inner": {"b": 3}}).inner == Inner(a=2, b=3)
    assert _load(tmp_path, Outer, {"other": {"a": 5}}).other == Inner(a=5, b=7)
    assert _load(tmp_path, Outer, {}) == Outer()
    with pytest.raises(ConfigError, match="inner.c"):
        _load(tmp_path, Outer, {"inner": {"c": 1}})
    # the lineage's A-GEM settings: one key changed, the others are the lineage's
    agem = _load(tmp_path, LifelongConfig, {"agem": {"epochs": 5}}).agem
    assert agem == replace(LifelongConfig().agem, epochs=5)


def _settings_equal_after_a_round_trip(tmp_path, settings):
    from llpl.config import render_toml

    fn = _write(tmp_path, "round.toml", render_toml(settings, "a header\nof two lines"))
    assert fn.read_text().startswith("# a header\n# of two lines\n")
    return load_config(fn, learn_schema()) == settings


def test_rendered_defaults_read_back_as_the_defaults(tmp_path):
    defaults = {n: c() for n, c in learn_schema().items()}
    assert _settings_equal_after_a_round_trip(tmp_path, defaults)


def test_rendered_settings_read_back_as_themselves(tmp_path):
    from llpl.learn.imitation import ILConfig
    from llpl.learn.lifelong import EvolveConfig
    from llpl.policy.controller import TargetConfig

    gate = replace(LifelongConfig().gate, memory_rel_tol=0.1, speed_edges=(0.0, 10.0, float("inf")))
    settings = {
        "il": ILConfig(lr=1e-4, hidden=(32, 16), monotone=0.0),
        "lifelong": LifelongConfig(method="lll", t_update=60.0, eta_D=0.3, update="best", gate=gate,
                                   agem=AgemConfig(optimiser="adam")),
        "evolve": EvolveConfig(iterations=5, update_every="section", target=TargetConfig(predict=0.35)),
    }  # fmt: skip
    assert _settings_equal_after_a_round_trip(tmp_path, settings)


def test_rendered_keys_carry_their_meaning_and_range():
    from llpl.config import render_toml

    text = render_toml({n: c() for n, c in learn_schema().items()})
    lines = text.splitlines()
    assert "[lifelong.gate]" in lines and "[evolve.target]" in lines and "[gate]" not in lines
    assert "holdout_fraction = 0.2  # share of D_i held out for the gate (time blocks); in [0, 1)" in lines
    assert "batch = 256  # minibatch size [samples]; in [1, 1048576]" in lines
    assert any(line.startswith("# eta_D = ...  # unset; eq. (13) screening threshold") for line in lines)
    assert "speed_edges = [0.0, 7.5, 12.5, 17.5, inf]  # [m/s]" in lines
    # the lineage's gate differs from GateConfig's own defaults: a note about those says so
    assert ("slice_abs_tol = 1e-05  # ... and more than (1 mrad)^2 [rad^2] (GateConfig's note, on its own "
            "default 1e-06); in [0, 1]") in lines  # fmt: skip
    assert 'slice_rel_tol = 0.25  # "markedly worse" on one slice: more than 25 % ...; in [0, 10]' in lines


def test_cli_config_prints_the_defaults_or_a_checked_file(tmp_path):
    import tomllib

    from typer.testing import CliRunner

    from llpl.cli import app

    r = CliRunner().invoke(app, ["config"])
    assert r.exit_code == 0, r.output
    assert sorted(tomllib.loads(r.output)) == ["evolve", "il", "lifelong"]
    fn = _write(tmp_path, "mine.toml", "[lifelong.gate]\nmemory_rel_tol = 0.5\n")
    r = CliRunner().invoke(app, ["config", str(fn)])
    assert r.exit_code == 0 and tomllib.loads(r.output)["lifelong"]["gate"]["memory_rel_tol"] == 0.5
    assert tomllib.loads(r.output)["lifelong"]["gate"]["slice_abs_tol"] == LifelongConfig().gate.slice_abs_tol
    r = CliRunner().invoke(app, ["config", str(_write(tmp_path, "bad.toml", "[gate]\nx = 1\n"))])
    assert r.exit_code == 2 and "did you mean [lifelong.gate]?" in " ".join(r.output.split())


def test_a_flag_given_on_the_command_line_wins_over_the_config_file(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.data import write_log
    from llpl.reliability.corpus import good_log

    write_log(good_log(), tmp_path / "demo.parquet")
    two = _write(tmp_path, "two.toml", "[il]\nmax_epochs = 2\nmonotone = 0.0\nblock = 2.0\n")
    train = ["train", "--logs", str(tmp_path / "demo.parquet"), "--out", str(tmp_path / "p.safetensors"),
             "--config", str(two)]  # fmt: skip
    r = CliRunner().invoke(app, train)
    assert r.exit_code == 0 and "after 2 epochs" in " ".join(r.output.split()), r.output
    r = CliRunner().invoke(app, [*train, "--max-epochs", "1"])
    assert r.exit_code == 0 and "after 1 epochs" in " ".join(r.output.split()), r.output
    # evolve: the file's update = 'best' with the flag's --no-gate is refused; with --update agem as well it
    # gets past the settings and fails on the missing policy file
    lll = _write(tmp_path, "lll.toml", "[lifelong]\nmethod = 'lll'\nupdate = 'best'\n")
    demo, nope = str(tmp_path / "demo.parquet"), str(tmp_path / "nope.safetensors")
    evolve = ["evolve", "--policy", nope, "--logs", demo, "--config", str(lll), "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(app, [*evolve, "--no-gate"])
    assert r.exit_code == 2 and "needs the gate" in r.output  # the file's 'best' with the flag's no gate
    r = CliRunner().invoke(app, [*evolve, "--update", "agem", "--no-gate"])
    flat = "".join(r.output.split())  # the console wraps a long path anywhere
    assert r.exit_code == 2 and "needs the gate" not in r.output and "nope.safetensors:nosuchpolicy" in flat
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_a_layer_width_that_is_not_a_positive_int_is_refused_before_any_training(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app

    for i, widths in enumerate(("[64, -3]", "[64, 0]", "[]")):
        bad = _write(tmp_path, f"h{i}.toml", f"[il]\nhidden = {widths}\n")
        r = CliRunner().invoke(app, ["config", str(bad)], terminal_width=200)
        assert r.exit_code == 2 and "hidden must list one or more layer widths" in r.output, r.output
    good = _write(tmp_path, "h.toml", "[il]\nhidden = [32, 32]\n")
    assert CliRunner().invoke(app, ["config", str(good)]).exit_code == 0


def test_rehearsal_layers_are_refused_rather_than_recorded_and_ignored(tmp_path):
    """Rehearsal continues from the incumbent's weights: `[lifelong.rehearsal] hidden` had been written to
    settings.toml and had changed nothing."""
    from typer.testing import CliRunner

    from llpl.cli import app

    bad = _write(tmp_path, "r.toml", "[lifelong.rehearsal]\nhidden = [32]\n")
    r = CliRunner().invoke(app, ["config", str(bad)], terminal_width=200)
    assert r.exit_code == 2 and "rehearsal continues from the incumbent's weights" in r.output, r.output


def test_a_config_nested_past_python_s_recursion_limit_is_named_not_a_traceback(tmp_path):
    fn = _write(tmp_path, "deep.json", "[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="deep.json: not valid JSON"):
        load_config(fn, learn_schema())
