"""The report: `report.md` (figures as PNG files next to it) and `report.html` (one self-contained file,
figures embedded as base64 PNG), assembled from results.json. Nothing in it is written by hand except the
headings' templates (`heading`: filled with each result's iterations, sections and track) and the templates
of `llpl.experiments.paper`, which are filled with measured numbers.
"""

from __future__ import annotations

import base64
import html as _html
import json
from pathlib import Path as FsPath

from llpl.files import atomic_write
from llpl.report import tables as T

# each section's heading: a template `heading` fills from the result ({track}, {revisits}, {iterations},
# {methods}, {sections}, {section}; capitalised: the same with a capital first letter), in the report's order
SECTIONS = (
    ("dlc_revisits", "1. {Track}: initial policy and {revisits} (paper Fig. 4-5)"),
    ("dlc_gap", "1b. {Track}, from a demonstration at 15 and 20 m/s only"),
    ("robustness", "1c. Initial policies from an offset and on other plants (paper Fig. 5, extended)"),
    ("six_epochs", "2. {Iterations}{on}: {methods} (paper Fig. 6-8)"),
    ("six_gap", "2b. {Iterations}{on}, from a demonstration at 15 and 20 m/s only"),
    ("curved_road", "3. {Track}, {sections} (paper Fig. 9-11)"),
    ("fixed_scenario", "4. Fixed scenario, {section} of {track}, repeated (paper Fig. 12)"),
    ("field_logs", "5. Synthetic field logs (paper Fig. 13-14; simulated logs, not real ones)"),
    ("sweep", "Sweep"),
)
# the paper's track of each experiment's heading (`tables.track_words`)
PAPER_TRACKS = {"dlc_revisits": "dlc", "six_epochs": "dlc", "curved_road": "curved-road",
                "fixed_scenario": "curved-road"}  # fmt: skip
METHOD_WORDS = {"il": "IL", "lll": "direct LLL", "llpl": "LLPL"}


def heading(name: str, result: dict) -> str:
    """The report's heading of experiment `name`, filled from its result: the track it drove (named where
    it is not the paper's), its revisits, iterations or sections as run (a --quick run's fewer iterations, a
    --road's sections). KeyError, TypeError ... where the result lacks a field the heading needs."""
    kind = result.get("name", name)
    track = T.track_words(result, PAPER_TRACKS.get(kind, ""))
    words = {"on": "" if result.get("track") == "dlc" else f" on {track}"}
    if kind == "dlc_revisits":
        words["revisits"] = _plural(len(result["labels"]) - 1, "revisit")
    elif kind == "six_epochs":
        first = result["summary"][result["methods"][0]]
        words["iterations"] = _plural(len(first["lateral_rmse"]), "iteration")
        methods = [METHOD_WORDS.get(m, m) for m in result["methods"]]
        words["methods"] = ", ".join(methods[:-1]) + " and " + methods[-1] if len(methods) > 1 else methods[0]
    elif kind == "curved_road":
        words["sections"] = _plural(len(result["summary"]["sections"]), "section")
    elif kind == "fixed_scenario":
        words["section"] = str(result["section"])
    words |= {k.capitalize(): v[:1].upper() + v[1:] for k, v in words.items()}
    # the track, in a heading's first words a built-in one as "Double lane change", a CSV's name as it is
    builtin = result.get("track") in T.TRACK_WORDS
    words |= {"track": track, "Track": track.removeprefix("the ").capitalize() if builtin else track}
    return dict(SECTIONS).get(name, name).format(**words)


def _plural(n: int, what: str) -> str:
    return f"{T.count_words(n)} {what}{'s' * (n != 1)}"


# the fields of results.json the report reads, and what each must be (a number: int or float)
DOC_FIELDS = {
    "meta": dict,
    "results": dict,
    "configs": dict,
    "comparison": list,
    "meta.wall_seconds": (int, float),
    "meta.experiment_seconds": dict,
    "meta.resumed": dict,
    "meta.versions": dict,
}
CLAIM_FIELDS = ("what", "paper", "unit", "ours", "status", "sentence")  # a row of "comparison"


