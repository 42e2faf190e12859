"""Tables of the report, built from the experiments' results (plain dicts). A table is data,
{"title", "columns", "rows"} with rows of strings; `markdown()` and `html()` render it."""

from __future__ import annotations

import html as _html
import math

import numpy as np

# how the lifelong candidates were trained (LifelongConfig.update), in a table title
UPDATE_NAMES = {"agem": "A-GEM", "rehearsal": "rehearsal", "best": "A-GEM or rehearsal, the gate's pick"}


def num(x, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int | np.integer):
        return str(int(x))
    x = float(x)
    if not math.isfinite(x):
        return "–"
    return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.0f}"


def med(stats: dict, digits: int = 3, scale: float = 1.0, unit: str = "") -> str:
    """'median [min, max] unit' of a spread dict; a change in % is signed."""
    if not stats or stats.get("n", 0) == 0:
        return "–"
    m, lo, hi = (stats[k] * scale for k in ("median", "min", "max"))
    fmt = _signed_percent if unit == "%" else (lambda x: num(x, digits))
    tail = f" {unit}" if unit else ""
    if stats["n"] == 1:
        return fmt(m) + tail
    return f"{fmt(m)} [{fmt(lo)}, {fmt(hi)}]{tail}"


def _signed_percent(x: float) -> str:
    """A change in %: signed, one decimal, two significant digits below 0.1 % (so -0.015 is not '-0.0')."""
    if not math.isfinite(x):
        return "–"
    if x == 0:
        return "0"
    return f"{x:+.1f}" if abs(x) >= 0.1 else f"{x:+.2g}"


METRIC_NAMES = {
    "lateral_mean_abs": "mean |lateral deviation|",
    "heading_mean_abs": "mean |heading deviation|",
    "lateral_rmse": "lateral RMSE",
    "heading_rmse": "heading RMSE",
    "steer_rate_rms": "steering-rate RMS",
}


def over_seeds(result: dict) -> str:
    """How the cells of an experiment's table aggregate its seeds."""
    n = len(result.get("seeds") or [])
    return f"median [min, max] over {n} seeds" if n else "median [min, max] over seeds"


def table(title: str, columns: list[str], rows: list[list[str]]) -> dict:
    return {"title": title, "columns": columns, "rows": rows}


def markdown(t: dict) -> str:
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = [f"**{t['title']}**", "", "| " + " | ".join(esc(c) for c in t["columns"]) + " |"]
    lines.append("|" + "---|" * len(t["columns"]))
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in t["rows"]]
    return "\n".join(lines) + "\n"


def html(t: dict) -> str:
    e = _html.escape
    head = "".join(f"<th>{e(str(c))}</th>" for c in t["columns"])
    body = "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in row) + "</tr>" for row in t["rows"])
    caption = f"<caption>{e(t['title'])}</caption>"
    return f"<table>{caption}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ---------------------------------------------------------------------------------------------------------
def headline(comparison: list[dict]) -> dict:
    """Paper versus us: every number the paper reports, ours as median [min, max] over seeds (a count with
    seeds that never matched: a lower bound, `paper.count_spread`, and says so)."""
    rows = []
    for c in comparison:
        ours = med(c["ours"], 3, unit=c["unit"])
        never = c["ours"].get("never")
        if never:
            ours += f" (lower bound: {never} of {c['ours']['n']} seeds never matched)"
        rows.append(
            [
                c["what"],
                f"{num(c['paper'], 4)} {c['unit']}",
                ours,
                str(c["ours"]["n"]),
                c["status"],
                c["sentence"],
            ]
        )
    return table(
        "Paper versus us (median [min, max] over seeds)",
        ["claim", "paper", "ours", "seeds", "status", "note"],
        rows,
    )


