"""Shared matplotlib helpers: the one experience-map drawer and the ``(fig, ax)`` return convention.

Every public ``plot_*`` function or method of the package takes ``ax=None`` (a new figure is made when it
is None) and returns ``(fig, ax)`` as a :class:`FigAx` (a named tuple: unpack it, or use ``.fig`` and
``.ax``). :func:`draw_experience_map` draws experience-map nodes and links into an existing axes; the
experience-map, topology-graph and top-down world figures all draw their nodes with it.

Example:
    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> import matplotlib.pyplot as plt
    >>> import numpy as np
    >>> fig, ax = plt.subplots()
    >>> poses = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])  # (n, 3) x, y, th
    >>> art = draw_experience_map(ax, poses, links=[[0, 1], [1, 2]], current=2)
    >>> len(art.nodes.get_offsets()), len(art.links.get_segments()), art.current is not None
    (3, 2, True)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

__all__ = ["FigAx", "MapArtists", "draw_experience_map", "figure_and_axes"]


class FigAx(NamedTuple):
    """What every ``plot_*`` returns: the figure and the axes drawn into."""

    fig: Any
    ax: Any


class MapArtists(NamedTuple):
    """The artists :func:`draw_experience_map` added (``None`` where there was nothing to draw)."""

    nodes: Any  # PathCollection of the n nodes
    links: Any  # LineCollection with one segment per link
    current: Any  # PathCollection ringing the current node
    labels: list  # Text per node (``labels=True``)


def figure_and_axes(ax=None, figsize: tuple[float, float] = (5, 5)) -> FigAx:
    """``(ax.figure, ax)``, or a new ``figsize`` figure with one axes when ``ax`` is None."""
    if ax is None:
        import matplotlib.pyplot as plt

        return FigAx(*plt.subplots(figsize=figsize))
    return FigAx(ax.figure, ax)


#: default look (ExperienceMap.plot's); callers override single keys through ``*_kw``
NODE_STYLE = {"s": 10, "c": "tab:blue", "zorder": 2, "label": "experiences"}
LINK_STYLE = {"colors": "0.6", "linewidths": 0.8, "zorder": 1}
CURRENT_STYLE = {"s": 80, "facecolors": "none", "edgecolors": "tab:red", "zorder": 3, "label": "current"}


def draw_experience_map(
    ax,
    poses,
    links=None,
    current: int | None = None,
    *,
    labels: bool = False,
    node_kw: dict | None = None,
    link_kw: dict | None = None,
    current_kw: dict | None = None,
) -> MapArtists:
    """Draw experience-map nodes at ``poses[:, :2]`` and their links into ``ax``.

    Args:
        ax: a matplotlib axes (nothing else of it is changed: no limits, aspect, title or labels).
        poses: ``(n, 2)`` or ``(n, 3)`` (x, y[, th]) node positions (array or tensor).
        links: ``(m, 2)`` index pairs, drawn as one ``LineCollection`` (skipped when None or empty).
        current: index of a node to ring (skipped when None or outside ``[0, n)``).
        labels: write each node's index next to it.
        node_kw, link_kw, current_kw: override keys of :data:`NODE_STYLE` (``ax.scatter``),
            :data:`LINK_STYLE` (``LineCollection``) and :data:`CURRENT_STYLE` (``ax.scatter``); a key
            set to None is dropped (e.g. ``node_kw={"label": None}``).
    """
    from matplotlib.collections import LineCollection

    xy = np.asarray(_as_numpy(poses), dtype=np.float64)[:, :2]
    e = np.empty((0, 2), np.int64) if links is None else np.asarray(_as_numpy(links), np.int64).reshape(-1, 2)
    link_art = node_art = current_art = None
    if len(e):
        segments = np.stack([xy[e[:, 0]], xy[e[:, 1]]], axis=1)
        link_art = ax.add_collection(LineCollection(segments, **_style(LINK_STYLE, link_kw)))
    if len(xy):
        node_art = ax.scatter(xy[:, 0], xy[:, 1], **_style(NODE_STYLE, node_kw))
    texts = []
    if labels:
        texts = [ax.text(x, y, str(i), fontsize=7, ha="left", va="bottom") for i, (x, y) in enumerate(xy)]
    if current is not None and 0 <= current < len(xy):
        current_art = ax.scatter(xy[current, 0], xy[current, 1], **_style(CURRENT_STYLE, current_kw))
    return MapArtists(node_art, link_art, current_art, texts)


def _style(default: dict, override: dict | None) -> dict:
    return {k: v for k, v in {**default, **(override or {})}.items() if v is not None}


def _as_numpy(a) -> np.ndarray:
    return a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)
