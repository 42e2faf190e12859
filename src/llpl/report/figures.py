"""All plotting lives here (the only module importing matplotlib). Functions take data, return a Figure
or write a PNG."""

from __future__ import annotations

from collections import Counter
from pathlib import Path as FsPath

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter  # noqa: E402

from llpl.report.tables import per_update  # noqa: E402
from llpl.track.path import Path  # noqa: E402
from llpl.types import Log  # noqa: E402


def save(fig, filename: str | FsPath) -> FsPath:
    fn = FsPath(filename)
    fn.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(fn, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return fn


def rollout_figure(path: Path, logs: dict[str, Log], title: str = ""):
    """Path, lateral and heading error over distance, and steering, for one or more runs."""
    fig, ax = plt.subplots(2, 2, figsize=(12, 7))
    ax[0, 0].plot(path.x, path.y, "k--", lw=1, label="reference")
    for label, log in logs.items():
        tr, c = log["truth"], log["control"]
        ax[0, 0].plot(tr["x"], tr["y"], lw=1, label=label)
        ax[0, 1].plot(c["s"], c["e_lat"], lw=1, label=label)
        ax[1, 0].plot(c["s"], np.degrees(c["e_psi"]), lw=1, label=label)
        line = ax[1, 1].plot(c["s"], np.degrees(tr["delta"]), lw=1, label=label)[0]
        if "fallback" in c:  # a policy's fallback drove these stretches (`llpl simulate --fallback`)
            _shade(c["s"], np.asarray(c["fallback"]) > 0, [ax[0, 1], ax[1, 1]], line.get_color())
    ax[0, 0].set(xlabel="x [m]", ylabel="y [m]", title="path")
    ax[0, 0].axis("equal")
    ax[0, 1].set(xlabel="s [m]", ylabel="lateral error [m]")
    ax[1, 0].set(xlabel="s [m]", ylabel="heading error [deg]")
    ax[1, 1].set(xlabel="s [m]", ylabel="steering angle [deg]")
    _section_lines(path, [ax[0, 1], ax[1, 0], ax[1, 1]])
    for a in ax.flat:
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _shade(s: np.ndarray, on: np.ndarray, axes, color) -> None:
    """Shade the spans of s where `on` holds (one label, "fallback", for the legend)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    for k, (i, j) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        for a in axes:
            a.axvspan(s[i], s[j - 1], color=color, alpha=0.15, lw=0, label="fallback" if k == 0 else None)
    if len(edges):
        axes[0].legend(fontsize=8)


def _section_lines(path: Path, axes) -> None:
    if len(path.sections) < 2:
        return
    for label in path.sections[1:]:
        s0, _ = path.section_range(label)
        for a in axes:
            a.axvline(s0, color="grey", ls=":", lw=0.8)


def coverage_figure(cov, title: str = ""):
    """A log's coverage (llpl.data.dataset.Coverage): time per speed x curvature bin, and the steering
    histogram. Curvature bins are uneven (finer near straight), so the heat map is drawn on bin indices."""
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1.6, 1]})
    h = cov.speed_curvature
    im = ax[0].imshow(np.log10(h + 0.1).T, origin="lower", aspect="auto", cmap="viridis", vmin=-1)
    ks = cov.curvature_edges
    ax[0].set_xticks(np.arange(len(cov.speed_edges)) - 0.5, [f"{v:g}" for v in cov.speed_edges], fontsize=8)
    ax[0].set_yticks(np.arange(len(ks)) - 0.5, [f"{k:g}" for k in ks], fontsize=8)
    for i in range(h.shape[0]):
        for j in range(h.shape[1]):
            if h[i, j] >= 1.0:
                ax[0].text(i, j, f"{h[i, j]:.0f}", ha="center", va="center", fontsize=6, color="w")
    ax[0].set(xlabel="speed [m/s]", ylabel="curvature r / v [1/m]", title="time per bin [s] (log colour)")
    fig.colorbar(im, ax=ax[0], label="log10(time [s] + 0.1)")
    centres = 0.5 * (cov.steering_edges[1:] + cov.steering_edges[:-1])
    ax[1].bar(centres, cov.steering, width=np.diff(cov.steering_edges) * 0.9)
    ax[1].set(xlabel="steering angle [rad]", ylabel="time [s]", title="steering")
    ax[1].grid(alpha=0.3)
    head = f"{cov.duration:.0f} s, {cov.moving:.0f} s moving, {len(cov.gaps)} gaps"
    head += f", {100 * cov.occupied:.0f}% of bins covered"
    fig.suptitle(f"{title}: {head}" if title else head)
    fig.tight_layout()
    return fig


def bench_scaling_figure(scaling: dict):
    """Knowledge-evaluation time against data size, tree against brute force, log-log."""
    rows = scaling["rows"]
    fig, ax = plt.subplots(figsize=(6, 4))
    n = [r["n"] for r in rows]
    slope = scaling["loglog_slope"]
    ax.loglog(n, [r["tree_s"] for r in rows], "o-", label=f"k-d tree (slope {slope['tree']:.2f})")
    brute = [(r["n"], r["brute_s"]) for r in rows if r["brute_s"] is not None]
    if brute:
        ax.loglog(*zip(*brute, strict=True), "s--", label=f"brute force (slope {slope['brute']:.2f})")
    ax.set(xlabel="memory size = incremental size [samples]", ylabel="screening time [s]")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------------------
# the paper's section IV, from the results of llpl.experiments (plain dicts); one function per figure
def _seeds(result: dict) -> str:
    n = len(result["seeds"])
    return f"{n} seed" + "s" * (n != 1)


def _band(ax, x, stats: list[dict], label: str, style: str = "o-"):
    """Median line with a min-max band over seeds (stats: llpl.experiments.common.spread dicts)."""
    med = [s["median"] for s in stats]
    line = ax.plot(x, med, style, label=label, ms=4)[0]
    if np.issubdtype(np.asarray(x).dtype, np.integer):  # iterations, updates: no tick at 1.25
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.fill_between(
        x, [s["min"] for s in stats], [s["max"] for s in stats], color=line.get_color(), alpha=0.15
    )
    return line


def dlc_revisits_figure(result: dict):
    """Fig. 4-5: paths, lateral and heading deviation over distance of the initial policy and the revisits
    (first seed), and the convergence from a lateral perturbation on a straight road."""
    seed = result["per_seed"][0]
    fig, ax = plt.subplots(2, 2, figsize=(12, 7))
    for d in seed["drives"]:
        tr = d["trace"]
        ax[0, 0].plot(tr["x"], tr["y"], lw=1, label=d["label"])
        ax[0, 1].plot(tr["s"], tr["e_lat"], lw=1, label=d["label"])
        ax[1, 0].plot(tr["s"], np.degrees(tr["e_psi"]), lw=1, label=d["label"])
        cv = d["convergence"]["trace"]
        ax[1, 1].plot(cv["s"], cv["e_lat"], lw=1, label=d["label"])
    top = seed.get("ceiling")
    if top is not None:  # the ceiling's mean deviation: the level complete scenario data reaches
        ax[0, 1].axhline(top["metrics"]["lateral_mean_abs"], color="k", ls=":", lw=1,
                         label=f"ceiling mean |e| ({top['drives']} scenario drives)")  # fmt: skip
    ax[0, 0].set(xlabel="x [m]", ylabel="y [m]", title=f"paths ({result['track']}, seed {seed['seed']})")
    ax[0, 1].set(xlabel="s [m]", ylabel="lateral deviation [m]", title="lateral deviation (Fig. 4)")
    ax[1, 0].set(xlabel="s [m]", ylabel="heading deviation [deg]", title="heading deviation")
    ax[1, 1].set(xlabel="s [m]", ylabel="lateral deviation [m]", title="convergence from an offset (Fig. 5)")
    return _finish(fig, ax)


def robustness_figure(result: dict):
    """The initial policies' lateral deviation over distance: from an offset beside a straight road at each
    speed (left) and on the track from the path, from an offset and on the other plants (right); every seed,
    one colour per case, a failed drive dashed."""
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
    colours = [{}, {}]  # per axis: case -> colour
    for s in result["per_seed"]:
        for d in s["drives"]:
            k = 0 if d["kind"] == "straight" else 1
            line = ax[k].plot(d["trace"]["s"], d["trace"]["e_lat"], "--" if d["failed"] else "-", lw=0.8,
                              color=colours[k].get(d["case"]))[0]  # fmt: skip
            colours[k].setdefault(d["case"], line.get_color())
    for a, title, cs in zip(ax, ("beside a straight road", result["track"]), colours, strict=True):
        a.set(
            xlabel="s [m]",
            ylabel="lateral deviation [m]",
            title=f"{title} ({_seeds(result)}; dashed: failed)",
        )
        a.grid(alpha=0.3)
        a.legend(handles=[Line2D([], [], color=c, label=case) for case, c in cs.items()], fontsize=8)
    fig.tight_layout()
    return fig


def six_epochs_figure(result: dict):
    """Fig. 6-8: lateral RMSE per iteration, samples stored per update, update time per update (median and
    min-max over seeds) for IL, LLL and LLPL."""
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for m in result["methods"]:
        s = result["summary"][m]
        _band(ax[0], np.arange(1, len(s["lateral_rmse"]) + 1), s["lateral_rmse"], m)
        k = np.arange(1, len(s["stored_increment"]) + 1)
        line = _band(ax[1], k, s["stored_increment"], m, "s-")
        if m == "llpl":  # what the knowledge evaluation kept of each drive (eq. 13), before the gate
            ax[1].plot(k, [x["median"] for x in per_update(result, m, "kept")], "s--", ms=4,
                       color=line.get_color(), label="llpl: kept by screening")  # fmt: skip
        _band(ax[2], k, s["update_seconds"], m, "^-")
    ax[0].set(
        xlabel="iteration",
        ylabel="lateral RMSE [m]",
        title=f"tracking per iteration (Fig. 6; {_seeds(result)})",
    )
    ax[1].set(xlabel="update", ylabel="samples", title="stored per update (Fig. 7)")
    ax[2].set(xlabel="update", ylabel="update time [s]", title="update time (Fig. 8)", yscale="log")
    return _finish(fig, ax)


def road_map_figure(result: dict):
    """Fig. 9: the road in bird's view coloured by section, and its curvature over distance."""
    road = result["road"]
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
    x, y, sec = np.asarray(road["x"]), np.asarray(road["y"]), np.asarray(road["section"])
    for k, label in enumerate(road["labels"]):
        m = sec == k
        ax[0].plot(x[m], y[m], lw=2, label=label)
        ax[1].plot(np.asarray(road["s"])[m], np.asarray(road["kappa"])[m], lw=1, label=label)
    ax[0].set(xlabel="x [m]", ylabel="y [m]", title="curved road (Fig. 9a)")
    ax[0].axis("equal")
    ax[1].set(xlabel="s [m]", ylabel="curvature [1/m]", title="curvature per section (Fig. 9b)")
    return _finish(fig, ax, fontsize=7, ncol=2)


def curved_road_traces_figure(result: dict):
    """Fig. 10: lateral deviation, heading deviation and steering over distance, every method (first seed)."""
    seed = result["per_seed"][0]
    fig, ax = plt.subplots(3, 1, figsize=(13, 8), sharex=True)

    def joined(traces, key):  # the stretches one after the other, a gap (NaN) between them: where only a
        # share of each section was driven (the quick run), no line is drawn across what was not
        return np.concatenate([np.append(np.asarray(t[key], dtype=float), np.nan) for t in traces])

    for m, r in seed["methods"].items():
        if not r.get("traces"):
            continue
        s = joined(r["traces"], "s")
        ax[0].plot(s, joined(r["traces"], "e_lat"), lw=0.7, label=m)
        ax[1].plot(s, np.degrees(joined(r["traces"], "e_psi")), lw=0.7, label=m)
        ax[2].plot(s, np.degrees(joined(r["traces"], "delta")), lw=0.7, label=m)
    for _, s0, _ in result["road"]["spans"][1:]:
        for a in ax:
            a.axvline(s0, color="grey", ls="--", lw=0.8)
    ax[0].set(ylabel="lateral dev. [m]", title=f"curved road, seed {seed['seed']} (Fig. 10)")
    ax[1].set(ylabel="heading dev. [deg]")
    ax[2].set(ylabel="steering [deg]", xlabel="s [m]")
    return _finish(fig, ax, fontsize=7, ncol=4)


def curved_road_sections_figure(result: dict):
    """Fig. 11: mean lateral and heading deviation and steering-rate RMS per section (median over seeds,
    whiskers min-max), on log axes: the methods differ by orders of magnitude (millimetres against metres)."""
    sections = result["summary"]["sections"]
    methods = result["methods"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    width = 0.8 / max(len(methods), 1)
    keys = [
        ("lateral_mean_abs", "mean |lateral dev.| [m]", 1.0),
        ("heading_mean_abs", "mean |heading dev.| [deg]", 180 / np.pi),
        ("steer_rate_rms", "steering-rate RMS [deg/s]", 180 / np.pi),
    ]
    for i, m in enumerate(methods):
        x = np.arange(len(sections)) + (i - (len(methods) - 1) / 2) * width
        for a, (k, _, f) in zip(ax, keys, strict=True):
            st = [result["summary"]["methods"][m]["sections"][lab][k] for lab in sections]
            med = np.array([s["median"] for s in st]) * f
            err = np.array([[s["median"] - s["min"], s["max"] - s["median"]] for s in st]).T * f
            a.bar(x, med, width, yerr=err, capsize=2, label=m)
    for a, (_, lab, _) in zip(ax, keys, strict=True):
        a.set_xticks(np.arange(len(sections)), sections)
        a.set(ylabel=lab, yscale="log")
        a.grid(alpha=0.3, axis="y", which="both")
    ax[0].set_title("lateral (Fig. 11a)")
    ax[1].set_title("heading (Fig. 11b)")
    ax[2].set_title("smoothness")
    fig.legend(*ax[0].get_legend_handles_labels(), loc="upper center", ncol=len(methods), fontsize=9)
    fig.suptitle(f"median, whiskers min-max over {_seeds(result)}", y=0.04, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 0.92))
    return fig


def fixed_scenario_figure(result: dict):
    """Fig. 12: RMSE of each iteration (dashed) and its running mean (solid), median over seeds; for the
    actor-critic also its drive without the exploration noise (dotted)."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for m in result["methods"]:
        s = result["summary"][m]
        x = np.arange(1, len(s["rmse"]) + 1)
        line = _band(ax, x, s["running_mean"], f"{m} (running mean)", "-")
        ax.plot(
            x, [v["median"] for v in s["rmse"]], "--", color=line.get_color(), lw=1, label=f"{m} (iteration)"
        )
        if "greedy_rmse" in s:
            ax.plot(x, [v["median"] for v in s["greedy_rmse"]], ":", color=line.get_color(), lw=1.5,
                    label=f"{m} (iteration, no exploration)")  # fmt: skip
    ax.set(
        xlabel="iteration",
        ylabel="lateral RMSE [m]",
        title=f"{result['section']} driven repeatedly (Fig. 12; median, band min-max over {_seeds(result)})",
    )
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(LogLocator(subs=(1, 2, 5)))  # iterations 1, 2, 5, 10, not 2x10^0
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_yscale("log")  # the actor-critic's metres would flatten LLPL's millimetres into one line
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def field_logs_figure(result: dict):
    """Fig. 13-14: a stretch of the imported synthetic field log (IMU yaw rate, lateral acceleration, the
    10 Hz steering), the path extracted from the logs, and the deviations of IL and LLPL along it; below,
    the same on the held-out path (results that have one)."""
    seed = result["per_seed"][0]
    raw = seed["raw"]
    drives = [("path", "eval", "path from the logs (Fig. 14a)", " (Fig. 14b)", " (Fig. 14c)")]
    if seed.get("eval_heldout"):
        drives.append(("heldout_path", "eval_heldout", "held-out path (from a log nothing learned)", "", ""))
    fig, ax = plt.subplots(1 + len(drives), 3, figsize=(15, 3.5 * (1 + len(drives))))
    ax[0, 0].plot(raw["t"], raw["yaw_rate"], lw=0.6)
    ax[0, 0].set(xlabel="t [s]", ylabel="yaw rate [rad/s]", title="synthetic field log: IMU 100 Hz (Fig. 13)")
    ax[0, 1].plot(raw["t"], raw["accel_y"], lw=0.6)
    ax[0, 1].set(xlabel="t [s]", ylabel="lateral accel. [m/s²]", title="IMU lateral acceleration")
    ax[0, 2].step(raw["steer_t"], raw["steer"], where="post", lw=0.8)
    ax[0, 2].set(xlabel="t [s]", ylabel="steering [rad]", title="steering 10 Hz")
    for row, (path_key, eval_key, title, lat, head) in enumerate(drives, start=1):
        a = ax[row]
        a[0].plot(seed[path_key]["x"], seed[path_key]["y"], "k--", lw=1, label="extracted path")
        for m, ev in seed[eval_key].items():
            tr = ev["trace"]
            a[0].plot(tr["x"], tr["y"], lw=0.8, label=m)
            a[1].plot(tr["s"], tr["e_lat"], lw=0.8, label=m)
            a[2].plot(tr["s"], np.degrees(tr["e_psi"]), lw=0.8, label=m)
        a[0].set(xlabel="x [m]", ylabel="y [m]", title=title)
        a[0].axis("equal")
        a[1].set(xlabel="s [m]", ylabel="lateral dev. [m]", title="lateral" + lat)
        a[2].set(xlabel="s [m]", ylabel="heading dev. [deg]", title="heading" + head)
        for b in a:
            b.legend(fontsize=8)
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def sweep_figure(rows: list[dict], metric: str = "lateral_mean_abs"):
    """A sweep's final metric per (method, vehicle, track) cell: median and min-max over seeds."""
    cells: dict[str, list[float]] = {}
    for r in rows:
        cells.setdefault(f"{r['method']}\n{r['vehicle']}\n{r['track']}", []).append(r["final"][metric])
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(cells)), 4))
    for i, v in enumerate(cells.values()):
        v = np.asarray(v, dtype=float)
        ax.bar(
            i,
            np.nanmedian(v),
            0.6,
            yerr=[[np.nanmedian(v) - np.nanmin(v)], [np.nanmax(v) - np.nanmedian(v)]],
            capsize=3,
        )
        ax.set_xticks(range(len(cells)), list(cells), fontsize=7)
    ax.set(ylabel=metric, title="sweep: last drive, median over seeds")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def evolve_figure(summary: dict, metric: str = "lateral_mean_abs"):
    """One `llpl evolve` run (its results.json): the metric of every drive, overall and per section, with
    the share of its steps out of distribution (right axis: it falls as accepted updates add what the
    policy learned from), and every update's screening (samples screened and kept, memory size) with the
    gate's decision."""
    its = summary["iterations"]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    x = np.arange(len(its))
    ax[0].plot(x, [it["metrics"]["all"][metric] for it in its], "o-", color="k", lw=2, label="all")
    sections = [k for k in its[0]["metrics"] if k != "all"]
    for k in sections if len(sections) > 1 else []:
        y = [it["metrics"].get(k, {}).get(metric, np.nan) for it in its]
        ax[0].plot(x, y, ".-", lw=1, label=f"section {k}")
    ax[0].set_xticks(x, [f"{it['label']}\nversion {it['policy_version']}" for it in its], fontsize=8)
    ax[0].set(ylabel=f"{metric} [m]", title="each drive")
    if all("safety" in it for it in its):
        share = [100 * it["safety"]["ood"] / max(it["safety"]["steps"], 1) for it in its]
        ood = ax[0].twinx()
        ood.plot(x, share, "d--", color="0.5", lw=1)
        ood.set_ylim(0, 1.15 * max(share + [1e-3]))
        ood.set_ylabel("out of distribution [% of steps]")
        ax[0].plot([], [], "d--", color="0.5", lw=1, label="out of distribution (right)")  # one legend
    updates = [u for it in its for u in it.get("updates", [])]
    n = np.arange(1, len(updates) + 1)
    memory = [u["memory_size"] for u in updates]  # what the lineage holds after it (a rejection keeps M)
    ax[1].bar(n - 0.2, [u["screened"] or 0 for u in updates], 0.4, color="C0", label="screened")
    ax[1].bar(n + 0.2, [u["kept"] or 0 for u in updates], 0.4, color="C1", label="kept")
    ax[1].plot(n, memory, "s-", color="C4", label="memory after it")
    top = 1.08 * max([u["screened"] or 0 for u in updates] + memory + [1])
    ok = np.array([u["accepted"] for u in updates], dtype=bool)
    ax[1].plot(n[ok], np.full(ok.sum(), top), "o", color="C2", label="accepted")
    ax[1].plot(n[~ok], np.full((~ok).sum(), top), "x", color="C3", label="rejected")
    # the road's verdict at the start of an update: the version accepted by the update before drove worse
    back = np.array([bool((u.get("road") or {}).get("rolled_back")) for u in updates], dtype=bool)
    if back.any():
        ax[1].plot(
            n[back] - 1, np.full(back.sum(), 0.93 * top), "v", color="C1", label="rolled back by the road"
        )
    why = Counter(u.get("rejected_by") or "gate" for u in updates if not u["accepted"])
    title = f"each update: {ok.sum()} of {len(updates)} accepted"
    title += f", {back.sum()} rolled back by the road" if back.any() else ""
    title += f" (refused: {', '.join(f'{k} {v}' for k, v in why.most_common())})" if why else ""
    ax[1].set_xticks(n)
    ax[1].set(xlabel="update", ylabel="samples", ylim=(0, 1.3 * top), title=title)
    return _finish(fig, ax)


def _finish(fig, ax, **legend):
    """Grid and legend on every axis (legend options: matplotlib's; default fontsize 8), tight layout."""
    for a in np.ravel(ax):
        a.grid(alpha=0.3)
        a.legend(**{"fontsize": 8, **legend})
    fig.tight_layout()
    return fig