def dlc_revisits(result: dict) -> dict:
    s = result["summary"]
    seeds = len(result["seeds"])

    def settling(stats: dict) -> str:  # over the seeds that settled; says so when some did not
        n = stats.get("n", 0)
        return med(stats) if n == seeds else f"{med(stats)} ({n} of {seeds} seeds settled)"

    rows = [
        [
            lab,
            med(s["lateral_mean_abs"][lab]),
            med(s["lateral_rmse"][lab]),
            med(s["heading_mean_abs"][lab], 3, 180 / math.pi),
            settling(s["settling_distance"][lab]),
        ]
        for lab in result["labels"]
    ]
    rows.append(
        [
            "2nd vs initial [%]",
            med(s["reduction_last_vs_initial"]),
            "",
            med(s["heading_reduction_last_vs_initial"]),
            "",
        ]
    )
    rows.append(["2nd vs 1st [%]", med(s["reduction_last_vs_previous"]), "", "", ""])
    if s.get("ceiling_lateral_mean_abs", {}).get("n"):
        drives = result["per_seed"][0]["ceiling"]["drives"]
        label = f"ceiling: demonstration + {drives} drives of the scenario"
        rows.append([label, med(s["ceiling_lateral_mean_abs"]), "", "", ""])
        rows.append(["ceiling vs initial [%]", med(s["ceiling_vs_initial"]), "", "", ""])
        if s.get("share_of_ceiling", {}).get("n"):  # results from before the field lack it
            rows.append(
                ["2nd revisit's share of the ceiling's gain [%]", med(s["share_of_ceiling"]), "", "", ""]
            )
    for lab, spread in s.get("inverse_residual", {}).items():
        rows.append(
            [f"{lab}: incumbent's RMS error on its own drive [mrad]", med(spread, 3, 1e3), "", "", ""]
        )
    scheme = result.get("method", "llpl").upper()  # results from before the field: LLPL with A-GEM
    if scheme != "IL":
        scheme += f" by {UPDATE_NAMES.get(result.get('update', 'agem'), result.get('update'))}"
    back = f", {s['rolled_back']} of them rolled back by the road" if s.get("rolled_back") else ""
    return table(
        f"Double lane change revisits ({result['track']}{_driven_on(result)}, {scheme}, "
        f"{s['updates_accepted']} of {s['updates']} updates accepted{back}, {s['completed']} of "
        f"{len(result['seeds'])} seeds completed every drive; {over_seeds(result)})",
        [
            "drive",
            "mean |e_lat| [m]",
            "lateral RMSE [m]",
            "mean |e_psi| [deg]",
            "settling distance from offset [m]",
        ],
        rows,
    )


def _driven_on(result: dict) -> str:
    """The title's words for revisits that drove another vehicle than the demonstration's
    (`RevisitConfig.drive_vehicle`, `drive_scale`), as ", driven on vw_vanagon (m x 1.3), not the
    demonstration's bmw_320i"; "" where they drove the demonstration's."""
    scale = result.get("drive_scale") or {}
    demo = result.get("demonstration_vehicle", result.get("vehicle"))
    if not scale and result.get("vehicle") == demo:
        return ""
    factors = f" ({', '.join(f'{k} x {v:g}' for k, v in scale.items())})" if scale else ""
    return f", driven on {result['vehicle']}{factors}, not the demonstration's {demo}"


def dlc_other_speeds(result: dict) -> dict | None:
    """The initial and the final policy at speeds the updates did not drive (None: not measured)."""
    other = result["summary"].get("other_speeds")  # results from before the field lack it
    if not other:
        return None
    seeds = len(result["seeds"])
    rows = [
        [f"{v} m/s", med(o["initial"]), med(o["final"]), med(o["change"], 3), f"{o['worse']} of {seeds}",
         f"{o['completed']} of {seeds}"]
        for v, o in other.items()
    ]  # fmt: skip
    return table(
        f"Away from the learned speed: the scenario driven by the initial and the final policy at speeds the "
        f"updates did not drive ({over_seeds(result)})",
        ["speed", "initial: mean |e_lat| [m]", "final: mean |e_lat| [m]", "final vs initial [%]",
         "seeds worse", "seeds completed both"],
        rows,
    )  # fmt: skip


def robustness(result: dict) -> dict:
    n = len(result["seeds"])
    rows = []
    for case in result["cases"]:
        s = result["summary"][case]
        rows.append(
            [
                case,
                f"{s['failed']} of {n}",
                med(s.get("lateral_mean_abs")),
                med(s.get("lateral_max_abs")),
                med(s.get("settling_distance")),
                med(s.get("overshoot")),
            ]
        )
    return table(
        f"Initial policies from an offset and on other plants ({result['track']}, {result['failed']} of "
        f"{result['drives']} drives failed; {result['seeds_without_failure']} of {n} seeds failed none; "
        f"{over_seeds(result)})",
        [
            "drive",
            "failed",
            "mean |e_lat| [m]",
            "max |e_lat| of the completed drives [m]",  # a lost drive's is the 8 m it was lost at
            f"settling distance to {num(result['settle_band'])} m [m]",
            "overshoot [m]",
        ],
        rows,
    )


