"""The paper's experiments (sec. IV), each a function returning data, and `reproduce()` that runs them all
and writes results.json, per-experiment JSON and the report.

Scales (measured wall times are in the report and the README):
- "quick": one seed, a 3-minute demonstration, shortened sections and few iterations (a smoke run);
- "default": 3 seeds, the paper's 10-minute demonstration, the full roads, shortened where the time budget
  of the 2-core machine forces it (say so in the report: fixed-scenario iterations, field-log minutes);
- "full": the paper's scale where it differs (36 min of field logs, 100 actor-critic iterations).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FsPath

from llpl.experiments import (
    curved_road,
    dlc_revisits,
    field_logs,
    fixed_scenario,
    paper,
    robustness,
    six_epochs,
)
from llpl.experiments.common import Setup, code_fingerprint, save_result, versions
from llpl.files import load_json, save_json, to_jsonable
from llpl.learn.imitation import ILConfig
from llpl.learn.lifelong import as_in_the_paper

# the gap variants: the same experiment from a demonstration at dlc_revisits.GAP_SPEEDS only (the test
# speed outside its range), so that the updates have something to learn (docs/results.md says why)
GAP_VARIANTS = {"dlc_gap": "dlc_revisits", "six_gap": "six_epochs"}
EXPERIMENTS = {
    "dlc_revisits": (dlc_revisits.RevisitConfig, dlc_revisits.run),
    "dlc_gap": (dlc_revisits.RevisitConfig, dlc_revisits.run),
    "robustness": (robustness.RobustnessConfig, robustness.run),
    "six_epochs": (six_epochs.SixEpochConfig, six_epochs.run),
    "six_gap": (six_epochs.SixEpochConfig, six_epochs.run),
    "curved_road": (curved_road.CurvedRoadConfig, curved_road.run),
    "fixed_scenario": (fixed_scenario.FixedScenarioConfig, fixed_scenario.run),
    "field_logs": (field_logs.FieldConfig, field_logs.run),
}
SCALES = ("quick", "default", "full")
# what turns finished results into the report and its verdicts (`llpl report` rebuilds both from
# results.json): left out of the code a finished experiment is keyed by, so `--resume` keeps it after an edit
REPORT_CODE = ("llpl.report", "llpl.experiments.paper")


def configs(
    scale: str = "default",
    setup: Setup | None = None,
    track: str | None = None,
    road: str | None = None,
    update: str | None = None,
    gate: bool = True,
    other_speeds: tuple[float, ...] | None = None,
    road_check: bool | None = None,
    drive_vehicle: str | None = None,
    drive_scale: tuple[tuple[str, float], ...] = (),
    demo_minutes: float | None = None,
) -> dict:
    """The frozen config of every experiment at a scale. `setup` changes the vehicle/plant/demonstration,
    `track` the double-lane-change experiments' track (a CSV), `road` the sectioned road of experiments
    3-4, `update` how the lifelong lineages train their candidates (`LifelongConfig.update`; the paper's
    baselines, direct LLL and IL retraining, always run `learn.lifelong.as_in_the_paper`); without `gate`
    every lineage runs as the paper's Algorithm 1 (`as_in_the_paper`: A-GEM, no update gate), with the
    `update` given, if one is; `other_speeds` the speeds the DLC experiments drive away from the learned one
    (`RevisitConfig.other_speeds`; () none); `road_check` whether the gated lineages take the road's verdict
    on each version (`LifelongConfig.road_check`; None: its default); `drive_vehicle` and `drive_scale` the
    vehicle the DLC revisits drive instead of the demonstration's (`RevisitConfig`); `demo_minutes` the
    demonstration's length at every scale (None: the setup's, at most 3 min at the quick scale). With a
    `road`, the fixed scenario is the road's first section at every scale (on the curved road: S4), so it
    is always one the road has; the road is read here, before anything runs."""
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    if demo_minutes is not None and not (math.isfinite(demo_minutes) and demo_minutes > 0):
        raise ValueError(f"demo_minutes must be finite and > 0 [min], got {demo_minutes}")
    base = setup or Setup()
    if scale == "quick":
        base = replace(base, demo_minutes=min(base.demo_minutes, 3.0), il=replace(base.il, max_epochs=40))
    if demo_minutes is not None:  # given: the length asked for, at every scale
        base = replace(base, demo_minutes=float(demo_minutes))
    dlc = {"track": track, "speed": None, "section": "all"} if track else {}
    rd = {"track": road} if road else {}
    out = {
        "dlc_revisits": dlc_revisits.RevisitConfig(setup=base, **dlc),
        "robustness": robustness.RobustnessConfig(setup=base, **dlc),
        "six_epochs": six_epochs.SixEpochConfig(
            setup=base, **dlc, il_retrain=ILConfig(stride=8, max_epochs=30, patience=10)
        ),
        "curved_road": curved_road.CurvedRoadConfig(setup=base, **rd),
        "fixed_scenario": fixed_scenario.FixedScenarioConfig(
            setup=base, section_fraction=0.5, iterations=8, ac_iterations=24, **rd
        ),
        "field_logs": field_logs.FieldConfig(
            setup=replace(base, il=replace(base.il, stride=4)), initial_minutes=8.0, updates=6
        ),
    }
    if scale == "quick":
        out["six_epochs"] = replace(
            out["six_epochs"], iterations=3, il_retrain=ILConfig(stride=8, max_epochs=10, patience=5)
        )
        out["curved_road"] = replace(out["curved_road"], section_fraction=0.12, ac_steps_per_update=100)
        out["fixed_scenario"] = replace(
            out["fixed_scenario"],
            section_fraction=0.2,
            iterations=4,
            ac_iterations=6,
            ac_steps_per_update=100,
        )
        out["field_logs"] = replace(
            out["field_logs"],
            initial_minutes=2.0,
            updates=2,
            update_seconds=30.0,
            eval_seconds=30.0,
            heldout_seconds=30.0,
        )
    elif scale == "full":
        out["fixed_scenario"] = replace(
            out["fixed_scenario"], section_fraction=1.0, iterations=20, ac_iterations=100
        )
        out["field_logs"] = replace(out["field_logs"], initial_minutes=36.0, updates=10)
    if road:  # one rule at every scale: the road's first section is the fixed scenario
        out["fixed_scenario"] = replace(out["fixed_scenario"], section=_first_section(road))
    if not gate:
        if update == "best":
            raise ValueError("update 'best' needs the gate: the gate chooses the candidate")
        for name, cfg in out.items():
            if hasattr(cfg, "lifelong"):
                out[name] = replace(cfg, lifelong=as_in_the_paper(cfg.lifelong))
    if update is not None:  # after the paper's settings: `--no-gate --update rehearsal` is rehearsal ungated
        for name, cfg in out.items():
            if hasattr(cfg, "lifelong"):
                out[name] = replace(cfg, lifelong=replace(cfg.lifelong, update=update))
    if road_check is not None:  # the road's verdict: for gated lineages (the paper's baselines have no gate)
        for name, cfg in out.items():
            if hasattr(cfg, "lifelong"):
                on = road_check and cfg.lifelong.use_gate
                out[name] = replace(cfg, lifelong=replace(cfg.lifelong, road_check=on))
    if other_speeds is not None:
        out["dlc_revisits"] = replace(out["dlc_revisits"], other_speeds=tuple(other_speeds))
    if drive_vehicle is not None or drive_scale:
        out["dlc_revisits"] = replace(out["dlc_revisits"], drive_vehicle=drive_vehicle,
                                      drive_scale=tuple(drive_scale))  # fmt: skip
    for gap, source in GAP_VARIANTS.items():
        cfg = out[source]
        out[gap] = replace(cfg, setup=replace(cfg.setup, demo_speeds=dlc_revisits.GAP_SPEEDS))
    return {name: out[name] for name in EXPERIMENTS}


def finished(out: FsPath, name: str, config, seeds, code: str) -> tuple[dict, dict] | None:
    """(result, run record) of experiment `name` as an earlier run into `out` finished it, if that run had the
    same config, seeds, code (`code_fingerprint`) and track files (`input_digests`: the contents of a CSV
    given with --track or --road, not only its name); None otherwise, or where its files are missing,
    unreadable or lack a field (`_check_run`; then it is run again)."""
    folder = FsPath(out) / name
    try:
        run, saved = load_json(folder / "run.json"), load_json(folder / "config.json")
        _check_run(run, folder / "run.json")
        if run["seeds"] != list(seeds) or run["code"] != code:
            return None
        if run.get("inputs", {}) != input_digests(config):
            return None
        if json.dumps(saved, sort_keys=True) != json.dumps(to_jsonable(config), sort_keys=True):
            return None
        return load_json(folder / "result.json"), run
    except (OSError, ValueError, AttributeError):
        return None


# what a finished experiment's run.json holds, and of which type
RUN_FIELDS = {"seeds": list, "code": str, "seconds": (int, float), "finished": str}


def _check_run(run, fn: FsPath) -> None:
    """ValueError naming the field where the run record `run` (from `fn`) lacks one or has another type."""
    if not isinstance(run, dict):
        raise ValueError(f"{fn}: expected a JSON object, got {type(run).__name__}")
    for key, kind in RUN_FIELDS.items():
        if not isinstance(run.get(key), kind) or isinstance(run.get(key), bool):
            raise ValueError(f"{fn}: field {key!r} missing or not a {getattr(kind, '__name__', 'number')}")


def input_digests(config) -> dict[str, str]:
    """The sha256 of the track file an experiment's config names (`track`: a CSV, not 'dlc' or
    'curved-road'), by field: what `finished` compares besides the config, which holds the file's name."""
    track = getattr(config, "track", None)
    if not isinstance(track, str) or track in BUILT_IN_TRACKS:
        return {}
    return {"track": hashlib.sha256(FsPath(track).read_bytes()).hexdigest()}


