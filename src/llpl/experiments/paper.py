"""Experiment 6: every number the paper reports next to ours, and generated sentences where ours falls short.

Nothing here states a result: each claim says where the paper's number is and how to read ours from the
experiments' results; `compare()` measures, and the sentence is a template chosen by comparing numbers
(ours against the paper's, and the diagnostics of the same run: accepted updates, completed drives,
initial error) and filled with them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path as FsPath

import numpy as np

from llpl.experiments.common import spread


@dataclass(frozen=True)
class Claim:
    key: str
    experiment: str  # result name
    what: str  # description, with the paper's figure
    paper: float  # the paper's number
    unit: str
    # "reduction" (negative % is better), "at_most" (ours should be <=), "at_least" (>=), "count" (the
    # iterations a baseline needs to match LLPL: more is LLPL's advantage, so ours should be >=; a seed that
    # never matched counts as more than the iterations it ran, a lower bound: `count_spread`, `_never`)
    kind: str
    # per-seed values of ours from the experiment's result; a "count" claim's are (value or None: never,
    # iterations run) pairs
    values: Callable[[dict], list]


def _seeds(key):
    return lambda r: [s[key] for s in r["per_seed"]]


def _curved(key):
    return lambda r: [s["reductions"].get(key, float("nan")) for s in r["per_seed"]]


def _update_time(method):
    def get(r):
        out = []
        for s in r["per_seed"]:
            t = [row["update_seconds"] for row in s["methods"].get(method, []) if "update_seconds" in row]
            out.append(float(np.mean(t)) if t else float("nan"))
        return out

    return get


def _time_ratio(r):
    il, ll = _update_time("il")(r), _update_time("llpl")(r)
    return [a / b if b > 0 else float("nan") for a, b in zip(il, ll, strict=True)]


def _match(method):
    return lambda r: [s["methods"].get(method, {}).get("matches_llpl_at") for s in r["per_seed"]]


def _nan_none(v):
    return [float("nan") if x is None else float(x) for x in v]


def _match_count(method):
    """Per seed that ran `method`: (the iteration it matched LLPL at, or None: never; the iterations run)."""
    return lambda r: [
        (s["methods"][method].get("matches_llpl_at"), len(s["methods"][method]["rmse"]))
        for s in r["per_seed"]
        if s["methods"].get(method)
    ]


def count_spread(pairs) -> dict:
    """`spread` of a count claim's (value or None, iterations run) per seed: a seed that never matched
    counts as one more than the iterations it ran (a lower bound on when it would), and "never" says how
    many did; "upper" is the median with those seeds at infinity (an upper bound on the median)."""
    pairs = [(v, n) for v, n in pairs if v is None or math.isfinite(v)]
    out = spread(float(n + 1) if v is None else float(v) for v, n in pairs)
    out["never"] = sum(v is None for v, _ in pairs)
    upper = [math.inf if v is None else float(v) for v, _ in pairs]
    out["upper"] = float(np.median(upper)) if upper else math.nan
    return out


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "dlc_2nd_vs_initial",
        "dlc_revisits",
        "DLC: mean lateral deviation, 2nd revisit vs initial (Fig. 4)",
        -66.76,
        "%",
        "reduction",
        _seeds("reduction_last_vs_initial"),
    ),
    Claim(
        "dlc_2nd_vs_1st",
        "dlc_revisits",
        "DLC: mean lateral deviation, 2nd revisit vs 1st (Fig. 4)",
        -23.78,
        "%",
        "reduction",
        _seeds("reduction_last_vs_previous"),
    ),
    Claim(
        "dlc_gap_2nd_vs_initial",
        "dlc_gap",
        "DLC, demonstration at 15/20 m/s only (ours; the paper's covers 5-20): 2nd revisit vs initial",
        -66.76,
        "%",
        "reduction",
        _seeds("reduction_last_vs_initial"),
    ),
    Claim(
        "llpl_update_seconds",
        "six_epochs",
        "DLC: LLPL update time per iteration (Fig. 8, paper: < 4 s)",
        4.0,
        "s",
        "at_most",
        _update_time("llpl"),
    ),
    Claim(
        "il_over_llpl_time",
        "six_epochs",
        "DLC: IL retraining time / LLPL update time (Fig. 8, ~100x)",
        100.0,
        "x",
        "at_least",
        _time_ratio,
    ),
    Claim(
        "curved_overall_lateral",
        "curved_road",
        "Curved road: overall lateral deviation, LLPL vs IL-only",
        -46.82,
        "%",
        "reduction",
        _curved("overall_lateral"),
    ),
    Claim(
        "curved_overall_heading",
        "curved_road",
        "Curved road: overall heading deviation, LLPL vs IL-only",
        -41.22,
        "%",
        "reduction",
        _curved("overall_heading"),
    ),
    Claim(
        "curved_s2_lateral",
        "curved_road",
        "Curved road: S2 lateral deviation, LLPL vs IL-only (Fig. 11)",
        -85.6,
        "%",
        "reduction",
        _curved("S2_lateral"),
    ),
    Claim(
        "curved_s3_lateral",
        "curved_road",
        "Curved road: S3 lateral deviation, LLPL vs IL-only (Fig. 11)",
        -75.7,
        "%",
        "reduction",
        _curved("S3_lateral"),
    ),
    Claim(
        "fixed_llpl_converges",
        "fixed_scenario",
        "S4 repeated: iteration at which LLPL reaches its level",
        2.0,
        "iterations",
        "at_most",
        lambda r: _nan_none(_match("llpl")(r)),
    ),
    Claim(
        "fixed_lll_matches",
        "fixed_scenario",
        "S4 repeated: iteration at which LLL matches LLPL (~10)",
        10.0,
        "iterations",
        "count",
        _match_count("lll"),
    ),
    Claim(
        "fixed_ac_matches",
        "fixed_scenario",
        "S4 repeated: iteration at which the actor-critic matches LLPL",
        100.0,
        "iterations",
        "count",
        _match_count("actor-critic"),
    ),
    Claim(
        "field_lateral",
        "field_logs",
        "Synthetic field logs: lateral deviation, LLPL vs IL (Fig. 14)",
        -23.30,
        "%",
        "reduction",
        _seeds("reduction_lateral"),
    ),
    Claim(
        "field_lateral_heldout",
        "field_logs",
        "Synthetic field logs: lateral deviation on a held-out path, LLPL vs IL (ours; the paper evaluates "
        "on the logged path)",
        -23.30,
        "%",
        "reduction",
        lambda r: [s.get("reduction_lateral_heldout", math.nan) for s in r["per_seed"]],
    ),
    Claim(
        "field_heading",
        "field_logs",
        "Synthetic field logs: heading deviation, LLPL vs IL (Fig. 14)",
        -21.64,
        "%",
        "reduction",
        _seeds("reduction_heading"),
    ),
)


# ---------------------------------------------------------------------------------------------------------
# diagnostics of a run: what the likely cause of a shortfall is chosen from
def diagnostics(result: dict) -> dict:
    """Accepted/total updates, drives completed, the initial error: from any experiment's result."""
    name = result.get("name")
    d = {"updates": 0, "accepted": 0, "drives": 0, "completed": 0, "initial_error": float("nan"),
         "rejected_by": {}, "rolled_back": 0}  # fmt: skip

    def count(u):
        if u:
            d["updates"] += 1
            d["accepted"] += bool(u.get("accepted"))
            d["rolled_back"] += bool((u.get("road") or {}).get("rolled_back"))  # the version before it
            if not u.get("accepted"):
                why = REJECTIONS.get(u.get("rejected_by") or "", "")
                d["rejected_by"][why] = d["rejected_by"].get(why, 0) + 1

    for s in result.get("per_seed", []):
        if name == "dlc_revisits":
            for dr in s["drives"]:
                count(dr["update"])
                d["drives"] += 1
                d["completed"] += bool(dr["completed"])
        elif name == "six_epochs":
            for row in s["methods"].get("llpl", []):
                if "accepted" in row:
                    count(row)
                d["drives"] += 1
                d["completed"] += bool(row["completed"])
        elif name == "curved_road":
            m = s["methods"].get("llpl", {})
            for u in m.get("updates", []):
                count(u)
            for row in m.get("sections", []):
                d["drives"] += 1
                d["completed"] += bool(row["completed"])
        elif name == "fixed_scenario":
            for row in s["methods"].get("llpl", {}).get("iterations", []):
                if row.get("accepted") is not None:
                    count(row)
                d["drives"] += 1
                d["completed"] += bool(row["completed"])
        elif name == "field_logs":
            for u in s["updates"]:
                count(u)
            for m in s["eval"].values():
                d["drives"] += 1
                d["completed"] += bool(m["completed"])
    if name == "fixed_scenario" and result.get("per_seed"):
        # each method's RMSE after its last iteration (median over seeds): what "X matches LLPL" is about
        seeds = result["per_seed"]
        d["last_rmse"] = {
            m: spread(s["methods"][m]["rmse"][-1] for s in seeds if s["methods"].get(m))["median"]
            for m in {m for s in seeds for m in s["methods"]}
        }
        d["iterations_run"] = {
            m: min(len(s["methods"][m]["rmse"]) for s in seeds if s["methods"].get(m))
            for m in {m for s in seeds for m in s["methods"]}
        }
        # the actor-critic's last iteration driven without its exploration noise (what its policy learned)
        d["last_greedy_rmse"] = {
            m: spread(
                s["methods"][m]["greedy_rmse"][-1] for s in seeds if "greedy_rmse" in s["methods"].get(m, {})
            )["median"]
            for m in {m for s in seeds for m in s["methods"] if "greedy_rmse" in s["methods"][m]}
        }
        ratio = spread(
            s["methods"]["llpl"]["rmse"][-1] / s["methods"]["llpl"]["rmse"][0]
            for s in result["per_seed"]
            if "llpl" in s["methods"]
        )["median"]
        d["llpl_improved"] = bool(math.isfinite(ratio) and ratio < 0.95)
        d["llpl_ratio"] = ratio
    if name == "six_epochs" and result.get("per_seed"):
        d["update_cost"] = {m: update_cost(result, m) for m in ("il", "llpl")}
    if name == "dlc_revisits" and result.get("per_seed"):
        d["initial_error"] = spread(
            s["drives"][0]["metrics"]["lateral_mean_abs"] for s in result["per_seed"]
        )["median"]
        d["ceiling_vs_initial"] = result["summary"].get("ceiling_vs_initial", {}).get("median", math.nan)
        d["ceiling_error"] = result["summary"].get("ceiling_lateral_mean_abs", {}).get("median", math.nan)
        d["share_of_ceiling"] = result["summary"].get("share_of_ceiling", {}).get("median", math.nan)
    if name == "curved_road" and result.get("per_seed"):
        d["initial_error"] = spread(
            s["methods"]["il-only"]["overall"]["lateral_mean_abs"]
            for s in result["per_seed"]
            if "il-only" in s["methods"]
        )["median"]
    return d


