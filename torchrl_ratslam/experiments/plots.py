"""Figures people would rather look at than read: learning curves, SR matrices, experience maps.

Every ``plot_*`` takes plain tensors or the objects that hold them and ``ax=None`` (a new figure when None),
and returns ``(fig, ax)`` (headless ``Agg`` backend is fine); see :mod:`torchrl_ratslam.plotting`.

Example:
    >>> import torch
    >>> from torchrl_ratslam.experiments.plots import plot_learning_curve
    >>> fig, ax = plot_learning_curve(torch.tensor([[50, 40], [30, 20], [10, 12]]))  # (trials, simulations)
    >>> ax.get_ylabel(), len(ax.lines[0].get_xdata())
    ('escape latency (steps)', 3)
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_ratslam.plotting import FigAx, draw_experience_map, figure_and_axes

__all__ = ["plot_learning_curve", "plot_sr_matrix", "plot_experience_map", "mean_sem"]


def mean_sem(values: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over simulations of ``values (trials, simulations)`` (ignoring -1 / NaN)."""
    v = values.double().reshape(values.shape[0], -1).clone()
    v[v < 0] = float("nan")
    v = v.numpy()
    n = np.sum(~np.isnan(v), axis=1)
    mean = np.nanmean(np.where(n[:, None] > 0, v, 0.0), axis=1)
    std = np.nanstd(np.where(n[:, None] > 0, v, 0.0), axis=1, ddof=0)
    sem = np.where(n > 1, std / np.sqrt(np.maximum(n - 1, 1)), 0.0)
    return mean, sem


def plot_learning_curve(
    escape_latency: torch.Tensor, label: str = "", ax=None, title: str | None = None
) -> FigAx:
    """Escape latency per trial, mean +- SEM over simulations (``(trials, simulations)``)."""
    fig, ax = figure_and_axes(ax, figsize=(6, 3.5))
    mean, sem = mean_sem(escape_latency)
    trials = np.arange(1, len(mean) + 1)
    ax.plot(trials, mean, label=label or None)
    ax.fill_between(trials, mean - sem, mean + sem, alpha=0.25)
    ax.set_xlabel("trial")
    ax.set_ylabel("escape latency (steps)")
    n = escape_latency.reshape(escape_latency.shape[0], -1).shape[1]
    ax.set_title(title or f"escape latency, mean +- SEM over {n} simulation{'s' if n > 1 else ''}")
    if label:
        ax.legend()
    fig.tight_layout()
    return FigAx(fig, ax)


def plot_sr_matrix(
    sr: torch.Tensor, n_nodes: int | None = None, title: str = "successor representation", ax=None
) -> FigAx:
    """The SR matrix ``(n, n)`` (rows: from state, columns: expected discounted future visits)."""
    fig, ax = figure_and_axes(ax, figsize=(5, 4.4))
    m = sr.detach().cpu().double()
    if n_nodes is not None:
        m = m[:n_nodes, :n_nodes]
    im = ax.imshow(m.numpy(), cmap="magma", interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046)
    ax.set_xlabel("successor state")
    ax.set_ylabel("state")
    ax.set_title(title)
    fig.tight_layout()
    return FigAx(fig, ax)


def plot_experience_map(
    transform, stream: int = 0, world=None, origin=(0.0, 0.0), ax=None, doors: bool = True, label: str = ""
) -> FigAx:
    """Experience-map nodes and links of a :class:`~torchrl_ratslam.transforms.RatSLAMTransform` stream,
    drawn over the top-down world when ``world`` is given (``origin``: world position of map (0, 0);
    ``doors=False``: the maze's one-way doors are off and not drawn). ``label`` names the stream in the
    title (e.g. ``"latent, simulation 0"``)."""
    em = transform.slam.experience_map
    poses = em.poses(stream).cpu().double().numpy()
    links = em.links(stream).cpu().numpy()
    xy = poses[:, :2] + np.asarray(origin, dtype=float)[None]
    if world is not None:
        from torchrl_ratslam.envs import plot_world

        fig, ax = plot_world(world, exp_nodes=xy, exp_edges=links, ax=ax, doors=doors)
    else:
        fig, ax = figure_and_axes(ax, figsize=(5, 5))
        draw_experience_map(
            ax,
            xy,
            links,
            node_kw={"s": 14, "c": np.arange(len(xy)), "cmap": "viridis", "zorder": 3, "label": None},
            link_kw={"colors": "0.5", "zorder": 2},
        )
        ax.set_aspect("equal")
    n_t = int(transform.slam.local_view.num_templates[stream])
    head = f"experience map ({label})" if label else "experience map"
    ax.set_title(f"{head}\n{len(xy)} experiences, {len(links)} links, {n_t} templates", fontsize=10)
    if not math.isfinite(float(np.sum(xy))):
        ax.text(0.5, 0.5, "no experiences", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    return FigAx(fig, ax)
