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
