"""The chapter-5 experiment protocols: which arms run side by side, and the trial schedule of each stream.

An experiment (``conf/experiment/NAME.yaml``, selected as ``+experiment=NAME``) is one sweep point of a
thesis figure: a maze, a policy, a ``tau`` ... and the **arms** compared at that point, e.g. latent and
direct agents. The arms run in one batched program: ``simulations`` streams per arm, arm ``i`` owning
streams ``i * simulations .. (i + 1) * simulations - 1``. Every stream has the same trial rows:

* rows ``0 .. max_pre - 1`` are the pre-exposure trials ``-max_pre .. -1`` (unrewarded);
* rows ``max_pre .. max_pre + trials - 1`` are the rewarded trials ``0 .. trials - 1``.

An arm with ``pre_trials`` p starts at row ``max_pre - p``, so row ``r`` is the same task for every arm
that runs it (direct agents: p = 0, they start at the reward onset). The maze switches each stream's
task by itself at the reset that starts a trial (:meth:`~torchrl_ratslam.envs.BatchedMazeEnv.set_schedule`).

Example:
    >>> from omegaconf import OmegaConf
    >>> spec = experiment_spec(OmegaConf.create({
    ...     "simulations": 2, "trials": 3, "env": {"layout": "blodgett"},
    ...     "experiment": {"name": "latent_vs_direct", "arms": [
    ...         {"name": "latent", "pre_trials": 2}, {"name": "direct", "pre_trials": 0}]}}))
    >>> spec.rows, spec.start_rows().tolist(), spec.unrewarded_trials().tolist()
    (5, [0, 0, 2, 2], [2, 2, 0, 0])
    >>> spec.sr_rows, spec.tf_starts, spec.snapshot_trials   # null: first, onset, middle, last, end
    ((0, 10), (0, 8, 14, 19), (-2, 0, 2, 3))
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

__all__ = ["EXPERIMENTS", "DESIGNS", "Arm", "ExperimentSpec", "experiment_spec", "MAZE_DEFAULTS"]

#: the experiments of thesis chapter 5, one ``conf/experiment/NAME.yaml`` each
EXPERIMENTS = ("rewarded_tau", "latent_vs_direct", "single_vs_timefixed", "doors", "policies")
#: pre-exposure designs (thesis 5.4)
DESIGNS = ("single_trial", "time_fixed")

#: per maze: the states whose SR rows are drawn (thesis Fig. 34) and the time-fixed start cycle (5.4),
#: in the thesis's state numbers (the order of the fixed exploration = the pre-mapped node indices)
MAZE_DEFAULTS = {
    "blodgett": {"sr_rows": (0, 10), "tf_starts": (0, 8, 14, 19)},
    "tolman": {"sr_rows": (0, 19), "tf_starts": (0, 8, 14, 19, 23, 29, 36, 42)},
}

_KEYS = {"name", "arms", "snapshot_trials", "sr_rows", "tf_starts", "target_arm"}
_ARM_KEYS = {"name", "pre_trials", "pre_design"}


@dataclass(frozen=True)
class Arm:
    """One compared condition inside a run: ``pre_trials`` unrewarded trials in ``pre_design``
    (``'single_trial'`` or ``'time_fixed'``) before the rewarded ones.

    Example:
        >>> Arm("latent", 50).pre_design
        'single_trial'
    """

    name: str
    pre_trials: int = 0
    pre_design: str = "single_trial"


@dataclass(frozen=True)
class ExperimentSpec:
    """A checked experiment: its arms, rewarded ``trials`` and ``simulations`` per arm, the trials at
    whose start the SR and Q-values are kept (``snapshot_trials``, relative to the reward onset;
    ``trials`` itself means after the last trial), the SR rows drawn on the maze, the time-fixed starts
    (thesis state numbers) and the arm whose final SR is the target of the cosine similarities.

    Example:
        >>> spec = ExperimentSpec("doors", (Arm("latent", 5), Arm("direct")), trials=4, simulations=3)
        >>> spec.max_pre, spec.arm_of_stream(4), spec.trial_of_row(6)
        (5, 'direct', 1)
    """

    name: str
    arms: tuple[Arm, ...]
    trials: int
    simulations: int
    snapshot_trials: tuple[int, ...] = ()
    sr_rows: tuple[int, ...] = ()
    tf_starts: tuple[int, ...] = ()
    target_arm: str | None = None

    @property
    def max_pre(self) -> int:
        """Pre-exposure rows (the longest pre-exposure of the arms)."""
        return max(a.pre_trials for a in self.arms)

    @property
    def rows(self) -> int:
        """Trial rows of every stream: ``max_pre + trials``."""
        return self.max_pre + self.trials

    @property
    def num_streams(self) -> int:
        return len(self.arms) * self.simulations

    def arm_index(self) -> torch.Tensor:
        """``(num_streams,)`` arm index of every stream."""
        return torch.arange(len(self.arms)).repeat_interleave(self.simulations)

    def arm_of_stream(self, b: int) -> str:
        return self.arms[b // self.simulations].name

    def streams_of(self, arm: str) -> slice:
        i = [a.name for a in self.arms].index(arm)
        return slice(i * self.simulations, (i + 1) * self.simulations)

    def start_rows(self) -> torch.Tensor:
        """``(num_streams,)`` the row each stream starts at."""
        return torch.tensor([self.max_pre - a.pre_trials for a in self.arms]).repeat_interleave(
            self.simulations
        )

    def unrewarded_trials(self) -> torch.Tensor:
        """``(num_streams,)`` pre-exposure trials of each stream (the maze's schedule)."""
        return torch.tensor([a.pre_trials for a in self.arms]).repeat_interleave(self.simulations)

    def pre_designs(self) -> list[str]:
        """The pre-exposure design of each stream."""
        return [a.pre_design for a in self.arms for _ in range(self.simulations)]

    def trial_of_row(self, row: int) -> int:
        """Trial number (relative to the reward onset) of a row."""
        return int(row) - self.max_pre

    def row_of_trial(self, trial: int) -> int:
        return int(trial) + self.max_pre


def _int(key: str, v, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ValueError(f"{key}={v!r}: expected an integer >= {lo}")
    return int(v)


def _int_list(key: str, v, lo: int | None = None, hi: int | None = None) -> tuple[int, ...]:
    if v is None:
        return ()
    if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
        raise ValueError(f"{key}={v!r}: expected a list of integers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int):
            raise ValueError(f"{key}={list(v)!r}: expected a list of integers")
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise ValueError(f"{key}={list(v)!r}: expected integers in [{lo}, {hi}]")
        out.append(int(x))
    return tuple(out)


def experiment_spec(cfg) -> ExperimentSpec:
    """The :class:`ExperimentSpec` of a run config with an ``experiment`` group, checked before any work:
    every error names its key and the allowed values (unknown experiment names, arms, designs, negative
    trials, snapshot trials outside the schedule, SR rows or starts that are not states of the maze)."""
    exp = cfg.get("experiment")
    if not isinstance(exp, Mapping) and not hasattr(exp, "keys"):
        raise ValueError(
            f"experiment: expected a mapping (select one with +experiment=NAME, NAME in {list(EXPERIMENTS)})"
        )
    unknown = sorted(set(exp.keys()) - _KEYS)
    if unknown:
        raise ValueError(f"experiment: unknown key(s) {unknown}; expected some of {sorted(_KEYS)}")
    name = exp.get("name")
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment.name={name!r}: expected one of {list(EXPERIMENTS)}")
    trials = _int("trials", cfg.get("trials"), 1)
    sims = _int("simulations", cfg.get("simulations"), 1)
    arms_cfg = exp.get("arms")
    if not arms_cfg or isinstance(arms_cfg, (str, bytes)):
        raise ValueError(
            f"experiment.arms={arms_cfg!r}: expected a non-empty list of {{name, pre_trials, pre_design}}"
        )
    arms = []
    for i, a in enumerate(arms_cfg):
        key = f"experiment.arms[{i}]"
        if not hasattr(a, "keys"):
            raise ValueError(f"{key}={a!r}: expected a mapping with keys {sorted(_ARM_KEYS)}")
        bad = sorted(set(a.keys()) - _ARM_KEYS)
        if bad:
            raise ValueError(f"{key}: unknown key(s) {bad}; expected some of {sorted(_ARM_KEYS)}")
        arm_name = a.get("name")
        if not isinstance(arm_name, str) or not arm_name.isidentifier():
            raise ValueError(f"{key}.name={arm_name!r}: expected a name (letters, digits, _)")
        design = a.get("pre_design", "single_trial")
        if design not in DESIGNS:
            raise ValueError(f"{key}.pre_design={design!r}: expected one of {list(DESIGNS)}")
        arms.append(Arm(arm_name, _int(f"{key}.pre_trials", a.get("pre_trials", 0), 0), design))
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise ValueError(f"experiment.arms: names must differ, got {names}")
    max_pre = max(a.pre_trials for a in arms)
    snaps = exp.get("snapshot_trials")
    if snaps is None:  # the thesis's trials -50, 0, 24, 49 (Fig. 33) and the end, for any schedule
        snaps = tuple(sorted({-max_pre, 0, max(trials // 2 - 1, 0), trials - 1, trials}))
    snaps = _int_list("experiment.snapshot_trials", snaps, -max_pre, trials)
    layout = str(cfg.get("env", {}).get("layout", ""))
    defaults = MAZE_DEFAULTS.get(layout, {"sr_rows": (0,), "tf_starts": (0,)})
    sr_rows = exp.get("sr_rows")
    tf_starts = exp.get("tf_starts")
    sr_rows = defaults["sr_rows"] if sr_rows is None else _int_list("experiment.sr_rows", sr_rows, 0)
    tf_starts = (
        defaults["tf_starts"] if tf_starts is None else _int_list("experiment.tf_starts", tf_starts, 0)
    )
    if not tf_starts:
        raise ValueError("experiment.tf_starts: expected at least one state")
    target = exp.get("target_arm")
    if target is not None and target not in names:
        raise ValueError(f"experiment.target_arm={target!r}: expected null or one of the arms {names}")
    return ExperimentSpec(name, tuple(arms), trials, sims, snaps, tuple(sr_rows), tuple(tf_starts), target)
