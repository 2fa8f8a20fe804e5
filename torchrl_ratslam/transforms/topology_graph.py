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

__all__ = ["TopologyGraph", "MaxNodesExceeded"]


class MaxNodesExceeded(RuntimeError):
    """The map has more nodes than ``max_nodes`` and the graph was not allowed to grow."""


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
        self.B = int(batch_size)
        self.A = int(num_actions)
        self.grow = bool(grow)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        cap = int(capacity)
        self.neighbours = torch.full((self.B, cap, self.A), -1, dtype=torch.long, device=self.device)
        self.blocked = torch.zeros((self.B, cap, self.A), dtype=torch.bool, device=self.device)
        self.num_nodes = torch.zeros(self.B, dtype=torch.long, device=self.device)

    @property
    def capacity(self) -> int:
        return self.neighbours.shape[1]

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
            new_cap = max(need, 2 * self.capacity)
            nb = torch.full((self.B, new_cap, self.A), -1, dtype=torch.long, device=self.device)
            bl = torch.zeros((self.B, new_cap, self.A), dtype=torch.bool, device=self.device)
            nb[:, : self.capacity] = self.neighbours
            bl[:, : self.capacity] = self.blocked
            self.neighbours, self.blocked = nb, bl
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
        ar = torch.arange(self.B, device=self.device)
        return self.neighbours[ar, node.clamp(min=0)] >= 0

    def taken_mask(self, node: torch.Tensor) -> torch.Tensor:
        """``(B, A)`` bool: actions already tried from ``node (B,)`` (known or blocked)."""
        ar = torch.arange(self.B, device=self.device)
        n = node.clamp(min=0)
        return (self.neighbours[ar, n] >= 0) | self.blocked[ar, n]

    def neighbour_table(self, stream: int = 0) -> torch.Tensor:
        """``(n, A)`` int64 neighbour table of one stream (-1: unknown)."""
        return self.neighbours[stream, : int(self.num_nodes[stream])].clone()

    def clear(self, mask: torch.Tensor) -> None:
        """Forget the graphs of the masked streams."""
        m = mask.to(self.device)
        self.neighbours = torch.where(m[:, None, None], torch.full_like(self.neighbours, -1), self.neighbours)
        self.blocked = torch.where(m[:, None, None], torch.zeros_like(self.blocked), self.blocked)
        self.num_nodes = torch.where(m, torch.zeros_like(self.num_nodes), self.num_nodes)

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
        """Nodes at their map poses (or on a circle), action edges as arrows, blocked actions as red
        ticks; optional ``masks`` {name: (n, A) bool} are listed next to the current node."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 6))
        n = int(self.num_nodes[stream])
        if poses is None:
            ang = np.linspace(0, 2 * np.pi, max(n, 1), endpoint=False)
            xy = np.stack([np.cos(ang), np.sin(ang)], 1)
        else:
            xy = poses[:n, :2].detach().cpu().numpy()
        nb = self.neighbours[stream, :n].cpu().numpy()
        bl = self.blocked[stream, :n].cpu().numpy()
        dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)[: self.A]
        for i, a in zip(*np.nonzero(nb >= 0), strict=True):
            j = nb[i, a]
            ax.annotate("", xy=xy[j], xytext=xy[i], arrowprops=dict(arrowstyle="->", color="0.4", lw=0.8))
        scale = 0.15 * (np.ptp(xy, axis=0).max() if n > 1 else 1.0)
        for i, a in zip(*np.nonzero(bl), strict=True):
            p = xy[i] + dirs[a % len(dirs)] * scale
            ax.plot([xy[i, 0], p[0]], [xy[i, 1], p[1]], color="tab:red", lw=1.2)
        ax.scatter(xy[:, 0], xy[:, 1], s=30, c="tab:blue", zorder=3)
        for i in range(n):
            ax.text(xy[i, 0], xy[i, 1], str(i), fontsize=7, ha="left", va="bottom")
        if current is not None and 0 <= current < n:
            ax.scatter(
                xy[current, 0], xy[current, 1], s=120, facecolors="none", edgecolors="tab:orange", lw=2
            )
            if masks:
                txt = "\n".join(f"{k}: {v[current].int().tolist()}" for k, v in masks.items())
                ax.text(0.02, 0.98, f"node {current}\n{txt}", transform=ax.transAxes, va="top", fontsize=8)
        ax.set_aspect("equal")
        ax.set_title("topology graph (arrows: known actions, red: blocked)")
        return ax

    # ---------------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, torch.Tensor]:
        n = max(int(self.num_nodes.max()), 1)
        return {
            "neighbours": self.neighbours[:, :n].clone(),
            "blocked": self.blocked[:, :n].clone(),
            "num_nodes": self.num_nodes.clone(),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for key in ("neighbours", "blocked", "num_nodes"):
            if key not in state:
                raise ValueError(f"TopologyGraph: state is missing {key!r}")
        nb, bl, nn_ = state["neighbours"], state["blocked"], state["num_nodes"]
        if nb.dim() != 3 or nb.shape[0] != self.B or nb.shape[2] != self.A or nb.dtype != torch.long:
            raise ValueError(f"TopologyGraph: state['neighbours'] must be int64 ({self.B}, n, {self.A})")
        if tuple(bl.shape) != tuple(nb.shape) or bl.dtype != torch.bool:
            raise ValueError("TopologyGraph: state['blocked'] must be bool with the shape of 'neighbours'")
        if tuple(nn_.shape) != (self.B,) or int(nn_.max()) > nb.shape[1]:
            raise ValueError("TopologyGraph: state['num_nodes'] does not fit the tables")
        if nb.shape[1] > self.capacity and not self.grow:
            raise MaxNodesExceeded(
                f"saved graph has {nb.shape[1]} nodes, more than max_nodes={self.capacity}"
            )
        cap = max(self.capacity, nb.shape[1])
        self.neighbours = torch.full((self.B, cap, self.A), -1, dtype=torch.long, device=self.device)
        self.blocked = torch.zeros((self.B, cap, self.A), dtype=torch.bool, device=self.device)
        self.neighbours[:, : nb.shape[1]] = nb.to(self.device)
        self.blocked[:, : nb.shape[1]] = bl.to(self.device)
        self.num_nodes = nn_.to(self.device).long().clone()