def six_epochs(result: dict) -> dict:
    """Lateral RMSE per iteration, update time and samples stored, per method; the title names the count of
    iterations and the track the result has."""
    rows = []
    for m in result["methods"]:
        s = result["summary"][m]
        rows.append(
            [
                m,
                *(med(x) for x in s["lateral_rmse"]),
                med(s["mean_update_seconds"]),
                # the median over seeds of each seed's sum (results before it: the sum of the medians)
                med(s["stored_sum"])
                if "stored_sum" in s
                else num(sum(x["median"] for x in s["stored_increment"] if x["n"]), 4),
            ]
        )
    n = len(result["summary"][result["methods"][0]]["lateral_rmse"])
    cols = ["method", *(f"RMSE {i + 1} [m]" for i in range(n)), "update time [s]", "samples stored (sum)"]
    return table(
        f"{count_words(n).capitalize()}-iteration comparison on {track_words(result)} (lateral RMSE per "
        f"iteration; {over_seeds(result)})",
        cols,
        rows,
    )


# the built-in tracks in words (`llpl.track.load_track`)
TRACK_WORDS = {"dlc": "the double lane change", "curved-road": "the curved road"}
NUMBER_WORDS = ("no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")


def count_words(n: int) -> str:
    """A count as a word up to ten ('six'), else in digits."""
    return NUMBER_WORDS[n] if 0 <= n < len(NUMBER_WORDS) else str(n)


def track_words(result: dict, paper: str = "") -> str:
    """The track a result drove in words: 'the double lane change', or a CSV's name, with "(not the paper's
    ...)" where `paper` (a key of TRACK_WORDS) names the one the paper drove and the result drove another."""
    track = str(result.get("track") or "")
    if track in TRACK_WORDS:
        words = TRACK_WORDS[track]
    else:
        words = track.rsplit("/", 1)[-1].removesuffix(".csv") or "an unnamed track"
    if paper and track != paper:
        words += f" (not the paper's {TRACK_WORDS[paper].removeprefix('the ')})"
    return words


def per_update(result: dict, method: str, key: str) -> list[dict]:
    """A six-iteration result's `key` of each update over the seeds: one {"median", "min", "max", "n"} per
    update (the rows of iterations that ended with an update)."""
    rows = [[r[key] for r in s["methods"][method] if key in r] for s in result["per_seed"]]
    return [
        {"median": float(np.median(v)), "min": float(np.min(v)), "max": float(np.max(v)), "n": len(v)}
        for v in zip(*rows, strict=True)
    ]


def six_epochs_storage(result: dict) -> dict:
    """Fig. 7 in numbers: per update, what each scheme adds to its storage, and for LLPL what its knowledge
    evaluation kept of the drive (eq. 13) and how many seeds' gates accepted the update."""
    methods = result["methods"]
    n = len(per_update(result, methods[0], "stored_increment"))
    rows = [[f"{m}: samples stored", *(med(x, 4) for x in per_update(result, m, "stored_increment"))]
            for m in methods]  # fmt: skip
    if "llpl" in methods:
        rows.append(["llpl: kept by screening", *(med(x, 4) for x in per_update(result, "llpl", "kept"))])
        acc = [[bool(r["accepted"]) for r in s["methods"]["llpl"] if "accepted" in r]
               for s in result["per_seed"]]  # fmt: skip
        rows.append(["llpl: accepted (seeds)", *(f"{sum(v)} of {len(v)}" for v in zip(*acc, strict=True))])
    return table(
        "Samples per update (Fig. 7): added to storage (IL keeps every sample driven, LLL a random 10 %, "
        "LLPL what its memory gains, eq. 16-20) and kept by LLPL's screening (eq. 13); median [min, max] "
        "over seeds",
        ["", *(f"update {i + 1}" for i in range(n))],
        rows,
    )