# an update record's `rejected_by` (the check that refused it: `learn.gate.REJECTED_BY`, the updater's
# "nothing_learned", "nothing_kept" and "store", the lifelong loop's "error", the experiments' "skipped"),
# in words
REJECTIONS = {
    "store": "not committed because the store's incumbent had changed meanwhile (a rollback)",
    "error": "that failed with an error",
    "nothing_learned": "where no epoch improved the new data's validation blocks",
    "nothing_kept": "where the knowledge evaluation kept no sample of the drive",
    "closed_loop": "worse in the closed-loop re-drive of the stretch",
    "offline": "worse on held-out or memory data",
    "outputs": "with non-finite or out-of-range outputs",
    "no_data": "with no data to judge on",
    "skipped": "skipped for too little data",
}


def verdict(claim: Claim, ours: dict, diag: dict) -> tuple[str, str]:
    """(status, sentence): status is "matches", "short", "not reached" (a count claim whose baseline never
    matched LLPL in fewer iterations than the paper's count: ours is a lower bound, consistent with the
    paper's but no match) or "n/a"; the sentence is generated."""
    med = ours["median"]
    p = claim.paper
    if claim.unit != "%":
        fmt = f"{med:.3g} {claim.unit}"
    elif abs(med) >= 0.1 or med == 0:  # a change: signed, one decimal ...
        fmt = f"{med:+.1f} %"
    else:  # ... or two significant digits below 0.1 % (-0.015 %, not -0.0 %)
        fmt = f"{med:+.2g} %"
    if ours["n"] == 0 or not math.isfinite(med):
        return "n/a", "not measured in this run (experiment skipped or no finite value)"
    if claim.kind == "count" and ours.get("never"):
        return _never(claim, ours, diag)
    if claim.kind == "reduction":
        ok = med <= p
    elif claim.kind == "at_most":
        ok = med <= p
    else:  # at_least, count
        ok = med >= p
    if ok and claim.experiment == "fixed_scenario" and not diag.get("llpl_improved", True):
        return "short", (
            f"ours: {fmt}, but LLPL itself did not improve on the scenario (last/first RMSE "
            f"{diag['llpl_ratio']:.2f}), so matching it means little; " + _cause(diag, claim)
        )
    if ok:
        return "matches", f"ours: {fmt} (paper {p:g} {claim.unit}); as good as the paper's or better."
    if claim.kind == "reduction" and med > 0:  # worse, not a smaller gain: none of `_cause`'s reasons
        return "short", f"ours: {fmt} (paper {p:g} {claim.unit}); " + _worse(diag)
    return "short", f"ours: {fmt} (paper {p:g} {claim.unit}); falls short because " + _cause(diag, claim)


