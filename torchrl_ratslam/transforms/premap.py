"""Pre-mapping: drive an environment through a fixed exploration order before learning.

The thesis maps the maze "in the same predefined order" before the latent-learning trials, with
RatSLAM running all the time. :func:`premap` does that on a ``TransformedEnv`` holding a
:class:`~torchrl_ratslam.transforms.RatSLAMTransform`, and returns what happened at every step.

Example:
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_ratslam.envs import BatchedMazeEnv
    >>> from torchrl_ratslam.transforms import RatSLAMTransform, premap
    >>> env = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett"), RatSLAMTransform("maze"))
    >>> log = premap(env, progress=False)
    >>> int(log["num_nodes"][-1, 0]) == env.base_env.num_free_cells
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import OneHot
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from torchrl_ratslam.transforms.ratslam_transform import RatSLAMTransform

__all__ = ["premap", "find_ratslam_transform"]


def find_ratslam_transform(env: EnvBase) -> RatSLAMTransform:
    """The :class:`RatSLAMTransform` inside ``env`` (a ``TransformedEnv``), or ``ValueError``."""
    if isinstance(env, TransformedEnv):
        t = env.transform
        items = list(t) if hasattr(t, "__iter__") else [t]
        for item in items:
            if isinstance(item, RatSLAMTransform):
                return item
    raise ValueError("env: expected a TransformedEnv holding a RatSLAMTransform")


def premap(
    env: EnvBase,
    actions: Sequence[int] | torch.Tensor | None = None,
    *,
    progress: bool = True,
    keys: Sequence[str] = ("node", "num_nodes"),
    ground_truth_key: tuple[str, str] | None = ("ground_truth", "true_cell"),
) -> dict[str, torch.Tensor]:
    """Reset ``env`` and apply ``actions`` (default: the base env's ``exploration_actions()``), the same
    sequence in every stream of a batched env, or ``(T, B)`` per-stream actions.

    Returns ``{key: (T+1, *batch)}`` stacked from the reset and every step (``keys`` plus the ground
    truth cell when the env reports one), so callers can check the map against the truth.
    """
    find_ratslam_transform(env)  # fail early with a clear message
    if actions is None:
        base = env.base_env
        if not hasattr(base, "exploration_actions"):
            raise ValueError("premap: pass actions; the base env has no exploration_actions()")
        actions = base.exploration_actions()
    actions = torch.as_tensor(actions, dtype=torch.long)
    td = env.reset()
    bs = td.batch_size
    if actions.dim() == 1:
        actions = actions.reshape(-1, *([1] * len(bs))).expand(-1, *bs)
    if tuple(actions.shape[1:]) != tuple(bs):
        raise ValueError(f"premap: actions of shape {tuple(actions.shape)} do not fit the batch {tuple(bs)}")
    if bool(((actions < 0) | (actions > 3)).any()):
        raise ValueError("premap: actions must lie in 0..3")
    log = {k: [td.get(k).clone()] for k in keys}
    want_truth = ground_truth_key is not None and ground_truth_key in td.keys(include_nested=True)
    if want_truth:
        log["true_cell"] = [td.get(ground_truth_key).clone()]
    onehot = _wants_one_hot(env)
    for a in tqdm(actions, desc="pre-mapping", disable=not progress):
        td.set("action", torch.nn.functional.one_hot(a, 4).to(td.device) if onehot else a.to(td.device))
        td = env.step(td)
        nxt: TensorDictBase = td.get("next")
        for k in keys:
            log[k].append(nxt.get(k).clone())
        if want_truth:
            log["true_cell"].append(nxt.get(ground_truth_key).clone())
        td = nxt.clone()
    return {k: torch.stack(v) for k, v in log.items()}


def _wants_one_hot(env: EnvBase) -> bool:
    return isinstance(env.full_action_spec["action"], OneHot)
