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