def check_doc(doc, fn: FsPath) -> None:
    """ValueError naming `fn` and the field where results.json's `doc` lacks "meta" or "results" or holds
    a field of another type than the report reads (`DOC_FIELDS`; a hand-edited file, another program's)."""

    def fail(field: str, want: str, got) -> None:
        raise ValueError(f"{fn}: field {field!r} must be {want}, got {json.dumps(got)[:80]}")

    if not isinstance(doc, dict):
        fail("(top level)", "an object", doc)
    for key in ("meta", "results"):
        if key not in doc:
            raise ValueError(f"{fn}: field {key!r} missing")
    for field, kind in DOC_FIELDS.items():
        parent, _, key = field.rpartition(".")
        holder = doc[parent] if parent else doc
        if key in holder and (not isinstance(holder[key], kind) or isinstance(holder[key], bool)):
            fail(field, "a number" if kind == (int, float) else f"an {'object' if kind is dict else 'array'}",
                 holder[key])  # fmt: skip
    for name, secs in doc["meta"].get("experiment_seconds", {}).items():
        if not isinstance(secs, int | float) or isinstance(secs, bool):
            fail(f"meta.experiment_seconds.{name}", "a number", secs)
    for name, when in doc["meta"].get("resumed", {}).items():
        if not isinstance(when, str):
            fail(f"meta.resumed.{name}", "a time (a string)", when)
    for i, row in enumerate(doc.get("comparison", [])):
        if not isinstance(row, dict) or any(k not in row for k in CLAIM_FIELDS):
            fail(f"comparison[{i}]", f"an object with {', '.join(CLAIM_FIELDS)}", row)
        if not isinstance(row["ours"], dict) or "n" not in row["ours"]:
            fail(f"comparison[{i}].ours", "a spread object (median, min, max, n)", row["ours"])


def _figures(name: str, result: dict) -> list[tuple[str, object]]:
    """(file name, figure) for the experiment `name`; what is drawn follows the result's own kind
    (`result["name"]`), so a variant of an experiment (dlc_gap, six_gap) gets its figures under its name."""
    from llpl.report import figures as F

    kind = result.get("name", name)
    if kind == "dlc_revisits":
        return [(name, F.dlc_revisits_figure(result))]
    if kind == "robustness":
        return [(name, F.robustness_figure(result))]
    if kind == "six_epochs":
        return [(name, F.six_epochs_figure(result))]
    if kind == "curved_road":
        return [
            ("road_map", F.road_map_figure(result)),
            ("curved_road_traces", F.curved_road_traces_figure(result)),
            ("curved_road_sections", F.curved_road_sections_figure(result)),
        ]
    if kind == "fixed_scenario":
        return [("fixed_scenario", F.fixed_scenario_figure(result))]
    if kind == "field_logs":
        return [("field_logs", F.field_logs_figure(result))]
    if kind == "sweep":
        return [("sweep", F.sweep_figure(result["rows"]))]
    return []


def _tables(name: str, result: dict) -> list[dict]:
    import math

    kind = result.get("name", name)
    if kind == "dlc_revisits":
        return [t for t in (T.dlc_revisits(result), T.dlc_other_speeds(result)) if t is not None]
    if kind == "robustness":
        return [T.robustness(result)]
    if kind == "six_epochs":
        return [T.six_epochs(result), T.six_epochs_storage(result)]
    if kind == "curved_road":
        return [
            T.curved_road_overall(result),
            T.curved_road_sections(result),
            T.curved_road_sections(result, "heading_mean_abs", 180 / math.pi, "deg"),
            T.curved_road_sections(result, "steer_rate_rms", 180 / math.pi, "deg/s"),
        ]
    if kind == "fixed_scenario":
        return [T.fixed_scenario(result)]
    if kind == "field_logs":
        return [T.field_logs(result)]
    if kind == "sweep":
        return [T.sweep(result["rows"])]
    return []


def _resumed(meta: dict) -> str:
    """What the wall time leaves out: the experiments taken from an earlier run (`reproduce --resume`)."""
    n = len(meta.get("resumed") or {})
    return f" (this run's; {n} experiment{'s' * (n != 1)} taken from an earlier one)" if n else ""


