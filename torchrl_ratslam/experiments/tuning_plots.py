"""Figures of a tuning sweep: the objective per trial (:func:`plot_history`) and the experience maps of the
default and the tuned parameters over the true paths (:func:`plot_maps`).

Example:
    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> fig, ax = plot_history([{"objective": 3.0, "failed": False}, {"objective": 1.0, "failed": False}])
    >>> ax.get_xlabel()
    'trial'
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_ratslam.plotting import FigAx, draw_experience_map

__all__ = ["plot_history", "plot_maps"]


def plot_history(trials: Sequence[dict[str, Any]], path: str | Path | None = None, ax=None) -> FigAx:
    """The objective of each trial (dots; failed trials as red crosses at their failure score) and the best
    so far (line), log scale; saved to ``path`` when given."""
    import matplotlib.pyplot as plt

    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(6.5, 4))
    y = np.array([float(t["objective"]) for t in trials])
    bad = np.array([bool(t.get("failed")) for t in trials])
    x = np.arange(len(y))
    ax.scatter(x[~bad], y[~bad], s=14, color="tab:blue", label="trial", zorder=2)
    if bad.any():
        ax.scatter(x[bad], y[bad], s=20, marker="x", color="tab:red", label="failed trial", zorder=2)
    ax.step(x, np.minimum.accumulate(y), where="post", color="k", lw=1.2, label="best so far", zorder=3)
    ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (Eq. 4.11, summed over tours)")
    ax.set_title(f"Tuning: {len(y)} trials, best {y.min():.4g}")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return FigAx(fig, ax)


def _aligned(nodes: np.ndarray, edges: np.ndarray, truth: np.ndarray, spacing: float) -> np.ndarray:
    from torchrl_ratslam.ratslam.icp import densify, icp

    return icp(densify(nodes, edges, spacing), truth[:, :2], rotations=8).apply(nodes[:, :2])


def plot_maps(results: Sequence[Any], tours: Sequence[str], settings: Any, path: str | Path | None = None):
    """One panel per tour: the true path (grey) and the experience maps of ``results[0]`` (default
    parameters) and ``results[1]`` (tuned), each ICP-aligned onto it, with their ICP errors."""
    import matplotlib.pyplot as plt

    n = len(tours)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), squeeze=False)
    styles = (("default", "tab:orange"), ("tuned", "tab:blue"))
    for ax, name in zip(axes[0], tours):
        truth = settings.data(name)["truth"]
        ax.plot(truth[:, 0], truth[:, 1], color="0.75", lw=3, label="true path", zorder=0)
        for res, (label, colour) in zip(results, styles):
            m, s = res.maps[name], res.tours[name]
            if s.failed is not None or len(m.nodes) < 3:
                ax.plot([], [], color=colour, label=f"{label}: failed")
                continue
            xy = _aligned(m.nodes, m.edges, truth, settings.spacing)
            draw_experience_map(
                ax,
                xy,
                m.edges,
                node_kw={"c": colour, "s": 6, "label": f"{label}: {s.icp_error:.3f} m, {s.experiences} exps"},
                link_kw={"colors": colour, "linewidths": 0.7},
            )
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        split = "train" if name in settings.tours else "held out"
        ax.set_title(f"{name} ({split})", fontsize=10)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("Experience maps (ICP-aligned) over the true path: default vs tuned", fontsize=11)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig, axes
