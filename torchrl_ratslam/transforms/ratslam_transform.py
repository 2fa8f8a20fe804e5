"""RatSLAMTransform: raw observations become topology-node states with known / possible action masks.

``TransformedEnv(env, RatSLAMTransform(...))`` runs RatSLAM on every frame of every step and hands the
agent the index of the current experience-map node (thesis section 5.1: each experience is a node),
plus masks of the actions already known at that node and the actions still possible there (range
sensor reading above ``min_range`` and never taken; thesis Fig. 28). The map grows while the agent
acts and persists across resets.

Example:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_ratslam.envs import BatchedMazeEnv
    >>> from torchrl_ratslam.transforms import RatSLAMTransform
    >>> env = TransformedEnv(BatchedMazeEnv(batch_size=2, layout="blodgett"), RatSLAMTransform("maze"))
    >>> td = env.reset()
    >>> td["node"].tolist(), td["action_mask"].shape
    ([0, 0], torch.Size([2, 4]))
    >>> td = env.step(td.set("action", torch.tensor([0, 0])))  # both move right to the next cell
    >>> td["next", "node"].tolist(), td["next", "num_nodes"].tolist()
    ([1, 1], [2, 2])
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.io import save_ratslam
from torchrl_ratslam.transforms.topology_graph import MaxNodesExceeded, TopologyGraph

__all__ = ["MaxNodesExceeded", "RatSLAMTransform"]

_OUT = ("node", "num_nodes", "known_action_mask", "possible_action_mask", "action_mask", "node_pose")


class RatSLAMTransform(Transform):
    """Run RatSLAM inside a TorchRL env and expose topology-node states and action masks.

    Args:
        config: a :class:`~torchrl_ratslam.ratslam.RatSLAMConfig` or a preset name (default ``"maze"``).
        max_nodes: node capacity (size of the one-hot ``observation``). Exceeding it raises
            :class:`~torchrl_ratslam.transforms.MaxNodesExceeded` unless ``grow=True``.
        grow: let the graph grow past ``max_nodes`` (incompatible with ``one_hot``, whose spec is fixed).
        one_hot: also write a float one-hot ``observation`` of size ``max_nodes``.
        pixels_key: image key: ``(..., H, W)``, ``(..., H, W, 3)``, ``(..., F, H, W)`` or
            ``(..., F, H, W, 3)``,
            uint8 or float in [0, 1].
        odometry_key, dt_key: optional ``(..., F, 2)`` (vtrans m/s, vrot rad/s) and ``(..., F)`` seconds.
            Missing odometry: RatSLAM's visual odometry (every frame is then matched, see ``view_frames``).
        ranges_key: optional ``(..., A)`` distances in the action directions. Missing: every action not yet
            taken counts as possible.
        action_key: the env's action (categorical or one-hot).
        env_mask_key: an env-provided action mask with this key is intersected with ours.
        num_actions: A (4: right, up, left, down).
        min_range: a direction is possible when its range exceeds this (thesis ``min_d``).
        min_move: with odometry, a step whose frames travel more than this (metres) counts as a move even
            if the node did not change; without odometry a move is a change of node.
        view_frames: ``"last"`` matches only the last frame of each step against the templates (the motion
            frames are path-integrated as odometry-only frames, so one maze cell gives one view) or
            ``"all"`` (every frame is a full RatSLAM step).
        clear_on_reset: forget the map at every reset (default: the map persists across resets; a reset is
            a teleport, no link is made across it and RatSLAM re-localises by view matching).
        frozen: localise only; the map never grows.
        device, dtype: of the RatSLAM state.

    Output keys (declared in :meth:`transform_observation_spec`): ``node`` (int64), ``num_nodes``,
    ``known_action_mask`` / ``possible_action_mask`` / ``action_mask`` (bool, A), ``node_pose``
    (x, y, th in the map), optionally ``observation``.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ratslam.envs import BatchedMazeEnv
        >>> t = RatSLAMTransform("maze", max_nodes=64, one_hot=True)
        >>> env = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett"), t)
        >>> env.reset()["observation"].shape
        torch.Size([1, 64])
    """

    def __init__(
        self,
        config: RatSLAMConfig | str = "maze",
        *,
        max_nodes: int = 1024,
        grow: bool = False,
        one_hot: bool = False,
        pixels_key: str = "pixels",
        odometry_key: str = "odometry",
        dt_key: str = "dt",
        ranges_key: str = "ranges",
        action_key: str = "action",
        env_mask_key: str = "action_mask",
        num_actions: int = 4,
        min_range: float = 0.5,
        min_move: float = 0.25,
        view_frames: str = "last",
        clear_on_reset: bool = False,
        frozen: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if isinstance(config, str):
            config = RatSLAMConfig.from_preset(config)
        if not isinstance(config, RatSLAMConfig):
            raise ValueError(
                f"RatSLAMTransform: config must be a RatSLAMConfig or preset name, got {config!r}"
            )
        if int(max_nodes) < 1:
            raise ValueError(f"RatSLAMTransform: max_nodes={max_nodes}, expected >= 1")
        if grow and one_hot:
            raise ValueError(
                "RatSLAMTransform: grow=True cannot be combined with one_hot=True (fixed spec size)"
            )
        if view_frames not in ("last", "all"):
            raise ValueError(f"RatSLAMTransform: view_frames={view_frames!r}, expected 'last' or 'all'")
        if not min_range >= 0 or not min_move >= 0:
            raise ValueError("RatSLAMTransform: min_range and min_move must be >= 0")
        out_keys = list(_OUT) + (["observation"] if one_hot else [])
        super().__init__(in_keys=[pixels_key], out_keys=out_keys)
        self.config = config
        self.max_nodes = int(max_nodes)
        self.grow = bool(grow)
        self.one_hot = bool(one_hot)
        self.pixels_key, self.odometry_key, self.dt_key = pixels_key, odometry_key, dt_key
        self.ranges_key, self.action_key, self.env_mask_key = ranges_key, action_key, env_mask_key
        self.num_actions = int(num_actions)
        self.min_range, self.min_move = float(min_range), float(min_move)
        self.view_frames = view_frames
        self.clear_on_reset = bool(clear_on_reset)
        self.frozen = bool(frozen)
        self.slam_device = torch.device(device) if device is not None else torch.device("cpu")
        self.slam_dtype = dtype
        self.slam: RatSLAM | None = None
        self.graph: TopologyGraph | None = None
        self._bs: torch.Size | None = None
        self._node: torch.Tensor | None = None
        self._last: dict[str, torch.Tensor] = {}

    # ---------------------------------------------------------------------------------- setup
    def _ensure(self, batch_size: torch.Size) -> None:
        bs = torch.Size(batch_size)
        if self.slam is not None:
            if bs != self._bs:
                raise ValueError(
                    f"RatSLAMTransform: batch size changed from {tuple(self._bs)} to {tuple(bs)}"
                )
            return
        self._bs = bs
        self.slam = RatSLAM(self.config, batch_size=tuple(bs), device=self.slam_device, dtype=self.slam_dtype)
        self.graph = TopologyGraph(
            self.slam.num_streams, self.max_nodes, self.num_actions, self.grow, self.slam_device
        )
        self._node = torch.full((self.slam.num_streams,), -1, dtype=torch.long, device=self.slam_device)

    @property
    def num_nodes(self) -> torch.Tensor:
        """Nodes per stream (batch shape)."""
        if self.graph is None:
            return torch.zeros((), dtype=torch.long)
        return self.graph.num_nodes.reshape(self._bs)

    # ---------------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        dev = observation_spec.device
        A = self.num_actions
        observation_spec["node"] = Unbounded(shape=shape, dtype=torch.int64, device=dev)
        observation_spec["num_nodes"] = Unbounded(shape=shape, dtype=torch.int64, device=dev)
        for key in ("known_action_mask", "possible_action_mask", "action_mask"):
            observation_spec[key] = Binary(n=A, shape=(*shape, A), dtype=torch.bool, device=dev)
        observation_spec["node_pose"] = Unbounded(shape=(*shape, 3), dtype=torch.float32, device=dev)
        if self.one_hot:
            observation_spec["observation"] = Bounded(
                0.0, 1.0, shape=(*shape, self.max_nodes), dtype=torch.float32, device=dev
            )
        return observation_spec

    # ---------------------------------------------------------------------------------- inputs
    def _frames(self, td: TensorDictBase) -> torch.Tensor:
        """Pixels as ``(B, F, H, W[, 3])``."""
        if self.pixels_key not in td.keys(include_nested=True):
            raise KeyError(f"RatSLAMTransform: the env output has no {self.pixels_key!r} key (pixels_key)")
        px = td.get(self.pixels_key)
        nb = len(self._bs)
        B = self.slam.num_streams
        if px.dtype != torch.uint8 and not px.dtype.is_floating_point:
            raise ValueError(f"{self.pixels_key}: dtype {px.dtype}, expected uint8 or float images")
        extra = px.dim() - nb
        if extra == 2:
            return px.reshape(B, 1, *px.shape[nb:])
        if extra == 3:
            if px.shape[-1] == 3:
                return px.reshape(B, 1, *px.shape[nb:])
            return px.reshape(B, *px.shape[nb:])
        if extra == 4 and px.shape[-1] == 3:
            return px.reshape(B, *px.shape[nb:])
        raise ValueError(
            f"{self.pixels_key}: shape {tuple(px.shape)} for batch {tuple(self._bs)}, expected (..., H, W), "
            "(..., H, W, 3), (..., F, H, W) or (..., F, H, W, 3)"
        )

    def _odometry(self, td: TensorDictBase, F: int) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(odometry (B, F, 2), dt (B, F))`` or ``(None, None)``."""
        keys = td.keys(include_nested=True)
        if self.odometry_key not in keys:
            return None, None
        B = self.slam.num_streams
        odo = td.get(self.odometry_key).to(self.slam_device, torch.float64)
        try:
            odo = odo.reshape(B, F, 2)
        except RuntimeError:
            raise ValueError(
                f"{self.odometry_key}: shape {tuple(odo.shape)}, expected (..., {F}, 2) for {F} frames"
            ) from None
        if self.dt_key in keys:
            dt = td.get(self.dt_key).to(self.slam_device, torch.float64)
            dt = dt.reshape(B, -1)
            if dt.shape[1] == 1:
                dt = dt.expand(B, F)
            if dt.shape[1] != F:
                raise ValueError(f"{self.dt_key}: shape {tuple(dt.shape)}, expected (..., {F}) or (..., 1)")
        else:
            dt = torch.full((B, F), 1.0 / self.config.camera_hz, dtype=torch.float64, device=self.slam_device)
        return odo, dt

    def _ranges(self, td: TensorDictBase) -> torch.Tensor | None:
        if self.ranges_key not in td.keys(include_nested=True):
            return None
        r = td.get(self.ranges_key).to(self.slam_device)
        return r.reshape(self.slam.num_streams, self.num_actions)

    def _actions(self, td: TensorDictBase) -> torch.Tensor:
        if self.action_key not in td.keys(include_nested=True):
            raise KeyError(f"RatSLAMTransform: no {self.action_key!r} in the step input (action_key)")
        a = td.get(self.action_key).to(self.slam_device)
        B = self.slam.num_streams
        if (
            a.numel() == B * self.num_actions
            and a.dim() == len(self._bs) + 1
            and a.shape[-1] == self.num_actions
        ):
            return a.reshape(B, self.num_actions).float().argmax(-1)  # one-hot
        return a.reshape(B).long()

    # ---------------------------------------------------------------------------------- core
    def _run(self, frames: torch.Tensor, odo, dt, active: torch.Tensor, teleported: bool):
        """Feed every frame of this step to RatSLAM; returns the last frame's (flat) output and the
        distance travelled ``(B,)``. With odometry and ``view_frames="last"`` the motion frames go to
        :meth:`~torchrl_ratslam.ratslam.RatSLAM.step_odometry` in one call, then the last frame is a full
        step; otherwise every frame is a :meth:`~torchrl_ratslam.ratslam.RatSLAM.step`."""
        slam = self.slam
        F = frames.shape[1]
        bs = tuple(self._bs)
        act = active.reshape(bs)

        def full_step(f: int, vt, vr, d):
            return slam.step_flat(
                frames[:, f].reshape(*bs, *frames.shape[2:]),
                None if vt is None else vt.reshape(bs),
                None if vr is None else vr.reshape(bs),
                None if d is None else d.reshape(bs),
                frozen=self.frozen,
                active=act,
            )

        if odo is None:
            out = None
            for f in range(F):
                out = full_step(f, None, None, None)
            return out, torch.zeros(slam.num_streams, dtype=torch.float64, device=self.slam_device)
        vt, vr = odo[:, :, 0], odo[:, :, 1]  # (B, F)
        if teleported:
            vt, vr = torch.zeros_like(vt), torch.zeros_like(vr)
        dist = (vt * dt).abs().cumsum(dim=1)[:, -1]  # frame by frame, in order
        if self.view_frames == "all":
            for f in range(F):
                out = full_step(f, vt[:, f], vr[:, f], dt[:, f])
            return out, dist
        if F > 1:
            slam.step_odometry(
                vt[:, :-1].reshape(*bs, F - 1),
                vr[:, :-1].reshape(*bs, F - 1),
                dt[:, :-1].reshape(*bs, F - 1),
                active=act,
            )
        return full_step(F - 1, vt[:, -1], vr[:, -1], dt[:, -1]), dist

    def _outputs(self, node: torch.Tensor, pose: torch.Tensor, ranges, env_mask) -> dict[str, torch.Tensor]:
        g = self.graph
        known = g.known_mask(node)
        possible = ~g.taken_mask(node)
        if ranges is not None:
            possible = possible & (ranges > self.min_range)
        mask = known | possible
        if env_mask is not None:
            mask = mask & env_mask
        empty = ~mask.any(-1, keepdim=True)
        fallback = env_mask if env_mask is not None else torch.ones_like(mask)
        mask = torch.where(empty, fallback, mask)
        out = {
            "node": node.clone(),
            "num_nodes": g.num_nodes.clone(),
            "known_action_mask": known,
            "possible_action_mask": possible,
            "action_mask": mask,
            "node_pose": torch.nan_to_num(pose.to(torch.float32), nan=0.0),
        }
        if self.one_hot:
            oh = torch.zeros(node.shape[0], self.max_nodes, dtype=torch.float32, device=node.device)
            oh[torch.arange(node.shape[0]), node.clamp(min=0, max=self.max_nodes - 1)] = 1.0
            out["observation"] = oh
        return out

    def _write(self, td: TensorDictBase, out: dict[str, torch.Tensor]) -> TensorDictBase:
        bs = tuple(self._bs)
        dev = td.device
        for k, v in out.items():
            v = v.reshape(bs + tuple(v.shape[1:]))
            td.set(k, v.to(dev) if dev is not None else v)
        return td

    def _env_mask(self, td: TensorDictBase) -> torch.Tensor | None:
        if self.env_mask_key in td.keys(include_nested=True):
            return (
                td.get(self.env_mask_key)
                .to(self.slam_device)
                .reshape(self.slam.num_streams, self.num_actions)
                .bool()
            )
        return None

    def _update(
        self, td: TensorDictBase, active: torch.Tensor, action: torch.Tensor | None
    ) -> TensorDictBase:
        frames = self._frames(td)
        odo, dt = self._odometry(td, frames.shape[1])
        ranges = self._ranges(td)
        env_mask = self._env_mask(td)
        teleported = action is None
        out, dist = self._run(frames, odo, dt, active, teleported)  # out: flat (B, ...) tensors
        node = torch.where(active, out["exp_id"], self._node)
        n_exps = self.slam.experience_map.num_exps
        self.graph.check_capacity(n_exps)
        self.graph.ensure_nodes(n_exps)
        if action is not None:
            moved = node != self._node
            if odo is not None:
                moved = moved | (dist > self.min_move)
            self.graph.record(self._node, action, node, moved, mask=active)
        self._node = node
        new = self._outputs(node, out["pose"], ranges, env_mask)
        if self._last:
            new = {
                k: torch.where(active.reshape(-1, *([1] * (v.dim() - 1))), v, self._last[k])
                for k, v in new.items()
            }
        self._last = {k: v.clone() for k, v in new.items()}
        return self._write(td, new)

    # ---------------------------------------------------------------------------------- hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._ensure(tensordict_reset.batch_size)
        B = self.slam.num_streams
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B, -1).any(-1).to(self.slam_device)
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=self.slam_device)
        if not bool(mask.any()):
            return self._write(tensordict_reset, self._last) if self._last else tensordict_reset
        bs = tuple(self._bs)
        if self.clear_on_reset:
            self.slam.clear(mask.reshape(bs))
            self.graph.clear(mask)
        else:
            self.slam.teleport(mask.reshape(bs))
        self._node = torch.where(mask, torch.full_like(self._node, -1), self._node)
        return self._update(tensordict_reset, mask, action=None)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.slam is None:
            raise RuntimeError("RatSLAMTransform: step before reset; call env.reset() first")
        action = self._actions(tensordict)
        active = torch.ones(self.slam.num_streams, dtype=torch.bool, device=self.slam_device)
        return self._update(next_tensordict, active, action)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("RatSLAMTransform needs the env's action: use it inside a TransformedEnv")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("RatSLAMTransform is stateful and needs the env: use it inside a TransformedEnv")

    # ---------------------------------------------------------------------------------- read-out
    def node_poses(self, stream: int = 0) -> torch.Tensor:
        """``(n, 3)`` map poses of one stream's nodes."""
        return self.slam.experience_map.poses(stream)

    def plot_graph(self, stream: int = 0, ax=None):
        """The topology graph of one stream at the nodes' map poses, with the current node's masks;
        returns ``(fig, ax)``."""
        n = int(self.graph.num_nodes[stream])
        masks = {}
        if self._last:
            for key in ("known_action_mask", "possible_action_mask"):
                m = torch.zeros(n, self.num_actions, dtype=torch.bool)
                cur = int(self._node[stream])
                if 0 <= cur < n:
                    m[cur] = self._last[key][stream].cpu()
                masks[key] = m
        return self.graph.plot(stream, self.node_poses(stream), masks, ax=ax, current=int(self._node[stream]))

    # ---------------------------------------------------------------------------------- persistence
    def _extra(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        tensors = {f"extra.graph.{k}": v for k, v in self.graph.state_dict().items()}
        tensors["extra.node"] = self._node.clone()
        for k, v in self._last.items():
            tensors[f"extra.last.{k}"] = v.clone()
        meta = {"transform": "RatSLAMTransform", "max_nodes": self.max_nodes, "batch_size": list(self._bs)}
        return tensors, meta

    def save(self, path: str | Path) -> Path:
        """Write the map, the topology graph and the current nodes to one map file (safetensors)."""
        if self.slam is None:
            raise RuntimeError("RatSLAMTransform.save: nothing mapped yet (reset the env first)")
        tensors, meta = self._extra()
        return save_ratslam(self.slam, path, extra_metadata=meta, extra_tensors=tensors)

    def load(self, path: str | Path) -> None:
        """Replace the map and graph by those of a file written by :meth:`save` (validated first)."""
        slam, extra, meta = RatSLAM.load_with_extra(path, device=self.slam_device)
        self._restore(slam, extra, meta, f"map file {str(path)!r}")

    def _restore(
        self, slam: RatSLAM, extra: dict[str, torch.Tensor], meta: dict[str, Any], source: str
    ) -> None:
        """The one restore path of :meth:`load` and :meth:`set_extra_state`: check everything (marker,
        batch size, graph, current nodes, last masks), then replace the state; ``source`` names the
        file or checkpoint in errors. Nothing changes when a check fails."""
        if meta.get("transform") != "RatSLAMTransform":
            raise ValueError(f"{source} holds no RatSLAMTransform graph")
        if self._bs is not None and tuple(slam.batch_size) != tuple(self._bs):
            raise ValueError(
                f"{source} has batch size {tuple(slam.batch_size)}, the env has {tuple(self._bs)}"
            )
        graph = TopologyGraph(slam.num_streams, self.max_nodes, self.num_actions, self.grow, self.slam_device)
        graph.load_state_dict(
            {k[len("extra.graph.") :]: v for k, v in extra.items() if k.startswith("extra.graph.")}
        )
        node = extra.get("extra.node")
        if not isinstance(node, torch.Tensor) or tuple(node.shape) != (slam.num_streams,):
            raise ValueError(
                f"{source}: 'extra.node' missing or of the wrong shape (expected ({slam.num_streams},))"
            )
        last = {k[len("extra.last.") :]: v for k, v in extra.items() if k.startswith("extra.last.")}
        for key, v in last.items():
            if not isinstance(v, torch.Tensor) or v.shape[:1] != (slam.num_streams,):
                raise ValueError(
                    f"{source}: 'extra.last.{key}' has the wrong shape, expected ({slam.num_streams}, …)"
                )
        self.config = slam.config
        self.slam, self.graph, self._bs = slam, graph, torch.Size(slam.batch_size)
        self._node = node.to(self.slam_device).long()
        self._last = {k: v.to(self.slam_device) for k, v in last.items()}

    def get_extra_state(self) -> dict[str, Any]:
        """Checkpoint support through ``state_dict()``: all tensors plus the config."""
        if self.slam is None:
            return {}
        tensors, meta = self._extra()
        return {
            "config": json.dumps(self.config.to_dict()),
            "meta": meta,
            "slam": self.slam.state_dict(),
            "image_shape": self.slam.image_shape,
            "extra": tensors,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`get_extra_state` (through ``load_state_dict``), with :meth:`load`'s checks."""
        if not state:
            return
        missing = [k for k in ("config", "meta", "slam", "image_shape", "extra") if k not in state]
        if missing:
            raise ValueError(f"RatSLAMTransform checkpoint: missing {missing}")
        config = RatSLAMConfig.from_dict(json.loads(state["config"]))
        meta = state["meta"]
        bs = torch.Size(meta.get("batch_size", ()))
        slam = RatSLAM(config, batch_size=tuple(bs), device=self.slam_device, dtype=self.slam_dtype)
        slam.load_state_dict(state["slam"], image_shape=state["image_shape"])
        self._restore(slam, state["extra"], meta, "RatSLAMTransform checkpoint")

    def __repr__(self) -> str:
        n = None if self.graph is None else self.graph.num_nodes.tolist()
        return f"RatSLAMTransform(max_nodes={self.max_nodes}, nodes={n}, view_frames={self.view_frames!r})"
