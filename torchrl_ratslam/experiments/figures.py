"""The figures of an experiment run, in the thesis's layout (Figs. 30-41), written by the runner.

* ``escape_latency.png``: mean +- SEM per trial and arm, pre-exposure trials negative, the reward onset
  marked, N in the legend (Figs. 30-32, 36, 40, 41);
* ``success_rate.png``: the fraction of simulations that entered the goal per trial;
* ``sr_matrices.png``: the SR along the greedy action, mean over each arm's simulations, at the snapshot
  trials, states in the thesis's numbering (Fig. 33);
* ``sr_rows.png``: SR rows of the chosen states drawn on the maze, optimal path dashed (Fig. 34);
* ``q_values.png``: Q-values normalised to [0, 1] and the greedy action of every state on the maze
  (Fig. 35), at the reward onset and after the last trial;
* ``goal_runs.png``: for the pre-exposed arms, the Q-values the SR gives for the true reward at the reward
  onset (mean over simulations), greedy arrows and the goal run: the longest greedy stretch of the optimal
  path into the goal (Figs. 38-39);
* ``greedy_runs.png`` / ``cosine_similarity.png``: goal-run lengths per simulation and SR cosine
  similarities to the target per arm (Figs. 37, 39), when the experiment computes them;
* ``experience_map.png``: the final experience map of the first arm's simulation 0 over the true maze.

Agents without an SR (Dyna-Q, DQN) get no SR figures; the runner logs that instead of skipping silently.

Example:
    >>> import numpy as np
    >>> grid = cells_on_grid(np.array([1.0, 2.0]), np.array([[0, 0], [0, 1]]), (2, 2))
    >>> bool(np.isnan(grid[1]).all()), grid[0].tolist()
    (True, [1.0, 2.0])
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from torchrl_ratslam.envs.exploration import goal_distances
from torchrl_ratslam.experiments.analysis import goal_run_path, node_cells, optimal_path
from torchrl_ratslam.experiments.protocol import ExperimentSpec

__all__ = ["experiment_figures", "cells_on_grid"]

log = logging.getLogger(__name__)

_ARROW = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # right, up, left, down (x, y)


def cells_on_grid(values: np.ndarray, free_cells: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``values (n,)`` of the free cells ``(n, 2)`` (row, col) on the ``shape`` grid, NaN elsewhere."""
    grid = np.full(shape, np.nan)
    grid[free_cells[:, 0], free_cells[:, 1]] = values
    return grid


