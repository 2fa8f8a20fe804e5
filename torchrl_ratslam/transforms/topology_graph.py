"""TopologyGraph: experience-map nodes with action-labelled edges learned from observed transitions.

Thesis section 5.1 ("RatSLAM-Topology Graph interface", Fig. 28): each experience is a node; taking
action ``a`` at node ``s`` and arriving at ``s'`` records the edge ``(s, a) -> s'``; a move that did not
move the robot is remembered as blocked. Per stream (batched, ``B`` streams) the graph holds

* ``neighbours (B, N, A)`` int64: the node reached by each action, -1 where unknown,
* ``blocked (B, N, A)`` bool: actions tried at the node that did not move the robot,
* ``num_nodes (B,)``.

``known`` actions of a node are those with a neighbour; ``taken`` ones are known or blocked.

Example:
    >>> import torch
    >>> g = TopologyGraph(batch_size=1, capacity=8)
    >>> g.ensure_nodes(torch.tensor([3]))
    >>> g.record(torch.tensor([0]), torch.tensor([1]), torch.tensor([2]), moved=torch.tensor([True]))
    >>> g.neighbour_table(0)[0].tolist()
    [-1, 2, -1, -1]
    >>> g.known_mask(torch.tensor([0]))[0].tolist()
    [False, True, False, False]
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torchrl_ratslam.state import Field, StateSpec, state_fields

__all__ = ["TopologyGraph", "MaxNodesExceeded", "STATE_SPEC"]

#: The graph's state: nodes fill the slots ``N`` (count ``num_nodes``), ``A`` actions per node.
STATE_SPEC = StateSpec(
    "TopologyGraph",
    {
        "neighbours": Field(
            ("B", "N", "A"),
            "int64",
            fill=-1,
            minimum=-1,
            index_of="num_nodes",
            doc="the node each action leads to (-1: unknown)",
        ),  # fmt: skip
        "blocked": Field(
            ("B", "N", "A"), "bool", doc="actions tried at the node that did not move the robot"
        ),
        "num_nodes": Field(("B",), "int64", count_of="N", doc="nodes per stream"),
    },
    slots={"N": "num_nodes"},
)


class MaxNodesExceeded(RuntimeError):
    """The map has more nodes than ``max_nodes`` and the graph was not allowed to grow."""


@state_fields(STATE_SPEC)
class TopologyGraph:
    """Batched action-labelled topology graph (see the module docstring).

    Args:
        batch_size: number of streams B.
        capacity: node capacity per stream (``max_nodes``).
        num_actions: actions per node (4: right, up, left, down).
        grow: double the capacity when a stream needs more nodes instead of raising
            :class:`MaxNodesExceeded`.
        device: tensor device.

    Example:
        >>> import torch
        >>> g = TopologyGraph(batch_size=2, capacity=4)
        >>> g.ensure_nodes(torch.tensor([2, 1]))
        >>> g.num_nodes.tolist()
        [2, 1]
    """

    def __init__(
        self,
        batch_size: int = 1,
        capacity: int = 1024,
        num_actions: int = 4,
        grow: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        if int(capacity) < 1:
            raise ValueError(f"TopologyGraph: capacity={capacity}, expected >= 1")
        self.num_streams = int(batch_size)
        self.A = int(num_actions)
        self.grow = bool(grow)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.state = STATE_SPEC.allocate(
            self.num_streams, {"N": int(capacity), "A": self.A}, device=self.device
        )

    @property
    def capacity(self) -> int:
        return self.state.size("N")

    def ensure_nodes(self, count: torch.Tensor) -> None:
        """Make sure each stream has at least ``count (B,)`` nodes (new nodes have no edges)."""
        count = count.to(self.device).long()
        need = int(count.max()) if count.numel() else 0
        if need > self.capacity:
            if not self.grow:
                raise MaxNodesExceeded(
                    f"the map has {need} nodes but max_nodes={self.capacity}; "
                    "raise max_nodes or pass grow=True"
                )
            self.state.grow("N", need)
        self.num_nodes = torch.maximum(self.num_nodes, count)

    def check_capacity(self, count: torch.Tensor) -> None:
        """Raise :class:`MaxNodesExceeded` (without changing anything) if ``count`` cannot fit."""
        if not self.grow and int(count.max()) > self.capacity:
            raise MaxNodesExceeded(
                f"the map has {int(count.max())} nodes but max_nodes={self.capacity}; "
                "raise max_nodes or pass grow=True"
            )

    def record(
        self,
        src: torch.Tensor,
        action: torch.Tensor,
        dst: torch.Tensor,
        moved: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Record one transition per stream: ``(src, action) -> dst`` if ``moved``, else a blocked action.

        All (B,) tensors; streams with ``mask`` False or ``src < 0`` are skipped."""
        ok = src >= 0
        if mask is not None:
            ok = ok & mask.to(self.device)
        b = ok.nonzero(as_tuple=True)[0]
        if b.numel() == 0:
            return
        s, a, d, m = src[b].long(), action[b].long(), dst[b].long(), moved[b].bool()
        old = self.neighbours[b, s, a]
        self.neighbours[b, s, a] = torch.where(m, d, old)
        self.blocked[b, s, a] = ~m & (old < 0)

    def known_mask(self, node: torch.Tensor) -> torch.Tensor:
        """``(B, A)`` bool: actions with a known neighbour from ``node (B,)``."""
        ar = torch.arange(self.num_streams, device=self.device)
        return self.neighbours[ar, node.clamp(min=0)] >= 0

    def taken_mask(self, node: torch.Tensor) -> torch.Tensor:
        """``(B, A)`` bool: actions already tried from ``node (B,)`` (known or blocked)."""
        ar = torch.arange(self.num_streams, device=self.device)
        n = node.clamp(min=0)
        return (self.neighbours[ar, n] >= 0) | self.blocked[ar, n]

    def neighbour_table(self, stream: int = 0) -> torch.Tensor:
        """``(n, A)`` int64 neighbour table of one stream (-1: unknown)."""
        return self.neighbours[stream, : int(self.num_nodes[stream])].clone()

    def clear(self, mask: torch.Tensor) -> None:
        """Forget the graphs of the masked streams."""
        self.state.reset_streams(mask.to(self.device))

    # --------------------------------------------------------------------------------- export
    def to_networkx(self, stream: int = 0, poses: torch.Tensor | None = None):
        """A ``networkx.MultiDiGraph`` of one stream: edges carry ``action``; nodes carry ``blocked``
        (list of blocked actions) and, with ``poses (n, 3)``, ``pos`` (x, y) and ``th``."""
        import networkx as nx

        g = nx.MultiDiGraph()
        n = int(self.num_nodes[stream])
        nb = self.neighbours[stream, :n].cpu().numpy()
        bl = self.blocked[stream, :n].cpu().numpy()
        for i in range(n):
            attrs: dict[str, Any] = {"blocked": [int(a) for a in np.flatnonzero(bl[i])]}
            if poses is not None and i < len(poses):
                attrs["pos"] = (float(poses[i, 0]), float(poses[i, 1]))
                attrs["th"] = float(poses[i, 2])
            g.add_node(i, **attrs)
        for i, a in zip(*np.nonzero(nb >= 0), strict=True):
            g.add_edge(int(i), int(nb[i, a]), action=int(a))
        return g

    def coarsened(
        self, poses: torch.Tensor, radius: float, stream: int = 0
    ) -> tuple[torch.Tensor, TopologyGraph]:
        """Merge nodes closer than ``radius`` (map metres) into one (greedy, in node order): returns
        ``(node_to_coarse (n,), coarse_graph)``; the coarse graph keeps every edge between different
        coarse nodes and drops the ones that became self-loops. The thesis mentions filtering experiences
        to build a simpler map; this is that filter."""
        if not radius > 0:
            raise ValueError(f"TopologyGraph.coarsened: radius={radius}, expected > 0")
        n = int(self.num_nodes[stream])
        xy = poses[:n, :2].detach().cpu().double()
        assign = torch.full((n,), -1, dtype=torch.long)
        centres: list[int] = []
        for i in range(n):  # offline analysis helper: O(n * clusters), not on the per-frame path
            if centres:
                d = torch.linalg.norm(xy[centres] - xy[i], dim=1)
                j = int(torch.argmin(d))
                if float(d[j]) < radius:
                    assign[i] = j
                    continue
            assign[i] = len(centres)
            centres.append(i)
        coarse = TopologyGraph(1, max(1, len(centres)), self.A, device="cpu")
        coarse.ensure_nodes(torch.tensor([len(centres)]))
        nb = self.neighbours[stream, :n].cpu()
        src, act = torch.nonzero(nb >= 0, as_tuple=True)
        cs, cd = assign[src], assign[nb[src, act]]
        keep = cs != cd
        coarse.neighbours[0, cs[keep], act[keep]] = cd[keep]
        return assign, coarse

    def plot(
        self,
        stream: int = 0,
        poses: torch.Tensor | None = None,
        masks: dict[str, torch.Tensor] | None = None,
        ax=None,
        current: int | None = None,
    ):
        """Nodes at their map poses (or on a circle) drawn by
        :func:`~torchrl_ratslam.plotting.draw_experience_map`, action edges as arrows, blocked actions as
        red ticks; optional ``masks`` {name: (n, A) bool} are listed next to the current node. Returns
        ``(fig, ax)``."""
        from torchrl_ratslam.plotting import FigAx, draw_experience_map, figure_and_axes

        fig, ax = figure_and_axes(ax, figsize=(6, 6))
        n = int(self.num_nodes[stream])
        if poses is None:
            ang = np.linspace(0, 2 * np.pi, max(n, 1), endpoint=False)
            xy = np.stack([np.cos(ang), np.sin(ang)], 1)
        else:
            xy = poses[:n, :2].detach().cpu().numpy()
        nb = self.neighbours[stream, :n].cpu().numpy()
        bl = self.blocked[stream, :n].cpu().numpy()
        for i, a in zip(*np.nonzero(nb >= 0), strict=True):  # action arrows
            j = nb[i, a]
            ax.annotate("", xy=xy[j], xytext=xy[i], arrowprops=dict(arrowstyle="->", color="0.4", lw=0.8))
        dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)[: self.A]
        scale = 0.15 * (np.ptp(xy, axis=0).max() if n > 1 else 1.0)
        for i, a in zip(*np.nonzero(bl), strict=True):  # blocked ticks
            p = xy[i] + dirs[a % len(dirs)] * scale
            ax.plot([xy[i, 0], p[0]], [xy[i, 1], p[1]], color="tab:red", lw=1.2)
        draw_experience_map(
            ax,
            xy[:n],
            current=current,
            labels=True,
            node_kw={"s": 30, "zorder": 3, "label": None},
            current_kw={"s": 120, "edgecolors": "tab:orange", "lw": 2, "zorder": None, "label": None},
        )
        if current is not None and 0 <= current < n and masks:
            txt = "\n".join(f"{k}: {v[current].int().tolist()}" for k, v in masks.items())
            ax.text(0.02, 0.98, f"node {current}\n{txt}", transform=ax.transAxes, va="top", fontsize=8)
        ax.set_aspect("equal")
        ax.set_title("topology graph (arrows: known actions, red: blocked)")
        return FigAx(fig, ax)

    # ---------------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copies of the tables, trimmed to the largest node count."""
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict`, checked against :data:`STATE_SPEC` first (errors name the key;
        nothing changes on an error). A graph larger than ``capacity`` raises :class:`MaxNodesExceeded`
        unless the graph may grow."""
        where = "TopologyGraph.load_state_dict"
        found = STATE_SPEC.validate(state, self.num_streams, {"A": self.A}, torch.float32, where)
        if found.get("N", 0) > self.capacity and not self.grow:
            raise MaxNodesExceeded(f"saved graph has {found['N']} nodes, more than max_nodes={self.capacity}")
        self.state.load_state_dict(state, where)