def _worse(d: dict) -> str:
    """The sentence for a reduction whose median is a worsening: what the run's updates did."""
    n, a = d.get("updates", 0), d.get("accepted", 0)
    lost = d.get("drives", 0) - d.get("completed", 0)
    lost = f"; {lost} of {d['drives']} drives lost the path or the plant broke down" if lost > 0 else ""
    if not n:
        return f"the policy drove worse than the one it is compared with, and no update ran{lost}."
    back = (f", and the road rolled back {d['rolled_back']} of them after their next drive"
            if d.get("rolled_back") else "")  # fmt: skip
    return (
        f"the updated policy drove worse than the one it is compared with: {a} of {n} updates were "
        f"accepted{back}{lost}; the gate and the road's verdict judge each update on the data and the "
        "stretch it learned from, not on the drives this row measures."
    )


# the method a "... matches LLPL" claim is about
MATCHING = {"fixed_lll_matches": ("lll", "LLL"), "fixed_ac_matches": ("actor-critic", "the actor-critic")}


def _never(claim: Claim, ours: dict, diag: dict) -> tuple[str, str]:
    """The verdict on a count claim where some seeds' baseline never matched LLPL (`count_spread`): the
    median is known to lie between ours["median"] (those seeds one iteration past the last run) and
    ours["upper"] (those seeds never): a match when even the lower bound reaches the paper's count, short
    when even the upper bound falls below it, else not reached."""
    method, words = MATCHING.get(claim.key, ("", "the baseline"))
    p, lower, upper, k, n = claim.paper, ours["median"], ours["upper"], ours["never"], ours["n"]
    runs = diag.get("iterations_run", {}).get(method)
    seeds = "" if k == n else f" in {k} of {n} seeds"
    ran = f" in the {runs} iterations run" if runs else " in the iterations run"
    never = f"{words} never came within the tolerance of LLPL's level{seeds}{ran} (paper: about {p:g})"
    theirs, llpl = (diag.get("last_rmse", {}).get(m, math.nan) for m in (method, "llpl"))
    ends = ""
    if math.isfinite(theirs) and math.isfinite(llpl):
        ends = f"; it ends at {theirs:.3g} m RMSE against LLPL's {llpl:.3g} m (medians over seeds)"
        ends += _without_noise(diag, method)
    if lower >= p:
        return "matches", (
            f"ours: {never}, so the median is at least {lower:g} iterations, the paper's count or more{ends}."
        )
    if upper < p:
        return "short", (
            f"ours: at most {upper:.3g} iterations (the median with the {k} seeds that never matched counted "
            f"as never; paper {p:g}); falls short because " + _cause(diag, claim)
        )
    return "not reached", (
        f"ours: {never}: fewer iterations than the paper's count, so ours is only a lower bound (a median of "
        f"at least {lower:g} iterations), consistent with the paper's but not a match{ends}."
    )