def curved_road_overall(result: dict) -> dict:
    rows = []
    for m in result["methods"]:
        s = result["summary"]["methods"][m]
        o = s["overall"]
        rows.append(
            [
                m,
                med(o["lateral_mean_abs"]),
                med(o["heading_mean_abs"], 3, 180 / math.pi),
                med(o["steer_rate_rms"], 3, 180 / math.pi),
                med(o["lateral_accel_max"]),
                f"{s['completed']} of {len(result['seeds'])}",
            ]
        )
    return table(
        f"Curved road, overall (sample-weighted over the sections driven; {over_seeds(result)})",
        [
            "method",
            "mean |e_lat| [m]",
            "mean |e_psi| [deg]",
            "steering-rate RMS [deg/s]",
            "max |a_y| [m/s²]",
            "seeds completed",
        ],
        rows,
    )


def curved_road_sections(
    result: dict, key: str = "lateral_mean_abs", scale: float = 1.0, unit: str = "m"
) -> dict:
    sections = result["summary"]["sections"]
    rows = [
        [m, *(med(result["summary"]["methods"][m]["sections"][lab][key], 3, scale) for lab in sections)]
        for m in result["methods"]
    ]
    what = METRIC_NAMES.get(key, key)
    return table(
        f"Curved road per section: {what} [{unit}] ({over_seeds(result)})", ["method", *sections], rows
    )


def fixed_scenario(result: dict) -> dict:
    rows = []
    for m in result["methods"]:
        s = result["summary"][m]
        rows.append(
            [
                m,
                str(s["iterations"]),
                med(s["rmse"][0]),
                med(s["rmse"][-1]),
                med(s["running_mean"][-1]),
                med(s["greedy_rmse"][-1]) if "greedy_rmse" in s else "–",
                med(s["matches_llpl_at"]),
                f"{s['matched']} of {len(result['seeds'])}",
            ]
        )
    return table(
        f"{result['section']} driven repeatedly ({over_seeds(result)})",
        [
            "method",
            "iterations",
            "first RMSE [m]",
            "last RMSE [m]",
            "running mean [m]",
            "last RMSE without exploration noise [m]",
            "matches LLPL at iteration",
            "seeds that matched",
        ],
        rows,
    )


def field_logs(result: dict) -> dict:
    from llpl.experiments.common import reduction, spread

    s = result["summary"]
    rows = []
    held = any(x.get("eval_heldout") for x in result["per_seed"])  # results from before it have none
    # the path from the logs the updates learned from, and the held-out one
    for key, where in (("eval", ""), ("eval_heldout", ", held-out path")):
        evals = [x[key] for x in result["per_seed"] if x.get(key)]
        if not evals:
            continue
        for m in ("il", "llpl"):
            rows.append(
                [
                    m + where,
                    med(spread(e[m]["lateral_mean_abs"] for e in evals)),
                    med(spread(e[m]["heading_mean_abs"] for e in evals), 3, 180 / math.pi),
                    f"{sum(e[m]['completed'] for e in evals)} of {len(evals)}",
                ]
            )
        lat, head = (
            spread(reduction(e["llpl"][k], e["il"][k]) for e in evals)
            for k in ("lateral_mean_abs", "heading_mean_abs")
        )
        rows.append([f"LLPL vs IL{where} [%]", med(lat), med(head), ""])
    return table(
        "Synthetic field logs (simulated, not real): evaluation on the path extracted from the logs "
        + ("and on a held-out path from a log no policy learned from " if held else "")
        + f"({s['updates_accepted']} of {s['updates']} updates accepted; {over_seeds(result)})",
        ["policy", "mean |e_lat| [m]", "mean |e_psi| [deg]", "completed"],
        rows,
    )


def sweep(rows_in: list[dict]) -> dict:
    rows = [
        [
            r["method"],
            r["vehicle"],
            r["track"],
            str(r["seed"]),
            num(r["first"]["lateral_mean_abs"]),
            num(r["final"]["lateral_mean_abs"]),
            num(r["final"]["lateral_rmse"]),
            num(r["seconds"], 3),
        ]
        for r in rows_in
    ]
    return table(
        "Sweep (first and last drive)",
        [
            "method",
            "vehicle",
            "track",
            "seed",
            "first mean |e_lat| [m]",
            "last mean |e_lat| [m]",
            "last lateral RMSE [m]",
            "wall [s]",
        ],
        rows,
    )


def key_values(title: str, d: dict) -> dict:
    return table(title, ["setting", "value"], [[str(k), str(v)] for k, v in d.items()])
