"""The report: `report.md` (figures as PNG files next to it) and `report.html` (one self-contained file,
figures embedded as base64 PNG), assembled from results.json. Nothing in it is written by hand except the
fixed headings and the templates of `llpl.experiments.paper`, which are filled with measured numbers.
"""

from __future__ import annotations

import base64
import html as _html
import json
from pathlib import Path as FsPath

from llpl.files import atomic_write
from llpl.report import tables as T

SECTIONS = (
    ("dlc_revisits", "1. Double lane change: initial policy and two revisits (paper Fig. 4-5)"),
    ("dlc_gap", "1b. Double lane change, from a demonstration at 15 and 20 m/s only"),
    ("robustness", "1c. Initial policies from an offset and on other plants (paper Fig. 5, extended)"),
    ("six_epochs", "2. Six iterations: IL, direct LLL and LLPL (paper Fig. 6-8)"),
    ("six_gap", "2b. Six iterations, from a demonstration at 15 and 20 m/s only"),
    ("curved_road", "3. Curved road, seven sections (paper Fig. 9-11)"),
    ("fixed_scenario", "4. Fixed scenario, repeated (paper Fig. 12)"),
    ("field_logs", "5. Synthetic field logs (paper Fig. 13-14; simulated logs, not real ones)"),
    ("sweep", "Sweep"),
)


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
    for key in ("meta", "results"):
        if key not in doc:
            raise ValueError(f"{out / 'results.json'}: field {key!r} missing")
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
    for name, heading in SECTIONS:
        if name not in results:
            continue
        result = results[name]
        md += [f"## {heading}", ""]
        ht.append(f"<h2>{_html.escape(heading)}</h2>")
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