def _without_noise(diag: dict, method: str) -> str:
    """The baseline's last iteration driven without its exploration noise, where it was (the actor-critic)."""
    greedy = diag.get("last_greedy_rmse", {}).get(method, math.nan)
    return f", {greedy:.3g} m in its drive without the exploration noise" if math.isfinite(greedy) else ""


def _cause(d: dict, claim: Claim) -> str:
    """The likely cause, picked by the run's own numbers (first that applies)."""
    if claim.key in MATCHING and "last_rmse" in d:  # about the other method, not LLPL's updates
        method, words = MATCHING[claim.key]
        theirs, ours = d["last_rmse"].get(method, math.nan), d["last_rmse"].get("llpl", math.nan)
        ends = (f"{words} ends at {theirs:.3g} m RMSE against LLPL's {ours:.3g} m (medians over seeds)"
                f"{_without_noise(d, method)}")  # fmt: skip
        if claim.kind == "count":  # a short count: the baseline caught up sooner than in the paper
            sooner = f"{words} reaches LLPL's level sooner than in the paper (LLPL's advantage is smaller)"
            return f"{sooner}; {ends}."
        return ends + ", not within the tolerance of LLPL's level."
    if claim.key == "fixed_llpl_converges" and d.get("llpl_improved") and "last_rmse" in d:
        last, ratio = d["last_rmse"]["llpl"], d["llpl_ratio"]
        return (
            f"LLPL goes on improving after the paper's 2nd iteration: it ends at {last:.3g} m RMSE, "
            f"{ratio:.2f} of its first drive's, and the iteration counted is the first within the "
            "tolerance of that last level."
        )
    if claim.key == "il_over_llpl_time":
        il, ll = (d.get("update_cost", {}).get(m, {}) for m in ("il", "llpl"))
        return (
            f"IL retraining took {il.get('seconds', math.nan):.3g} s per update{_training(il)} and LLPL's "
            f"update {ll.get('seconds', math.nan):.3g} s{_training(ll)} (medians over seeds{_machine(d)}); "
            "the six_epochs config's il_retrain sets IL's schedule."
        )
    if claim.kind == "at_most" and claim.unit == "s":
        ll = d.get("update_cost", {}).get("llpl", {})
        return (
            f"each LLPL update, the knowledge evaluation and the candidate's training{_training(ll)} (not "
            f"the gate's checks), took {ll.get('seconds', math.nan):.3g} s (median over seeds{_machine(d)})."
        )
    if claim.kind == "reduction" and math.isfinite(d.get("ceiling_vs_initial", math.nan)):
        if d["ceiling_vs_initial"] > claim.paper:
            share = d.get("share_of_ceiling", math.nan)
            took = f"; the updates took {share:.0f} % of that gain" if math.isfinite(share) else ""
            return (
                f"the scenario holds far less to learn here than the paper's reduction: imitating the "
                f"demonstration plus complete data of the scenario itself (the ceiling) reaches "
                f"{d['ceiling_error']:.3f} m, {d['ceiling_vs_initial']:+.1f} % against the initial "
                f"policy{took}."
            )
    if d["updates"] and d["accepted"] < d["updates"] / 2:
        kinds = sorted(d.get("rejected_by", {}).items(), key=lambda kv: -kv[1])
        why = (
            "; ".join(f"{n} {text or 'with no reason recorded'}" for text, n in kinds)
            or "no reasons recorded"
        )
        rejected = d["updates"] - d["accepted"]
        back = (f", and the road rolled back {d['rolled_back']} of the {d['accepted']} accepted after their "
                "next drive" if d.get("rolled_back") else "")  # fmt: skip
        return (
            f"{rejected} of {d['updates']} updates were rejected ({why}){back}, so the policy mostly stayed "
            "the initial one."
        )
    if d["drives"] and d["completed"] < d["drives"]:
        return (
            f"{d['drives'] - d['completed']} of {d['drives']} drives lost the path or the plant broke down, "
            "so the data the updates learned from were far outside the demonstration."
        )
    if math.isfinite(d["initial_error"]) and d["initial_error"] < 0.1:
        return (
            f"the initial IL policy already tracks within {d['initial_error']:.3f} m mean lateral deviation, "
            "leaving little for the updates to remove."
        )
    return (
        "the updates were accepted but improved less; our synthetic demonstrator, features and plant "
        "(CommonRoad MB) differ from the paper's human driver and Simulink vehicle, so the initial "
        "policy's errors differ in kind."
    )


