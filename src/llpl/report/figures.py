"""All plotting lives here (the only module importing matplotlib). Functions take data, return a Figure
or write a PNG."""

from __future__ import annotations

from pathlib import Path as FsPath

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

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
        ax[1, 1].plot(c["s"], np.degrees(tr["delta"]), lw=1, label=label)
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


def _section_lines(path: Path, axes) -> None:
    if len(path.sections) < 2:
        return
    for label in path.sections[1:]:
        s0, _ = path.section_range(label)
        for a in axes:
            a.axvline(s0, color="grey", ls=":", lw=0.8)


def knowledge_increment_figure(schemes: dict[str, list[dict]], title: str = ""):
    """The paper's Fig. 7: per update (pass), samples kept by the screening (eq. 13) and the change of the
    episodic memory size (eq. 16-20). `schemes`: name -> one dict per pass with "kept" and
    "memory_increment" (e.g. the lifelong loop's update records or `update_memory` stats)."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / max(len(schemes), 1)
    for i, (name, passes) in enumerate(schemes.items()):
        x = np.arange(1, len(passes) + 1) + (i - (len(schemes) - 1) / 2) * width
        ax[0].bar(x, [p["kept"] for p in passes], width, label=name)
        ax[1].bar(x, [p["memory_increment"] for p in passes], width, label=name)
    ax[0].set(xlabel="update", ylabel="samples kept by screening", title="incremental data kept (eq. 13)")
    ax[1].set(xlabel="update", ylabel="memory size increment", title="episodic memory increment (eq. 20)")
    for a in ax:
        a.axhline(0, color="k", lw=0.6)
        a.grid(alpha=0.3, axis="y")
        a.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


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


def actor_critic_curves_figure(updates: list[dict], steps: dict[str, list[float]] | None = None):
    """Training curves of the actor-critic baseline: critic loss (eq. 21), actor loss (eq. 22, with its BC
    and PG parts) and the return of each driven section, per update; per-step losses underneath."""
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    k = [u["update"] for u in updates]
    ax[0].semilogy(k, [u["critic_loss"] for u in updates], "o-", label="critic (mean over update)")
    ax[1].plot(k, [u["actor_loss"] for u in updates], "o-", label="actor L_BC + lambda L_PG")
    ax[1].plot(k, [u["bc_loss"] for u in updates], "s--", label="L_BC")
    ax[2].plot(k, [u["section_return"] for u in updates], "o-", label="section return")
    if steps:
        n = len(steps.get("critic_loss", []))
        if n and updates:
            x = np.linspace(-0.5, len(updates) - 0.5, n)
            ax[0].semilogy(x, steps["critic_loss"], lw=0.5, alpha=0.5, color="grey", label="per step")
    ax[0].set(xlabel="update", ylabel="critic loss", title="critic, eq. (21)")
    ax[1].set(xlabel="update", ylabel="actor loss", title="actor, eq. (22)-(24)")
    ax[2].set(xlabel="update (after section)", ylabel="sum of r over the section", title="return")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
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
