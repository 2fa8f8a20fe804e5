"""Natively batched TorchRL maze env: B mazes advanced by one :class:`MazeCore` call per step.

Agent keys: ``pixels (B, F, H, W) uint8``, ``odometry (B, F, 2)``, ``dt (B, F)``, ``ranges (B, 4)``;
evaluation-only ground truth under ``("ground_truth", "true_cell" | "true_pose" | "blocked")``.
Actions: ``Categorical(4)`` int64 (B,); one-hot (B, 4) input is accepted too; a missing, float, bool,
out-of-range or wrongly shaped action raises ``ValueError`` before any stream moves. Partial resets through
the ``"_reset"`` mask.

Example::

    >>> env = BatchedMazeEnv(batch_size=3, layout="blodgett", frames_per_step=2)
    >>> td = env.rollout(4)
    >>> td.batch_size, td["next", "pixels"].shape
    (torch.Size([3, 4]), torch.Size([3, 4, 2, 64, 256]))
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .graph_env import read_action
from .maze import MazeConfig, MazeCore, MazeFacts, check_seed

__all__ = ["BatchedMazeEnv"]


class BatchedMazeEnv(MazeFacts, EnvBase):
    """B maze streams as one TorchRL env (see module docstring and :class:`MazeConfig` for kwargs).

    Example::

        >>> env = BatchedMazeEnv(batch_size=2, layout="tolman", frames_per_step=1)
        >>> td = env.reset()
        >>> td["ground_truth", "true_cell"].tolist()
        [40, 40]
    """

    def __init__(
        self, batch_size: int = 1, device: str | torch.device = "cpu", seed: int | None = None, **kwargs: Any
    ) -> None:
        if not (isinstance(batch_size, int) and not isinstance(batch_size, bool) and batch_size >= 1):
            raise ValueError(f"batch_size = {batch_size!r}: expected an integer >= 1")
        check_seed("seed", seed)
        config = MazeConfig.from_kwargs(**kwargs)  # checked before the env is set up
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.config = config
        self.core = MazeCore(self.config, batch_size=batch_size, rng_seed=seed)
        b, f, h, w = batch_size, self.config.frames_per_step, self.config.height, self.config.width
        dev = self.device
        f_px = 1 if self.config.render_frames == "last" else f
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(b, f_px, h, w), dtype=torch.uint8, device=dev),
            odometry=Unbounded(shape=(b, f, 2), dtype=torch.float32, device=dev),
            dt=Unbounded(shape=(b, f), dtype=torch.float32, device=dev),
            ranges=Bounded(0.0, self.core.max_range, shape=(b, 4), dtype=torch.float32, device=dev),
            ground_truth=Composite(
                true_cell=Unbounded(shape=(b,), dtype=torch.int64, device=dev),
                true_pose=Unbounded(shape=(b, 3), dtype=torch.float64, device=dev),
                blocked=Binary(n=1, shape=(b, 1), dtype=torch.bool, device=dev),
                shape=(b,),
                device=dev,
            ),
            shape=(b,),
            device=dev,
        )
        self.action_spec = Categorical(4, shape=(b,), dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(b, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            {
                key: Categorical(2, shape=(b, 1), dtype=torch.bool, device=dev)
                for key in ("done", "terminated", "truncated")
            },
            shape=(b,),
            device=dev,
        )

    # TorchRL API ----------------------------------------------------------------------------------
    def _obs_td(self, obs: dict[str, np.ndarray]) -> TensorDict:
        gt = self.core.ground_truth()
        dev = self.device
        b = self.batch_size
        return TensorDict(
            {
                "pixels": torch.from_numpy(obs["pixels"]).to(dev),
                "odometry": torch.from_numpy(obs["odometry"]).to(dev),
                "dt": torch.from_numpy(obs["dt"]).to(dev),
                "ranges": torch.from_numpy(obs["ranges"]).to(dev),
                "ground_truth": TensorDict(
                    {
                        "true_cell": torch.from_numpy(gt["true_cell"]).to(dev),
                        "true_pose": torch.from_numpy(gt["true_pose"]).to(dev),
                        "blocked": torch.from_numpy(gt["blocked"]).to(dev).reshape(*b, 1),
                    },
                    batch_size=b,
                    device=dev,
                ),
            },
            batch_size=b,
            device=dev,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size).cpu().numpy()
        obs = self.core.reset(mask=mask)
        td = self._obs_td(obs)
        b = self.batch_size
        for key in ("done", "terminated", "truncated"):
            td.set(key, torch.zeros((*b, 1), dtype=torch.bool, device=self.device))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = read_action(tensordict, 4, self.batch_size, "BatchedMazeEnv")  # categorical or one-hot
        out = self.core.step(action.cpu().numpy())
        td = self._obs_td(out)
        b = self.batch_size
        dev = self.device
        term = torch.from_numpy(out["terminated"]).to(dev).reshape(*b, 1)
        trunc = torch.from_numpy(out["truncated"]).to(dev).reshape(*b, 1)
        td.set("reward", torch.from_numpy(out["reward"].astype(np.float32)).to(dev).reshape(*b, 1))
        td.set("terminated", term)
        td.set("truncated", trunc)
        td.set("done", term | trunc)
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.core.rng = np.random.default_rng(check_seed("seed", seed))
        self.core.start_ptr[:] = 0