def build_report(
    out: str | FsPath, doc: dict | None = None, problems: list[str] | None = None
) -> tuple[FsPath, FsPath]:
    """Write out/report.md, out/report.html and out/figures/*.png from `doc` (default: out/results.json).
    doc: {"meta": {...}, "configs": {name: config}, "results": {name: result}, "comparison": [...]}.
    An experiment whose result lacks a field its tables or figures need (a file edited by hand, or written
    by another version) gets a marked gap in its section instead of its tables, and a line in `problems`."""
    from llpl.report.figures import save

    out = FsPath(out)
    if doc is None:
        fn = out / "results.json"
        if not fn.exists():
            raise FileNotFoundError(f"{fn}: no results to build a report from (run `llpl reproduce` first)")
        try:
            doc = json.loads(fn.read_text())
        except ValueError as exc:
            raise ValueError(f"{fn}: not valid JSON: {exc}") from exc
    check_doc(doc, out / "results.json")
    meta, results = doc["meta"], doc["results"]
    comparison = doc.get("comparison") or []
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    md = [f"# {meta.get('title', 'llpl: the paper reproduced')}", ""]
    ht = [f"<h1>{_html.escape(meta.get('title', 'llpl: the paper reproduced'))}</h1>"]
    intro = (
        f"Generated by `{meta.get('command', 'llpl reproduce')}` on {meta.get('finished', '?')}; wall time "
        f"{meta.get('wall_seconds', float('nan')):.0f} s{_resumed(meta)}; seeds {meta.get('seeds')}. Every "
        "number below is computed by the code from results.json; the field-log experiment uses synthetic "
        "field logs (simulated), not real ones."
    )
    md += [intro, ""]
    ht.append(f"<p>{_html.escape(intro)}</p>")
    if comparison:
        t = T.headline(comparison)
        md += ["## Paper versus us", "", T.markdown(t)]
        ht += ["<h2>Paper versus us</h2>", T.html(t)]
    for name, _ in SECTIONS:
        if name not in results:
            continue
        result = results[name]
        try:
            title = heading(name, result)
        except (KeyError, IndexError, TypeError, AttributeError, ValueError):  # its gap below says why
            title = name
        md += [f"## {title}", ""]
        ht.append(f"<h2>{_html.escape(title)}</h2>")
        secs = meta.get("experiment_seconds", {}).get(name)
        if secs is not None:
            when = meta.get("resumed", {}).get(name)
            line = f"Wall time: {secs:.0f} s."
            if when:
                line = (f"Wall time: {secs:.0f} s, in an earlier run into this folder that finished it at "
                        f"{when} with the same settings, seeds and code (taken up by --resume).")  # fmt: skip
            md += [line, ""]
            ht.append(f"<p>{_html.escape(line)}</p>")
        try:
            tables, figures = _tables(name, result), list(_figures(name, result))
        except (KeyError, IndexError, TypeError, AttributeError, ValueError) as exc:
            gap = (f"Not drawn: results.json's {name!r} lacks what its tables and figures need "
                   f"({type(exc).__name__}: {exc}); was the file edited, or written by another "
                   "version?")  # fmt: skip
            md += [f"**{gap}**", ""]
            ht.append(f"<p><strong>{_html.escape(gap)}</strong></p>")
            if problems is not None:
                problems.append(gap)
            continue
        for t in tables:
            md.append(T.markdown(t))
            ht.append(T.html(t))
        for fig_name, fig in figures:
            fn = save(fig, figdir / f"{fig_name}.png")
            md += [f"![{fig_name}](figures/{fn.name})", ""]
            b64 = base64.b64encode(fn.read_bytes()).decode()
            ht.append(f'<figure><img alt="{fig_name}" src="data:image/png;base64,{b64}"/></figure>')
    md += ["## Settings", ""]
    ht.append("<h2>Settings</h2>")
    for name, cfg in doc.get("configs", {}).items():
        block = json.dumps(cfg, indent=1)
        md += [f"<details><summary>{name}</summary>", "", "```json", block, "```", "</details>", ""]
        ht.append(
            f"<details><summary>{_html.escape(name)}</summary><pre>{_html.escape(block)}</pre></details>"
        )
    run = {
        k: meta[k] for k in ("command", "quick", "seeds", "started", "finished", "wall_seconds") if k in meta
    }
    run.update({f"time {k} [s]": f"{v:.1f}" for k, v in meta.get("experiment_seconds", {}).items()})
    for t in (T.key_values("Run", run), T.key_values("Software and machine", meta.get("versions", {}))):
        md.append(T.markdown(t))
        ht.append(T.html(t))
    style = (
        "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}table{border-collapse:collapse;"
        "margin:1em 0}td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px}caption{font-weight:bold;"
        "text-align:left}img{max-width:100%}"
    )
    page = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>llpl report</title><style>{style}</style>"
        f"</head><body>{''.join(ht)}</body></html>"
    )
    md_fn, html_fn = out / "report.md", out / "report.html"
    atomic_write(md_fn, "\n".join(md))
    atomic_write(html_fn, page)
    return html_fn, md_fn