class _Maze:
    """What the drawings need of the maze: grid, cells, thesis state order, shortest paths."""

    def __init__(self, base, doors: bool) -> None:
        core = base.core
        self.free = core.free_cells
        self.shape = core.layout.shape
        self.world = core.world
        self.order = np.asarray(base.exploration_order())  # state k -> cell
        self.state_of_cell = np.full(len(self.free), -1)
        self.state_of_cell[self.order] = np.arange(len(self.order))
        self.next_cell = core.next_cell
        self.goals = [int(g) for g in base.goal_cells]
        self.start = int(base.start_cells[0])
        self.dist = goal_distances(self.next_cell, self.goals)
        self.doors = doors
        cs = self.world.cell_size
        r, c = self.shape
        self.extent = (0, c * cs, 0, r * cs)
        self.centres = self.world.cell_center(self.free[:, 0], self.free[:, 1])

    def optimal_path(self) -> list[int]:
        return optimal_path(self.next_cell, self.dist, self.start)

    def draw(self, ax, values: np.ndarray, cmap: str = "viridis", vmin=None, vmax=None):
        """Cell ``values (n,)`` as an image over the maze; returns the image (for a colour bar)."""
        ax.imshow(
            np.isnan(cells_on_grid(np.zeros(len(self.free)), self.free, self.shape)),
            cmap="Greys",
            extent=self.extent,
            origin="upper",
            vmin=0,
            vmax=1.6,
        )
        im = ax.imshow(
            cells_on_grid(values, self.free, self.shape),
            cmap=cmap,
            extent=self.extent,
            origin="upper",
            vmin=vmin,
            vmax=vmax,
        )
        path = self.centres[self.optimal_path()]
        ax.plot(path[:, 0], path[:, 1], "--", color="w", lw=1.0, alpha=0.8)
        s, g = self.centres[self.start], self.centres[self.goals[0]]
        ax.text(s[0], s[1], "S", color="w", ha="center", va="center", fontsize=8, weight="bold")
        ax.text(g[0], g[1], "G", color="w", ha="center", va="center", fontsize=8, weight="bold")
        ax.set_xticks([])
        ax.set_yticks([])
        return im

    def draw_q(self, ax, q: np.ndarray):
        """Q-values ``(states, A)`` (thesis state order; NaN rows: no node) normalised to [0, 1]: the max
        per cell as an image, the greedy action as an arrow; returns ``(image, normalised q)``."""
        lo, hi = np.nanmin(q), np.nanmax(q)
        qn = (q - lo) / (hi - lo) if hi > lo else np.zeros_like(q)
        im = self.draw(ax, np.nanmax(qn, axis=1)[self.state_of_cell], cmap="viridis", vmin=0, vmax=1)
        ok = np.isfinite(qn).all(1)
        best = np.nan_to_num(qn, nan=-1).argmax(1)
        ctr = self.centres[self.order[ok]]
        vec = _ARROW[best[ok]] * 0.35 * self.world.cell_size
        ax.quiver(ctr[:, 0], ctr[:, 1], vec[:, 0], vec[:, 1], color="w", angles="xy", scale_units="xy",
                  scale=1, width=0.008)  # fmt: skip
        return im, qn


def _per_state(tables_value: torch.Tensor, cells: torch.Tensor, maze: _Maze, matrix: bool) -> np.ndarray:
    """One stream's per-node read-out ``(nodes, ...)`` in the thesis's state order: ``(states, ...)``
    (an SR also gets its successor columns reordered); NaN for states without a node."""
    n_states = len(maze.order)
    v = tables_value.double().numpy()
    out = np.full((n_states, *v.shape[1:]), np.nan)
    for node in range(min(len(cells), v.shape[0]) - 1, -1, -1):  # lowest node index wins
        c = int(cells[node])
        if c >= 0:
            out[maze.state_of_cell[c]] = v[node]
    if matrix:
        cols = np.full((n_states, n_states), np.nan)
        for node in range(min(len(cells), out.shape[1]) - 1, -1, -1):
            c = int(cells[node])
            if c >= 0:
                cols[:, maze.state_of_cell[c]] = out[:, node]
        out = cols
    return out


def _arm_mean(key: str, k: int, spec: ExperimentSpec, arm: str, tables, cells, maze, matrix: bool):
    sl = spec.streams_of(arm)
    per = [_per_state(tables[key][k, b], cells[b], maze, matrix) for b in range(sl.start, sl.stop)]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(np.stack(per), axis=0)


def _snap_title(arm, t: int, spec) -> str:
    """A snapshot's panel title: ``trial t``, ``end`` (after the last trial), or for an arm that starts
    after trial ``t`` (direct agents at a pre-exposure trial) ``initial`` (its untrained networks)."""
    if t >= spec.trials:
        return "end"
    if t < -arm.pre_trials:
        return "initial"
    return f"trial {t}"