def _training(cost: dict) -> str:
    """' (30 epochs on 2100 training samples)' from an `update_cost` entry; '' where the result lacks them."""
    epochs, n = cost.get("epochs", math.nan), cost.get("samples", math.nan)
    if not (math.isfinite(epochs) and math.isfinite(n)):
        return ""
    return f" ({epochs:.0f} epochs on {n:.0f} training samples)"


def _machine(d: dict) -> str:
    """', on 2 CPU cores (model)' from the machine `compare` was given (`common.versions`); '' without."""
    m = d.get("machine") or {}
    if not m.get("cores"):
        return ""
    return f", on {m['cores']} CPU cores" + (f" ({m['cpu']})" if m.get("cpu") else "")


def update_cost(result: dict, method: str) -> dict:
    """A six-iteration result's cost of `method`'s updates: "seconds" (the median over seeds of each seed's
    mean, as the claims read it), "epochs" and "samples" trained on (medians over every update)."""
    rows = [
        row for s in result["per_seed"] for row in s["methods"].get(method, []) if "update_seconds" in row
    ]
    return {
        "seconds": spread(_update_time(method)(result))["median"],
        "epochs": spread(row.get("epochs_run") for row in rows)["median"],
        "samples": spread(row.get("train_samples") for row in rows)["median"],
    }


