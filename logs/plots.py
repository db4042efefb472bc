"""Figures 1-4 of the seed paper, drawn from simulations or from recordings.

1. x over time, 2. y over time, 3. the path in the plane with the heading, 4. the trigger
instants (1 = the OCP was solved at that sample). As in the paper, the self-triggered run is
green and the time-triggered (periodic) one red.

A :class:`Series` is either a full trajectory (``states`` at every sample, drawn as a line) or
sparse points (a recording holds the state only at triggers), optionally with the plan the
vehicle received between them, rolled out open loop, drawn dashed.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

__all__ = ["FIGURE_NAMES", "SELF_COLOR", "TIME_COLOR", "Series", "draw_figures"]

FIGURE_NAMES = ("fig1_x.png", "fig2_y.png", "fig3_path.png", "fig4_triggers.png")
SELF_COLOR = "tab:green"
TIME_COLOR = "tab:red"
_DPI = 150


@dataclass
class Series:
    """One run to draw.

    t_s : ndarray, shape (n,), times of ``states``, s.
    states : ndarray, shape (n, 3), [x_m, y_m, heading_rad], world frame.
    trigger_times_s : instants at which the OCP was solved, s.
    sparse : True if ``states`` are only the trigger states (drawn as points).
    plans : list of (t_s (m,), states (m, 3)): open-loop predictions between triggers.
    """

    label: str
    color: str
    t_s: np.ndarray
    states: np.ndarray
    trigger_times_s: list[float]
    sparse: bool = False
    plans: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    local_from_s: float | None = None  # the vehicle entered the terminal set (local law)


def _style(ax: Axes) -> None:
    ax.grid(True, alpha=0.3)
    ax.spines[["top", "right"]].set_visible(False)


def _note(fig: Figure, note: str | None) -> None:
    if note:  # supxlabel takes part in the constrained layout, so it never overlaps
        fig.supxlabel(textwrap.fill(note, 120), x=0.01, ha="left", fontsize=7, color="0.35")


def _local(ax: Axes, series: list[Series], end_s: float) -> None:
    """Shade where the first series' vehicle runs its local law: no messages there."""
    s = series[0]
    if s.local_from_s is not None and s.local_from_s < end_s:
        ax.axvspan(s.local_from_s, end_s, color=s.color, alpha=0.06, lw=0,
                   label=f"{s.label.split(' (')[0]}: in terminal set, local law (link quiet)")


def _time_figure(series: list[Series], axis: int, ylabel: str, title: str, note: str | None,
                 end_s: float) -> Figure:
    fig, ax = plt.subplots(figsize=(7.0, 3.6), layout="constrained")
    _local(ax, series, end_s)
    ax.set_xlim(0, end_s)
    for rank, s in enumerate(series):
        z = 3 + len(series) - rank  # the first series (self-triggered) on top
        if s.sparse:
            for i, (t, x) in enumerate(s.plans):
                ax.plot(t, x[:, axis], color=s.color, lw=1.2, ls="--", alpha=0.7, zorder=z,
                        label=f"{s.label}: received plan (open loop)" if i == 0 else None)
            ax.plot(s.t_s, s.states[:, axis], "o", color=s.color, ms=5, zorder=z,
                    label=f"{s.label}: recorded trigger states")
        else:
            ax.plot(s.t_s, s.states[:, axis], color=s.color, lw=1.8, label=s.label, zorder=z)
            on = np.isin(np.round(s.t_s, 6), np.round(s.trigger_times_s, 6))
            if 0 < on.sum() < len(on) - 1:  # mark triggers unless every sample is one
                ax.plot(s.t_s[on], s.states[on, axis], "o", color=s.color, ms=5, mfc="white",
                        zorder=z, label=f"{s.label}: triggers")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    _style(ax)
    ax.legend(frameon=False, fontsize=8)
    _note(fig, note)
    return fig


def _path_figure(series: list[Series], target: tuple[float, float], note: str | None
                 ) -> Figure:
    fig, ax = plt.subplots(figsize=(7.0, 4.2), layout="constrained")
    for rank, s in enumerate(series):
        z = 3 + len(series) - rank
        xy = s.states
        if s.sparse:
            for i, (_, x) in enumerate(s.plans):
                ax.plot(x[:, 0], x[:, 1], color=s.color, lw=1.2, ls="--", alpha=0.7,
                        label=f"{s.label}: received plan (open loop)" if i == 0 else None)
            ax.plot(xy[:, 0], xy[:, 1], "o", color=s.color, ms=4,
                    label=f"{s.label}: recorded trigger states")
            every = 1
        else:
            ax.plot(xy[:, 0], xy[:, 1], color=s.color, lw=1.8, label=s.label, zorder=z)
            every = max(1, len(xy) // 15)
        pts = xy[::every]
        ax.quiver(pts[:, 0], pts[:, 1], np.cos(pts[:, 2]), np.sin(pts[:, 2]), color=s.color,
                  angles="xy", scale_units="inches", scale=4.0, width=0.004, alpha=0.8,
                  zorder=z)
    first = series[0].states[0]
    ax.plot(first[0], first[1], "ks", ms=6, label="start")
    ax.plot(target[0], target[1], "k*", ms=11, label="target")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Path in the plane (arrows: heading)")
    _style(ax)
    ax.legend(frameon=False, fontsize=8, loc="best")
    _note(fig, note)
    return fig


def _trigger_figure(s: Series, samples: int, dt_s: float, note: str | None) -> Figure:
    fig, ax = plt.subplots(figsize=(7.0, 2.8), layout="constrained")
    _local(ax, [s], samples * dt_s)
    t = np.arange(samples) * dt_s
    hit = np.isin(np.round(t, 6), np.round(s.trigger_times_s, 6)).astype(float)
    on = hit > 0
    ax.vlines(t[on], 0, 1, color=s.color, lw=1.5)
    ax.plot(t[on], hit[on], "o", color=s.color, ms=5)
    ax.plot(t[~on], hit[~on], "o", color="0.6", ms=2.5)
    ax.axhline(0, color="0.6", lw=0.8)
    n = int(on.sum())
    ax.set_ylim(-0.1, 1.25)
    ax.set_yticks([0, 1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("triggered")
    ax.set_title(f"Trigger instants: {s.label}\n{n} of {samples} samples "
                 f"(time-triggered: all {samples})", fontsize=10)
    if s.local_from_s is not None:
        ax.legend(frameon=False, fontsize=8, loc="upper right")
    _style(ax)
    _note(fig, note)
    return fig


def draw_figures(series: list[Series], out_dir: str | Path, *, samples: int, dt_s: float,
                 target: tuple[float, float] = (0.0, 0.0), subtitle: str = "",
                 note: str | None = None) -> list[str]:
    """Write the four PNGs to ``out_dir``; returns their paths.

    ``series[0]`` is the one whose triggers Figure 4 shows (the self-triggered run).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    suffix = f" — {subtitle}" if subtitle else ""
    figs = [
        _time_figure(series, 0, "x (m)", "x over time" + suffix, note, samples * dt_s),
        _time_figure(series, 1, "y (m)", "y over time" + suffix, note, samples * dt_s),
        _path_figure(series, target, note),
        _trigger_figure(series[0], samples, dt_s, note),
    ]
    paths = []
    for fig, name in zip(figs, FIGURE_NAMES, strict=True):
        path = out / name
        fig.savefig(path, dpi=_DPI)
        plt.close(fig)
        paths.append(str(path))
    return paths