def experiment_figures(out: Path, spec: ExperimentSpec, tables: dict, summary: dict, env, agent) -> list[str]:
    """Write the run's figures into ``out`` (module docstring); returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    base = env.base_env
    maze = _Maze(base, bool(summary.get("doors", False)))
    cells = node_cells(tables["visits"])
    S = spec.simulations
    written: list[str] = []
    where = f"{summary['maze']}, {summary['agent']}, {summary['policy']}"
    stat = f"mean ± SEM over {S} simulations per arm"

    def save(fig, name):
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(name)

    # ---- escape latency and success rate
    lat = tables["lat"].double().numpy()
    succ = tables["success"].double().numpy()
    for name, values, ylabel in (
        ("escape_latency.png", lat, "escape latency (steps)"),
        ("success_rate.png", succ, "success rate (fraction of simulations)"),
    ):
        fig, ax = plt.subplots(figsize=(7, 3.8))
        for arm in spec.arms:
            sl = spec.streams_of(arm.name)
            rows = np.arange(spec.max_pre - arm.pre_trials, spec.rows)
            v = values[rows, sl]  # (rows, S)
            mean = v.mean(1)
            sem = v.std(1, ddof=1) / np.sqrt(S) if S > 1 else np.zeros_like(mean)
            x = rows - spec.max_pre
            (line,) = ax.plot(x, mean, label=f"{arm.name} (N = {S})", lw=1.4)
            if name == "escape_latency.png":
                ax.fill_between(x, mean - sem, mean + sem, color=line.get_color(), alpha=0.25)
        if spec.max_pre:
            ax.axvline(-0.5, color="k", ls=":", lw=1)
            ax.text(-0.3, ax.get_ylim()[1], " reward onset", va="top", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("trial (0 = first rewarded trial)")
        ax.set_ylabel(ylabel)
        title = stat if name == "escape_latency.png" else f"mean over {S} simulations per arm"
        ax.set_title(f"{summary['experiment']} ({where})\n{title}", fontsize=10)
        ax.legend(fontsize=8)
        fig.tight_layout()
        save(fig, name)

    snaps = list(spec.snapshot_trials)
    if "sr" not in tables:
        log.warning("agent %s has no successor representation: no SR figures", summary["agent"])
    elif snaps:
        # ---- SR matrices (Fig. 33)
        fig, axes = plt.subplots(
            len(spec.arms),
            len(snaps),
            figsize=(2.6 * len(snaps) + 0.6, 2.6 * len(spec.arms) + 0.5),
            squeeze=False,
        )
        for i, arm in enumerate(spec.arms):
            for j, t in enumerate(snaps):
                m = _arm_mean("sr", j, spec, arm.name, tables, cells, maze, matrix=True)
                im = axes[i, j].imshow(m, cmap="magma", interpolation="nearest")
                axes[i, j].set_title(f"{arm.name}, {_snap_title(arm, t, spec)}", fontsize=9)
                axes[i, j].set_xlabel("successor state", fontsize=8)
                axes[i, j].set_ylabel("state", fontsize=8)
                cb = fig.colorbar(im, ax=axes[i, j], fraction=0.046)
                cb.ax.tick_params(labelsize=7)
                cb.set_label("expected discounted visits", fontsize=7)
        fig.suptitle(f"SR along the greedy action, mean over {S} simulations ({where})", fontsize=10)
        fig.tight_layout()
        save(fig, "sr_matrices.png")
        # ---- SR rows on the maze (Fig. 34): first, onset, last snapshots
        picks = [j for j, t in enumerate(snaps) if t in (snaps[0], 0, snaps[-1])]
        picks = sorted(set(picks))
        rows_ = [(arm, s) for arm in spec.arms for s in spec.sr_rows if s < len(maze.order)]
        if rows_:
            fig, axes = plt.subplots(
                len(rows_), len(picks), figsize=(3.2 * len(picks), 2.6 * len(rows_)), squeeze=False
            )
            for i, (arm, s) in enumerate(rows_):
                for jj, j in enumerate(picks):
                    m = _arm_mean("sr", j, spec, arm.name, tables, cells, maze, matrix=True)
                    row = m[s][maze.state_of_cell]  # state values -> per cell
                    im = maze.draw(axes[i, jj], row, cmap="magma")
                    t = snaps[j]
                    axes[i, jj].set_title(
                        f"{arm.name}: SR row of state {s}, {_snap_title(arm, t, spec)}", fontsize=8
                    )
                    fig.colorbar(im, ax=axes[i, jj], fraction=0.046).set_label("SR value", fontsize=7)
            fig.suptitle(
                f"SR rows on the maze (mean over {S} simulations; dashed: optimal path)", fontsize=10
            )
            fig.tight_layout()
            save(fig, "sr_rows.png")
    if "q" in tables and snaps:
        picks = sorted({j for j, t in enumerate(snaps) if t in (0, snaps[-1])})
        fig, axes = plt.subplots(
            len(spec.arms), len(picks), figsize=(3.6 * len(picks), 2.8 * len(spec.arms)), squeeze=False
        )
        for i, arm in enumerate(spec.arms):
            for jj, j in enumerate(picks):
                q = _arm_mean("q", j, spec, arm.name, tables, cells, maze, matrix=False)  # (states, A)
                ax = axes[i, jj]
                im, _ = maze.draw_q(ax, q)
                t = snaps[j]
                ax.set_title(f"{arm.name}: {_snap_title(arm, t, spec)}", fontsize=9)
                fig.colorbar(im, ax=ax, fraction=0.046).set_label("max Q, normalised", fontsize=7)
        fig.suptitle(f"Q-values and greedy actions (mean over {S} simulations)", fontsize=10)
        fig.tight_layout()
        save(fig, "q_values.png")
    pre_arms = [a for a in spec.arms if a.pre_trials and "goal_run" in summary["arms"].get(a.name, {})]
    if "q_true" in tables and 0 in snaps and pre_arms:
        # ---- Q from the SR and the true reward at the reward onset, greedy arrows, goal run (Figs. 38-39)
        j = snaps.index(0)
        fig, axes = plt.subplots(1, len(pre_arms), figsize=(3.8 * len(pre_arms), 3.2), squeeze=False)
        for ax, arm in zip(axes[0], pre_arms, strict=True):
            q = _arm_mean("q_true", j, spec, arm.name, tables, cells, maze, matrix=False)  # (states, A)
            im, qn = maze.draw_q(ax, q)
            path = goal_run_path(qn[maze.state_of_cell], maze.next_cell, maze.dist, maze.start)
            if path:
                pts = maze.centres[path]
                ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:red", lw=2.0, alpha=0.9)
                ax.plot(*pts[0], "o", ms=11, mfc="none", mec="tab:red", mew=2.0)
            ax.set_title(f"{arm.name}: goal run {max(len(path) - 1, 0)} moves (mean Q)", fontsize=9)
            cb = fig.colorbar(im, ax=ax, fraction=0.046)
            cb.set_label("max Q (SR x true reward), normalised", fontsize=7)
        fig.suptitle(
            f"Q from the SR and the true reward at the reward onset, mean over {S} simulations\n"
            "red: the longest greedy stretch of the optimal path into the goal, circle at its start",
            fontsize=9,
        )
        fig.tight_layout()
        save(fig, "goal_runs.png")
    for key, fname, ylabel in (
        ("goal_run", "greedy_runs.png", "greedy moves that reach the goal"),
        ("cosine_to_target", "cosine_similarity.png", "cosine similarity to the target SR"),
    ):
        arms = [
            (n, e[key]) for n, e in summary["arms"].items() if key in e and e[key].get("mean") is not None
        ]
        if not arms:
            continue
        fig, ax = plt.subplots(figsize=(1.6 * len(arms) + 2, 3.4))
        x = np.arange(len(arms))
        ax.bar(
            x,
            [e["mean"] for _, e in arms],
            yerr=[e["sem"] or 0 for _, e in arms],
            capsize=4,
            color="tab:blue",
        )
        ax.set_xticks(x, [n for n, _ in arms])
        ax.set_ylabel(ylabel)
        ax.set_title(f"at the reward onset, mean ± SEM over {S} simulations", fontsize=9)
        fig.tight_layout()
        save(fig, fname)
    # ---- final experience map (first arm, simulation 0)
    from torchrl_ratslam.experiments.plots import plot_experience_map
    from torchrl_ratslam.transforms import find_ratslam_transform

    x, y, _ = base.start_pose()
    fig, ax = plot_experience_map(
        find_ratslam_transform(env),
        0,
        world=maze.world,
        origin=(float(x), float(y)),
        doors=maze.doors,
        label=f"{spec.arms[0].name}, simulation 0",
    )
    save(fig, "experience_map.png")
    return written