BUILT_IN_TRACKS = ("dlc", "curved-road")  # the tracks `load_track` builds (anything else is a CSV)


def _first_section(road: str) -> str:
    """The first section of the road CSV `road` (read here: a bad file is refused before anything runs)."""
    from llpl.track import load_track

    return load_track(road).sections[0]


def reproduce(
    out: str | FsPath,
    scale: str = "default",
    seeds=(0, 1, 2),
    only: tuple[str, ...] | None = None,
    setup: Setup | None = None,
    track: str | None = None,
    road: str | None = None,
    progress: Callable[[str], Callable[[float], None]] | None = None,
    command: str = "",
    update: str | None = None,
    gate: bool = True,
    other_speeds: tuple[float, ...] | None = None,
    road_check: bool | None = None,
    resume: bool = False,
    drive_vehicle: str | None = None,
    drive_scale: tuple[tuple[str, float], ...] = (),
    demo_minutes: float | None = None,
) -> dict:
    """Run the experiments, write out/<name>/{config,result,run}.json, out/results.json and the report.
    `progress(name)` returns the callback for that experiment's fraction done. With `resume`, an experiment
    that an earlier run into `out` finished with the same config, seeds, code and track files (`finished`)
    is taken from there instead of run again (after an interruption); meta["resumed"] names them. The other
    arguments are `configs()`'s."""
    from llpl.report.html import build_report

    out = FsPath(out)
    out.mkdir(parents=True, exist_ok=True)
    cfgs = configs(
        scale, setup, track, road, update, gate, other_speeds, road_check, drive_vehicle, drive_scale,
        demo_minutes,
    )  # fmt: skip
    names = [n for n in EXPERIMENTS if only is None or n in only]
    unknown = [n for n in (only or ()) if n not in EXPERIMENTS]
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; choose from {list(EXPERIMENTS)}")
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    t0 = time.perf_counter()
    results, seconds, resumed = {}, {}, {}
    cache = out / "cache"
    code = code_fingerprint(__name__, exclude=REPORT_CODE)
    for name in names:
        _, fn = EXPERIMENTS[name]
        tick = progress(name) if progress else None
        done = finished(out, name, cfgs[name], seeds, code) if resume else None
        if done is not None:
            results[name], run = done
            seconds[name], resumed[name] = run["seconds"], run["finished"]
            if tick:
                tick(1.0)
            continue
        t = time.perf_counter()
        results[name] = fn(cfgs[name], seeds=tuple(seeds), cache=cache, progress=tick)
        seconds[name] = time.perf_counter() - t
        run = {"seeds": list(seeds), "code": code, "seconds": seconds[name],
               "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
               "inputs": input_digests(cfgs[name])}  # fmt: skip
        save_result(name, cfgs[name], results[name], out, run)
    machine = versions()
    comparison = paper.compare(results, machine)
    doc = {
        "meta": {
            "title": "llpl: the paper's experiments, measured",
            "command": command or "llpl reproduce",
            "quick": scale == "quick",
            "scale": scale,
            "seeds": list(seeds),
            "started": started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "wall_seconds": time.perf_counter() - t0,
            "experiment_seconds": seconds,
            "resumed": resumed,
            "versions": machine,
        },
        "configs": {n: to_jsonable(cfgs[n]) for n in names},
        "results": results,
        "comparison": comparison,
    }
    save_json(doc, out / "results.json")
    build_report(out, doc)
    return doc