# the scenario each claim's words begin with, and the track name its experiment records when it drove it
SCENARIOS = {"DLC": "dlc", "Curved road": "curved-road", "S4 repeated": "curved-road"}


def _what(claim: Claim, result: dict | None) -> str:
    """The claim's words, naming the track driven where the run drove another than the paper's scenario (a
    CSV given with `--track` or `--road`)."""
    track = str((result or {}).get("track") or "")
    for label, name in SCENARIOS.items():
        if claim.what.startswith(label) and track and track != name:
            return f"{FsPath(track).stem} (not the paper's {label}){claim.what[len(label) :]}"
    return claim.what


def compare(results: dict[str, dict], machine: dict | None = None) -> list[dict]:
    """One row per paper claim: the paper's number, ours (median and spread over seeds; a count claim's as
    `count_spread`), status, sentence. `machine`: the run's `common.versions()`, which the sentences on
    timings name (its CPU and core count)."""
    rows = []
    for c in CLAIMS:
        r = results.get(c.experiment)
        if r is None:
            ours, diag = spread([]), {}
            status, text = "n/a", "not measured in this run (experiment skipped)"
        else:
            ours = count_spread(c.values(r)) if c.kind == "count" else spread(c.values(r))
            diag = {**diagnostics(r), "machine": machine or {}}
            status, text = verdict(c, ours, diag)
        rows.append(
            {
                "key": c.key,
                "experiment": c.experiment,
                "what": _what(c, r),
                "paper": c.paper,
                "unit": c.unit,
                "ours": ours,
                "status": status,
                "sentence": text,
            }
        )
    return rows
