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
import math
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.auto_config import auto_config
from torchrl_ratslam.ratslam.io import save_ratslam
from torchrl_ratslam.transforms.env_specs import (
    action_count,
    check_layout,
    declared_layout,
    env_preset,
    infer_layout,
    to_frames,
)
from torchrl_ratslam.transforms.topology_graph import MaxNodesExceeded, TopologyGraph

__all__ = ["MaxNodesExceeded", "RatSLAMTransform"]

_OUT = ("node", "num_nodes", "known_action_mask", "possible_action_mask", "action_mask", "node_pose")
_PIXEL_DTYPES = (torch.uint8, torch.float32, torch.float64)
_FLOAT_PIXEL_SLACK = 1e-6  # float images may exceed [0, 1] by this much (RatSLAM.step's tolerance)


class _StepInputs(NamedTuple):
    """One step's inputs, all checked, streams flattened: what :meth:`RatSLAMTransform._inputs` returns."""

    frames: torch.Tensor  # (B, F, H, W[, 3]) uint8 or float in [0, 1]
    odo: torch.Tensor | None  # (B, F, 2) float64 (vtrans m/s, vrot rad/s), finite
    dt: torch.Tensor | None  # (B, F) float64 seconds, finite, >= 0
    ranges: torch.Tensor | None  # (B, A), no NaN, >= 0 (inf: nothing in range)
    env_mask: torch.Tensor | None  # (B, A) bool


class RatSLAMTransform(Transform):
    """Run RatSLAM inside a TorchRL env and expose topology-node states and action masks.

    Args:
        config: a :class:`~torchrl_ratslam.ratslam.RatSLAMConfig`, a preset name, or ``"auto"`` (the
            default): the preset the env recommends for its images (the maze envs of this package:
            ``"maze"``), else :func:`~torchrl_ratslam.ratslam.auto_config.auto_config` sized from the
            env's first frame (templates, crops) and the kind of odometry.
        max_nodes: node capacity (size of the one-hot ``observation``). Exceeding it raises
            :class:`~torchrl_ratslam.transforms.MaxNodesExceeded` unless ``grow=True``.
        grow: let the graph grow past ``max_nodes`` (incompatible with ``one_hot``, whose spec is fixed).
        one_hot: also write a float one-hot ``observation`` of size ``max_nodes``.
        pixels_key: image key: ``(..., H, W)``, ``(..., H, W, 3)``, ``(..., F, H, W)`` or
            ``(..., F, H, W, 3)``, uint8 (0..255) or float32 / float64 in [0, 1] (other dtypes, float16
            included, are refused).
        odometry_key, dt_key: optional ``(..., F, 2)`` (vtrans m/s, vrot rad/s) and ``(..., F)`` seconds
            (or one ``dt`` for all frames: ``(..., 1)``, ``(...)`` or a scalar; ``dt >= 0``, as
            :meth:`RatSLAM.step <torchrl_ratslam.ratslam.RatSLAM.step>` accepts). Missing odometry:
            RatSLAM's visual odometry (every frame is then matched, see ``view_frames``).
        ranges_key: optional ``(..., A)`` distances in the action directions, ``>= 0``; ``inf`` means
            nothing in range. Missing: every action not yet taken counts as possible.
        action_key: the env's action: categorical ``(...)`` or ``(..., 1)`` indices in ``[0, A)``
            (integers, or floats holding whole numbers) or one-hot ``(..., A)`` with exactly one 1.
        env_mask_key: an env-provided bool action mask ``(..., A)`` with this key is intersected with ours.
        num_actions: A, an integer >= 1; default: read from the env's action spec (``Categorical(n)`` or
            ``OneHot(n)``; an explicit value must agree with it), 4 without one. Continuous action specs are
            refused: put torchrl's ``ActionDiscretizer`` in front of this transform.
        pixel_layout: the image axes after the batch, one of ``"HW"``, ``"HWC"``, ``"CHW"``, ``"FHW"``,
            ``"FHWC"``, ``"FCHW"`` (F frames, C = 1, 3 or 4 channels; alpha is dropped). Default: a
            ``ToTensorImage`` on the pixels means channels first, else what the env declares
            (``pixel_layouts``), else the shape; a shape such as ``(3, H, W)`` (RGB channels first, or 3
            grey frames?) then raises ``ValueError`` asking for it.
        action_odometry: for envs without odometry whose actions are known moves, ``{action: (metres
            forward, radians counter-clockwise)}`` (actions not listed do not move), e.g. MiniGrid's
            ``{0: (0, pi/2), 1: (0, -pi/2), 2: (1, 0)}``. Each step path-integrates its action's move as one
            odometry-only frame, then matches the view where the move ended. A move the world blocked (into
            a wall) is corrected by the views, as RatSLAM corrects odometry. Cannot be combined with the
            env's own odometry.
        action_frame: ``"egocentric"`` (the table's second number is a turn) or ``"allocentric"`` (it is the
            map heading the move goes in: the agent turns from its current heading to it, then moves; for
            worlds whose actions are compass moves, e.g. FrozenLake's ``{0: (1, pi), 1: (1, -pi/2),
            2: (1, 0), 3: (1, pi/2)}``). The turn starts from the map's belief of the robot's facing, so
            it needs no state of its own and follows the map through resets and loop closures.
        min_range: a direction is possible when its range exceeds this (thesis ``min_d``).
        min_move: with odometry, a step whose frames travel more than this (metres) counts as a move even
            if the node did not change; without odometry a move is a change of node.
        view_frames: ``"last"`` matches only the last frame of each step against the templates (the motion
            frames are path-integrated as odometry-only frames, so one maze cell gives one view) or
            ``"all"`` (every frame is a full RatSLAM step).
        clear_on_reset: forget the map at every reset (default: the map persists across resets; a reset is
            a teleport, no link is made across it and RatSLAM re-localises by view matching).
        frozen: localise only; the map never grows.
        device, dtype: of the RatSLAM state (dtype float32 or float64).
        initial_map: a map file written by :meth:`save` (a training run's ``map.safetensors``): the run
            starts from that map and topology graph instead of an empty one, and the first reset, a
            teleport, re-localises each stream on it by view matching. A file of one stream serves every
            stream (each simulation starts from the same map); a file of ``B`` streams continues them one
            to one. The file is read and checked in the constructor (``ValueError`` naming
            ``initial_map``: missing, damaged, no topology graph, another RatSLAM config than
            ``config``; ``config="auto"`` takes the map's).

    Every input of a step (all F frames of the pixels, odometry and ``dt``, the ranges, the env mask
    and the action) is checked before any state changes: a bad value raises ``ValueError`` (wrong
    Python types in the constructor: ``TypeError``) naming the key and what was expected, and the
    transform is left exactly as it was, so the next good step gives what it would have given without
    the refused one. A step that would take the map past ``max_nodes`` (``grow=False``) raises
    :class:`~torchrl_ratslam.transforms.MaxNodesExceeded` and leaves the map as it was too.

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
        config: RatSLAMConfig | str = "auto",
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
        num_actions: int | None = None,
        pixel_layout: str | None = None,
        action_odometry: Mapping[int, Sequence[float]] | None = None,
        action_frame: str = "egocentric",
        min_range: float = 0.5,
        min_move: float = 0.25,
        view_frames: str = "last",
        clear_on_reset: bool = False,
        frozen: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        initial_map: str | Path | None = None,
    ) -> None:
        if isinstance(config, str) and config != "auto":
            config = RatSLAMConfig.from_preset(config)
        if not isinstance(config, RatSLAMConfig) and config != "auto":
            raise ValueError(
                f"RatSLAMTransform: config must be a RatSLAMConfig, 'auto' or a preset name, got {config!r}"
            )
        max_nodes = _int_arg("max_nodes", max_nodes, 1)
        if num_actions is not None:
            num_actions = _int_arg("num_actions", num_actions, 1)
        pixel_layout = check_layout(pixel_layout)
        motion = None if action_odometry is None else _motion_table(action_odometry, num_actions)
        if action_frame not in ("egocentric", "allocentric"):
            raise ValueError(
                f"RatSLAMTransform: action_frame={action_frame!r}, expected 'egocentric' or 'allocentric'"
            )
        flags = {"grow": grow, "one_hot": one_hot, "clear_on_reset": clear_on_reset, "frozen": frozen}
        grow, one_hot, clear_on_reset, frozen = (_bool_arg(k, v) for k, v in flags.items())
        keys = dict(
            pixels_key=pixels_key, odometry_key=odometry_key, dt_key=dt_key, ranges_key=ranges_key,
            action_key=action_key, env_mask_key=env_mask_key,
        )  # fmt: skip
        for name, key in keys.items():
            _key_arg(name, key)
        min_range, min_move = _distance_arg("min_range", min_range), _distance_arg("min_move", min_move)
        if grow and one_hot:
            raise ValueError(
                "RatSLAMTransform: grow=True cannot be combined with one_hot=True (fixed spec size)"
            )
        if view_frames not in ("last", "all"):
            raise ValueError(f"RatSLAMTransform: view_frames={view_frames!r}, expected 'last' or 'all'")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"RatSLAMTransform: dtype={dtype}, expected torch.float32 or torch.float64")
        try:
            slam_device = torch.device(device) if device is not None else torch.device("cpu")
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"RatSLAMTransform: device={device!r} is not a torch device ({e})") from None
        out_keys = list(_OUT) + (["observation"] if one_hot else [])
        super().__init__(in_keys=[pixels_key], out_keys=out_keys)
        self.config = config
        self.max_nodes = int(max_nodes)
        self.grow = bool(grow)
        self.one_hot = bool(one_hot)
        self.pixels_key, self.odometry_key, self.dt_key = pixels_key, odometry_key, dt_key
        self.ranges_key, self.action_key, self.env_mask_key = ranges_key, action_key, env_mask_key
        self._num_actions_arg = num_actions  # None: read from the env's action spec
        self.num_actions = (
            num_actions if num_actions is not None else (max(motion) + 1 if motion is not None else 4)
        )  # until the env's action spec says
        self.pixel_layout = pixel_layout  # None: read from the env (spec, transforms, declaration)
        self._layout: str | None = pixel_layout
        self.action_odometry = motion  # {action: (metres, radians)}, or None
        self._motion: torch.Tensor | None = None  # action_odometry as (A, 2), built with the RatSLAM state
        self.action_frame = action_frame
        self._agent_action: torch.Tensor | None = None  # kept by _inv_call for the _step that follows
        self._auto = config == "auto"
        self._specs_read = False
        self.min_range, self.min_move = float(min_range), float(min_move)
        self.view_frames = view_frames
        self.clear_on_reset = bool(clear_on_reset)
        self.frozen = bool(frozen)
        self.slam_device = slam_device
        self.slam_dtype = dtype
        self.slam: RatSLAM | None = None
        self.graph: TopologyGraph | None = None
        self._bs: torch.Size | None = None
        self._node: torch.Tensor | None = None
        self._last: dict[str, torch.Tensor] = {}
        self._active_streams: torch.Tensor | None = None  # set_active_streams (None: every stream)
        self.initial_map = None if initial_map is None else Path(initial_map)
        self._initial = None if initial_map is None else self._read_initial_map(self.initial_map)

    def _read_initial_map(self, path: Path) -> tuple[RatSLAM, dict[str, torch.Tensor], dict[str, Any]]:
        """The map file ``initial_map`` (:meth:`save` of an earlier run), read and checked now so that a
        bad file fails before any work: a map without a topology graph, or made with another RatSLAM
        config than ``config``, raises ``ValueError`` naming ``initial_map``."""
        if not path.is_file():
            raise ValueError(f"RatSLAMTransform: initial_map={str(path)!r} does not exist")
        try:
            slam, extra, meta = RatSLAM.load_with_extra(path, device=self.slam_device)
        except ValueError as e:
            raise ValueError(f"RatSLAMTransform: initial_map={str(path)!r}: {e}") from None
        if meta.get("transform") != "RatSLAMTransform":
            raise ValueError(
                f"RatSLAMTransform: initial_map={str(path)!r} holds no topology graph: expected a file "
                "written by RatSLAMTransform.save (a training run's map.safetensors)"
            )
        if isinstance(self.config, RatSLAMConfig) and self.config != slam.config:
            diff = sorted(k for k, v in self.config.to_dict().items() if slam.config.to_dict()[k] != v)
            raise ValueError(
                f"RatSLAMTransform: initial_map={str(path)!r} was made with another RatSLAM config "
                f"(differs in {diff}); pass that config, or config='auto' to take the map's"
            )
        self.config = slam.config
        self._auto = False
        return slam, extra, meta

    def _start_from_initial_map(self, bs: torch.Size) -> None:
        """Continue from :attr:`initial_map`: its streams one to one when it has ``bs``'s stream count,
        or its one stream repeated for every stream (each simulation starts from the same map)."""
        from torchrl_ratslam.ratslam.merge import _as_session_map

        slam, extra, meta = self._initial
        n = int(np.prod(tuple(bs))) if len(bs) else 1
        source = f"initial_map {str(self.initial_map)!r}"
        if slam.num_streams not in (1, n):
            raise ValueError(
                f"RatSLAMTransform: {source} has {slam.num_streams} streams; expected 1 (repeated for every "
                f"stream) or {n} (one per stream)"
            )
        live = RatSLAM(slam.config, batch_size=tuple(bs), device=self.slam_device, dtype=self.slam_dtype)
        slam = _as_session_map(live, slam)
        if n > 1 and extra["extra.node"].shape[0] == 1:
            extra = {k: v.expand(n, *v.shape[1:]).clone() for k, v in extra.items()}
        self._bs = None
        self._restore(slam, extra, {**meta, "batch_size": list(bs)}, source)

    def set_active_streams(self, mask) -> None:
        """Step only the streams where ``mask`` (the env's batch shape, bool) is True; the others keep
        their map, node and masks exactly as they are until they are active again (``None``: every
        stream, the default). A training loop leaves its finished simulations out this way
        (:class:`~torchrl_ratslam.experiments.training.TrainingLoop`), so they cost no RatSLAM work.
        Resets are not affected. Not saved with the map (it is the caller's schedule).

        Example:
            >>> import torch
            >>> from torchrl.envs import TransformedEnv
            >>> from torchrl_ratslam.envs import BatchedMazeEnv
            >>> env = TransformedEnv(BatchedMazeEnv(batch_size=2, layout="blodgett", frames_per_step=2),
            ...                      RatSLAMTransform("maze"))
            >>> td = env.reset()
            >>> env.transform.set_active_streams(torch.tensor([True, False]))
            >>> td = env.step(td.set("action", torch.tensor([0, 0])))
            >>> env.transform.graph.num_nodes.tolist()   # stream 1 did not move on its map
            [2, 1]
        """
        if mask is None:
            self._active_streams = None
            return
        m = torch.as_tensor(mask)
        if m.dtype != torch.bool or (self._bs is not None and tuple(m.shape) != tuple(self._bs)):
            want = "the env's batch shape" if self._bs is None else tuple(self._bs)
            raise ValueError(f"set_active_streams: expected a bool mask of shape {want}, got {m.dtype} "
                             f"{tuple(m.shape)}")  # fmt: skip
        self._active_streams = m.reshape(-1).to(self.slam_device).clone()

    # ---------------------------------------------------------------------------------- setup
    def _parent_env(self):
        """The env up to this transform, or ``None`` when there is none (yet)."""
        try:
            return self.parent
        except (AttributeError, ValueError, RuntimeError):
            return None

    def _read_actions(self, action_spec=None) -> None:
        """The number of actions from the env's action spec (``action_spec`` or the parent's), once.

        A ``Categorical(n)`` or ``OneHot(n)`` spec gives ``n``: it must equal an explicit ``num_actions``
        and cover the ``action_odometry`` table. A continuous or other spec raises ``ValueError``."""
        if self._specs_read:
            return
        if action_spec is None:
            parent = self._parent_env()
            if parent is None:
                return
            action_spec = parent.full_action_spec
        spec = action_spec.get(self.action_key, None) if isinstance(action_spec, Composite) else action_spec
        n = action_count(spec, self.action_key)
        if n is None:
            self._specs_read = True
            return
        given = self._num_actions_arg
        if given is not None and given != n:
            raise ValueError(
                f"RatSLAMTransform: num_actions={given}, but the env's action spec {self.action_key!r} has "
                f"{n} actions; leave num_actions out to take it from the spec (num_actions)"
            )
        if self.action_odometry is not None and max(self.action_odometry) >= n:
            raise ValueError(
                f"RatSLAMTransform: action_odometry has action {max(self.action_odometry)}, but the env's "
                f"action spec {self.action_key!r} has {n} actions (indices 0..{n - 1}; action_odometry)"
            )
        self.num_actions = n
        self._specs_read = True  # only once every check passed: a refused env is refused again

    def _read_layout(self, shape: tuple[int, ...]) -> None:
        """The pixel layout for one stream's image ``shape``: ``pixel_layout``, else what the env's
        transforms or the env declare, else the shape (``ValueError`` when ambiguous)."""
        if self._layout is not None and self.pixel_layout is None and len(self._layout) != len(shape):
            self._layout = None  # read from another env than the one it was inferred on
        if self._layout is None or self.pixel_layout is not None:
            declared = self.pixel_layout or declared_layout(self._parent_env(), self.pixels_key, len(shape))
            self._layout = infer_layout(shape, self.pixels_key, declared)

    def _resolve_config(self, td: TensorDictBase, nb: int) -> None:
        """With ``config="auto"``: the preset the env recommends (``ratslam_preset``), else
        :func:`~torchrl_ratslam.ratslam.auto_config.auto_config` for the first frame's size and the kind of
        odometry (an ``action_odometry`` table, the env's, or visual); ``nb`` batch axes."""
        if not self._auto:
            return
        preset = env_preset(self._parent_env())
        if preset is not None:
            self.config = RatSLAMConfig.from_preset(preset)
            return
        px = td.get(self.pixels_key, None)
        if not isinstance(px, torch.Tensor):
            return  # _frames raises the missing-key error
        H, W = to_frames(px[(0,) * nb][None], 1, self._layout).shape[2:4]
        if self.action_odometry is not None:
            step = max(abs(m[0]) for m in self.action_odometry.values()) or 1.0
            self.config = auto_config(int(H), int(W), odometry="action", step_length=step)
        else:
            kind = "env" if td.get(self.odometry_key, None) is not None else "visual"
            self.config = auto_config(int(H), int(W), odometry=kind)

    def _ensure(self, batch_size: torch.Size, td: TensorDictBase | None = None) -> None:
        bs = torch.Size(batch_size)
        if self.slam is not None:
            if bs != self._bs:
                raise ValueError(
                    f"RatSLAMTransform: batch size changed from {tuple(self._bs)} to {tuple(bs)}"
                )
            return
        self._read_actions()
        if td is not None:
            px = td.get(self.pixels_key, None)
            if isinstance(px, torch.Tensor) and px.dim() >= len(bs):
                self._read_layout(tuple(px.shape[len(bs) :]))
            self._resolve_config(td, len(bs))
        if not isinstance(self.config, RatSLAMConfig):
            raise ValueError(
                "RatSLAMTransform: config='auto' needs the env's first frame to size the templates; the "
                f"reset output has no {self.pixels_key!r} tensor (pixels_key)"
            )
        if self._initial is not None:
            self._start_from_initial_map(bs)
            return
        self._bs = bs
        if self.action_odometry is not None:
            self._motion = _motion_tensor(self.action_odometry, self.num_actions, self.slam_device)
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
    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Reads the number of actions from the env's action spec (see :meth:`_read_actions`); the spec is
        returned as it is (not cloned: torchrl's ``MultiCategorical.clone`` loses ``remove_singleton``,
        which breaks the ``ActionDiscretizer`` in front of this transform)."""
        full = input_spec.get("full_action_spec", None)
        if full is not None and self.slam is None:
            self._read_actions(full)
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        dev = observation_spec.device
        if self.slam is None:
            self._read_actions()
            px = observation_spec.get(self.pixels_key, None)
            if px is not None and len(px.shape) >= len(shape):
                self._read_layout(tuple(px.shape[len(shape) :]))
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
    def _inputs(self, td: TensorDictBase) -> _StepInputs:
        """Every input of one step (all its frames), checked before anything is run: pixels, odometry and
        ``dt``, ranges and the env mask. Raises ``KeyError`` for missing pixels and ``ValueError`` naming
        the key otherwise; changes nothing."""
        frames = self._frames(td)
        odo, dt = self._odometry(td, self._odometry_frames(td, frames.shape[1]))
        if odo is not None and self._motion is not None:
            raise ValueError(
                f"{self.odometry_key}: the env gives odometry and action_odometry was given too; use one "
                "(drop action_odometry: the env's odometry is measured, the table is not; action_odometry)"
            )
        self._check_frame_size(frames, visual_odometry=odo is None)
        return _StepInputs(frames, odo, dt, self._ranges(td), self._env_mask(td))

    def _get(self, td: TensorDictBase, key, arg: str, required: bool = False) -> torch.Tensor | None:
        """The tensor under ``key`` (``None`` if absent and not ``required``)."""
        value = td.get(key, None)
        if value is None:
            if required:
                raise KeyError(f"RatSLAMTransform: the env output has no {key!r} key ({arg})")
            return None
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{key}: a {type(value).__name__}, expected a tensor ({arg})")
        return value

    def _frames(self, td: TensorDictBase) -> torch.Tensor:
        """Pixels as ``(B, F, H, W[, 3])``: dtype, shape and, for float images, finite values in [0, 1]
        in every frame."""
        key = self.pixels_key
        px = self._get(td, key, "pixels_key", required=True)
        if px.dtype not in _PIXEL_DTYPES:
            raise ValueError(
                f"{key}: dtype {px.dtype}, expected uint8 (0..255) or float32 / float64 (0..1) images "
                "(pixels_key)"
            )
        bs = tuple(self._bs)
        nb = len(bs)
        B = self.slam.num_streams
        layout = self._layout
        if layout is None and tuple(px.shape[:nb]) == bs:
            layout = infer_layout(tuple(px.shape[nb:]), key)
        frames = None
        if layout is not None and tuple(px.shape[:nb]) == bs and px.dim() - nb == len(layout):
            if "C" not in layout or px.shape[nb + layout.index("C")] in (1, 3, 4):
                frames = to_frames(px, nb, layout)
        if frames is None or frames.shape[1] < 1 or min(frames.shape[2:4]) < 1:
            dims = ", ".join(layout) if layout is not None else "H, W"
            raise ValueError(
                f"{key}: shape {tuple(px.shape)} for batch {bs}, expected (*{bs}, {dims}) (layout "
                f"{layout!r}; C = 1, 3 or 4 channels) with F, H, W >= 1 (pixels_key, pixel_layout)"
            )
        self._layout = layout
        if frames.dtype.is_floating_point:
            lo, hi = _bounds(frames)  # NaN propagates: one pass decides, the search runs on failure only
            if not (math.isfinite(lo) and math.isfinite(hi)):
                ok = torch.isfinite(frames).reshape(B, frames.shape[1], -1).all(dim=2)
                b, f = _first_false(ok)
                raise ValueError(
                    f"{key}: frame {f} of stream {b} contains NaN or inf, expected finite values in [0, 1] "
                    "(pixels_key)"
                )
            if lo < -_FLOAT_PIXEL_SLACK or hi > 1 + _FLOAT_PIXEL_SLACK:
                raise ValueError(
                    f"{key}: float images must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}] "
                    "(pass uint8 for 0..255 images; pixels_key)"
                )
        return frames

    def _check_frame_size(self, frames: torch.Tensor, visual_odometry: bool) -> None:
        """The frame size RatSLAM will check on its first frame (template and, without odometry, visual
        odometry crops) or the size of the frames it has seen, checked here for the whole step."""
        key, slam = self.pixels_key, self.slam
        frame_shape = tuple(frames.shape[2:])
        if slam.image_shape is not None:
            if frame_shape != tuple(slam.image_shape):
                raise ValueError(
                    f"{key}: frame shape {frame_shape} differs from the map's {tuple(slam.image_shape)} "
                    "(pixels_key)"
                )
            return
        H, W = frame_shape[0], frame_shape[1]
        try:
            slam.local_view.check_image_size(H, W)
            if visual_odometry:
                slam.visual_odometry.check_image_size(H, W)
        except ValueError as e:
            raise ValueError(f"{key}: {e} (pixels_key)") from None

    def _numbers(self, td: TensorDictBase, key, arg: str) -> torch.Tensor | None:
        """A real-valued tensor under ``key`` (no bool or complex dtype), or ``None`` if absent."""
        t = self._get(td, key, arg)
        if t is not None and (t.dtype == torch.bool or t.dtype.is_complex):
            raise ValueError(f"{key}: dtype {t.dtype}, expected real numbers ({arg})")
        return t

    def _odometry_frames(self, td: TensorDictBase, F: int) -> int:
        """The frames the step's odometry covers: ``F`` (the pixels' frames), or, with
        ``view_frames="last"`` and a single frame of pixels, the odometry's own frame count ``K``: an env
        that renders only the last frame of a move (``MazeConfig.render_frames="last"``) still reports
        its ``K`` motion frames, which are path-integrated before the view."""
        odo = td.get(self.odometry_key, None)
        nb = len(self._bs)
        if F == 1 and self.view_frames == "last" and isinstance(odo, torch.Tensor) and odo.dim() == nb + 2:
            if tuple(odo.shape[:nb]) == tuple(self._bs) and odo.shape[-1] == 2 and odo.shape[nb] >= 1:
                return int(odo.shape[nb])
        return F

    def _odometry(self, td: TensorDictBase, F: int) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(odometry (B, F, 2), dt (B, F))`` float64, finite, ``dt >= 0``; or ``(None, None)``."""
        key = self.odometry_key
        odo = self._numbers(td, key, "odometry_key")
        if odo is None:
            return None, None
        bs = tuple(self._bs)
        B = self.slam.num_streams
        if tuple(odo.shape) != bs + (F, 2) and not (F == 1 and tuple(odo.shape) == bs + (2,)):
            raise ValueError(
                f"{key}: shape {tuple(odo.shape)}, expected (*{bs}, {F}, 2) (vtrans m/s, vrot rad/s for "
                f"each of the {F} frames; odometry_key)"
            )
        odo = odo.to(self.slam_device, torch.float64).reshape(B, F, 2)
        lo, hi = _bounds(odo)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            b, f = _first_false(torch.isfinite(odo).all(dim=2))
            raise ValueError(
                f"{key}: frame {f} of stream {b} is {odo[b, f].tolist()}, expected finite numbers "
                "(odometry_key)"
            )
        return odo, self._dt(td, F)

    def _dt(self, td: TensorDictBase, F: int) -> torch.Tensor:
        """``dt (B, F)`` float64 seconds (default ``1 / camera_hz``), finite and ``>= 0`` (RatSLAM's rule:
        a zero time step is an instant, a negative one an error)."""
        key = self.dt_key
        B = self.slam.num_streams
        d = self._numbers(td, key, "dt_key")
        if d is None:
            hz = self.config.camera_hz
            return torch.full((B, F), 1.0 / hz, dtype=torch.float64, device=self.slam_device)
        bs = tuple(self._bs)
        shape = tuple(d.shape)
        d = d.to(self.slam_device, torch.float64)
        if shape == bs + (F,):
            d = d.reshape(B, F)
        elif shape in (bs + (1,), bs, ()):
            d = d.reshape(-1, 1).expand(B, F) if shape else d.expand(B, F)
        else:
            raise ValueError(
                f"{key}: shape {shape}, expected (*{bs}, {F}), (*{bs}, 1), {bs} or a scalar (seconds; dt_key)"
            )
        lo, hi = _bounds(d)
        if not (lo >= 0 and hi < math.inf):  # NaN fails both
            b, f = _first_false(torch.isfinite(d) & (d >= 0))
            raise ValueError(
                f"{key}: frame {f} of stream {b} has dt = {float(d[b, f])}, expected a finite time step "
                ">= 0 seconds (dt_key)"
            )
        return d

    def _ranges(self, td: TensorDictBase) -> torch.Tensor | None:
        """Ranges ``(B, A)``: no NaN, none negative (``inf``: nothing in range in that direction)."""
        key = self.ranges_key
        r = self._numbers(td, key, "ranges_key")
        if r is None:
            return None
        bs, A = tuple(self._bs), self.num_actions
        if tuple(r.shape) != bs + (A,):
            raise ValueError(
                f"{key}: shape {tuple(r.shape)}, expected (*{bs}, {A}): one distance per action (ranges_key)"
            )
        r = r.to(self.slam_device).reshape(self.slam.num_streams, A)
        if not _bounds(r)[0] >= 0:  # NaN fails too
            b, a = _first_false(r >= 0)
            raise ValueError(
                f"{key}: stream {b}, action {a} has range {float(r[b, a])}, expected a distance >= 0 "
                "(inf: nothing in range; ranges_key)"
            )
        return r

    def _env_mask(self, td: TensorDictBase) -> torch.Tensor | None:
        """The env's own action mask ``(B, A)`` bool, or ``None`` when it provides none."""
        key = self.env_mask_key
        m = self._get(td, key, "env_mask_key")
        if m is None:
            return None
        bs, A = tuple(self._bs), self.num_actions
        if m.dtype != torch.bool:
            raise ValueError(f"{key}: dtype {m.dtype}, expected a bool action mask (env_mask_key)")
        if tuple(m.shape) != bs + (A,):
            raise ValueError(f"{key}: shape {tuple(m.shape)}, expected (*{bs}, {A}) (env_mask_key)")
        return m.to(self.slam_device).reshape(self.slam.num_streams, A)

    def _actions(self, td: TensorDictBase) -> torch.Tensor:
        """The step's action as ``(B,)`` indices in ``[0, A)``: categorical ``(*batch)`` or
        ``(*batch, 1)`` (integers, or floats holding whole numbers) or one-hot ``(*batch, A)`` (bool or
        numbers, exactly one 1 and otherwise 0 per stream; with ``A == 1`` a ``(*batch, 1)`` action is
        read as one-hot)."""
        key = self.action_key
        if key not in td.keys(include_nested=True):
            raise KeyError(f"RatSLAMTransform: no {key!r} in the step input (action_key)")
        a = self._get(td, key, "action_key")
        if a.dtype.is_complex:
            raise ValueError(f"{key}: dtype {a.dtype}, expected integer indices or a one-hot (action_key)")
        bs, A, B = tuple(self._bs), self.num_actions, self.slam.num_streams
        shape = tuple(a.shape)
        a = a.to(self.slam_device)
        if shape == bs + (A,):
            return _one_hot_index(a.reshape(B, A), key)
        if shape not in (bs, bs + (1,)):
            raise ValueError(
                f"{key}: shape {shape}, expected {bs} or (*{bs}, 1) action indices in [0, {A}) or a "
                f"(*{bs}, {A}) one-hot (action_key)"
            )
        a = a.reshape(B)
        if a.dtype == torch.bool:
            raise ValueError(
                f"{key}: dtype torch.bool, expected integer action indices in [0, {A}) (action_key)"
            )
        if a.dtype.is_floating_point and not bool((a == torch.round(a)).all()):  # NaN fails, inf passes
            b = int((a != torch.round(a)).nonzero()[0, 0])
            raise ValueError(
                f"{key}: stream {b} has action {float(a[b])}, expected a whole number in [0, {A}) "
                "(action_key)"
            )
        lo, hi = _bounds(a)
        if not (lo >= 0 and hi < A):
            b = int(((a < 0) | (a >= A)).nonzero()[0, 0])
            raise ValueError(
                f"{key}: stream {b} has action {a[b].item()}, expected an index in [0, {A}) (num_actions "
                f"= {A}; action_key)"
            )
        return a.long()

    # ---------------------------------------------------------------------------------- core
    def _run(self, frames: torch.Tensor, odo, dt, active: torch.Tensor, teleported: bool, motion=None):
        """Feed every frame of this step to RatSLAM; returns the last frame's (flat) output and the
        distance travelled ``(B,)``. With odometry and ``view_frames="last"`` the motion frames go to
        :meth:`~torchrl_ratslam.ratslam.RatSLAM.step_odometry` in one call, then the last frame is a full
        step; otherwise every frame is a :meth:`~torchrl_ratslam.ratslam.RatSLAM.step`.

        ``motion (B, 2)`` (the ``action_odometry`` of the step's actions: metres, radians) is
        path-integrated first as one odometry-only frame, then the view (the last frame, or every frame
        with ``view_frames="all"``) is a full step without motion: the image shows the pose after the
        move, so it must be matched, and its energy injected, where the move ended."""
        slam = self.slam
        F = frames.shape[1]
        bs = tuple(self._bs)
        act = active.reshape(bs)
        if motion is not None:
            B = slam.num_streams
            zero = torch.zeros(B, dtype=torch.float64, device=self.slam_device)
            one = torch.ones(B, dtype=torch.float64, device=self.slam_device)
            if not teleported and bool((motion != 0).any()):
                vt, vr = motion[:, 0].reshape(*bs, 1), motion[:, 1].reshape(*bs, 1)
                slam.step_odometry(vt, vr, one.reshape(*bs, 1), active=act)
            views = range(F) if self.view_frames == "all" else [F - 1]
            out = None
            for f in views:
                out = slam.step_flat(
                    frames[:, f].reshape(*bs, *frames.shape[2:]), zero.reshape(bs), zero.reshape(bs),
                    one.reshape(bs), frozen=self.frozen, active=act,
                )  # fmt: skip
            return out, zero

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
        F = vt.shape[1]  # the odometry's frames (the pixels may hold only the last one)
        if F > 1:
            slam.step_odometry(
                vt[:, :-1].reshape(*bs, F - 1),
                vr[:, :-1].reshape(*bs, F - 1),
                dt[:, :-1].reshape(*bs, F - 1),
                active=act,
            )
        return full_step(frames.shape[1] - 1, vt[:, -1], vr[:, -1], dt[:, -1]), dist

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

    def _update(
        self, td: TensorDictBase, active: torch.Tensor, action: torch.Tensor | None
    ) -> TensorDictBase:
        """Check every input of ``td`` (:meth:`_inputs`), then run the step (:meth:`_advance`)."""
        return self._advance(td, self._inputs(td), active, action)

    def _advance(
        self,
        td: TensorDictBase,
        inputs: _StepInputs,
        active: torch.Tensor,
        action: torch.Tensor | None,
        prepare=None,
    ) -> TensorDictBase:
        """Run one checked step (``action`` None: a reset; ``prepare``: the reset's clear / teleport) and
        write its outputs into ``td``.

        A fixed-size graph refuses a map that outgrows it (:class:`MaxNodesExceeded`) only after RatSLAM
        has stepped; so when the step could create more experiences than the graph has room for
        (:meth:`_may_overflow`), the state is snapshot first and put back on that error: the refused step
        leaves no trace. Other steps pay nothing for this."""
        snapshot = self._snapshot() if self._may_overflow(inputs) else None
        try:
            if prepare is not None:
                prepare()
            motion = self._step_motion(action, active)
            out, dist = self._run(inputs.frames, inputs.odo, inputs.dt, active, action is None, motion)
            n_exps = self.slam.experience_map.num_exps
            self.graph.check_capacity(n_exps)
        except BaseException:
            if snapshot is not None:
                self._roll_back(snapshot)
            raise
        # ---- the step is accepted: from here on nothing can fail
        self.graph.ensure_nodes(n_exps)
        prev = self._node if action is not None else torch.where(active, -1, self._node)
        node = torch.where(active, out["exp_id"], prev)
        if action is not None:
            moved = node != prev
            if inputs.odo is not None:
                moved = moved | (dist > self.min_move)
            self.graph.record(prev, action, node, moved, mask=active)
        self._node = node
        new = self._outputs(node, out["pose"], inputs.ranges, inputs.env_mask)
        if self._last:
            new = {
                k: torch.where(active.reshape(-1, *([1] * (v.dim() - 1))), v, self._last[k])
                for k, v in new.items()
            }
        self._last = {k: v.clone() for k, v in new.items()}
        return self._write(td, new)

    def _step_motion(self, action: torch.Tensor | None, active: torch.Tensor) -> torch.Tensor | None:
        """The ``action_odometry`` move of each stream ``(B, 2)`` (metres, radians turned); ``None`` without
        a table. An allocentric entry ``(metres, heading)`` turns from the map's belief of the robot's
        facing (the experience map's ``accum_facing``, less its starting ``exp_initial_em_deg``) to
        ``heading``, then moves: after a reset, where the map re-localises on a known view, the turn starts
        from the facing stored with that view. A reset (``action`` None) does not move."""
        if self._motion is None:
            return None
        B = self.slam.num_streams
        if action is None:
            return torch.zeros(B, 2, dtype=torch.float64, device=self.slam_device)
        m = self._motion[action]
        if self.action_frame == "egocentric":
            return m
        em = self.slam.experience_map
        facing = em.accum_facing.to(torch.float64) - math.radians(self.slam.config.exp_initial_em_deg)
        turn = torch.remainder(m[:, 1] - facing + math.pi, 2 * math.pi) - math.pi
        return torch.stack([m[:, 0], torch.where(active, turn, torch.zeros_like(turn))], dim=1)

    def _may_overflow(self, inputs: _StepInputs) -> bool:
        """This step could create more experiences than the fixed graph has room for: at most one per
        full RatSLAM step, i.e. per frame (without odometry or with ``view_frames="all"``) or one (the
        last frame); none when frozen or when the graph may grow."""
        if self.grow or self.frozen:
            return False
        full = inputs.frames.shape[1] if inputs.odo is None or self.view_frames == "all" else 1
        return int(self.slam.experience_map.num_exps.max()) + full > self.graph.capacity

    def _snapshot(self) -> tuple:
        """Independent copies of every state container of RatSLAM and the graph (what a step changes)."""
        slam = self.slam
        states = {k: st.clone() for k, st in slam._states().items()}
        return states, slam.image_shape, slam.pose_cells._centre_stale, self.graph.state.clone()

    def _roll_back(self, snapshot: tuple) -> None:
        """Put back a :meth:`_snapshot`."""
        states, image_shape, stale, graph_state = snapshot
        slam = self.slam
        for k, module in slam._modules().items():
            module.state = states[k]
        slam.state = states["slam"]
        slam.image_shape = image_shape
        slam.pose_cells._centre_stale = stale
        self.graph.state = graph_state

    # ---------------------------------------------------------------------------------- hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        first = self.slam is None
        if first:
            config, layout = self.config, self._layout
        try:
            self._ensure(tensordict_reset.batch_size, tensordict_reset)
        except BaseException:
            if first:
                self.slam = self.graph = self._bs = self._node = None
                self.config, self._layout = config, layout
            raise
        B = self.slam.num_streams
        try:
            mask = None
            if tensordict is not None and "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(B, -1).any(-1).to(self.slam_device)
            if mask is None:
                mask = torch.ones(B, dtype=torch.bool, device=self.slam_device)
            if not bool(mask.any()):
                return self._write(tensordict_reset, self._last) if self._last else tensordict_reset
            inputs = self._inputs(tensordict_reset)
        except BaseException:
            if first:  # refused before anything ran: back to a transform that was never reset
                self.slam = self.graph = self._bs = self._node = None
                self.config, self._layout = config, layout
            raise
        bs = tuple(self._bs)

        def prepare() -> None:
            if self.clear_on_reset:
                self.slam.clear(mask.reshape(bs))
                self.graph.clear(mask)
            else:
                self.slam.teleport(mask.reshape(bs))

        return self._advance(tensordict_reset, inputs, mask, None, prepare)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.slam is None:
            raise RuntimeError("RatSLAMTransform: step before reset; call env.reset() first")
        agent_action, self._agent_action = self._agent_action, None
        if agent_action is not None:  # the action as the agent chose it (see _inv_call)
            tensordict = tensordict.empty().set(self.action_key, agent_action)
        action = self._actions(tensordict)
        active = self._active_streams
        if active is None:
            active = torch.ones(self.slam.num_streams, dtype=torch.bool, device=self.slam_device)
        return self._update(next_tensordict, active, action)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Keeps the agent's action before the transforms in front of this one map it for the env (e.g.
        torchrl's ``ActionDiscretizer``, which turns the action index into a torque in place): nodes and
        masks are indexed by the agent's actions."""
        action = tensordict.get(self.action_key, None)
        self._agent_action = action.clone() if isinstance(action, torch.Tensor) else None
        return tensordict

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
        batch size, graph, current nodes, that every node is an experience of the map, last masks),
        then replace the state; ``source`` names the file or checkpoint in errors. Nothing changes when
        a check fails."""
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
        _check_nodes_in_map(slam, graph, node, source)
        if self.action_odometry is not None:
            self._motion = _motion_tensor(self.action_odometry, self.num_actions, self.slam_device)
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


def _check_nodes_in_map(slam: RatSLAM, graph: TopologyGraph, node: torch.Tensor, source: str) -> None:
    """``ValueError`` unless every node of a restored graph is an experience of the restored map (per
    stream at most ``num_exps`` nodes) and the current node ``node (B,)`` is -1 or one of the nodes."""
    n_exps = slam.experience_map.num_exps.to(graph.device)
    nodes = graph.num_nodes
    over = nodes > n_exps
    if bool(over.any()):
        b = int(over.nonzero()[0, 0])
        raise ValueError(
            f"{source}: 'extra.graph.num_nodes' = {int(nodes[b])} in stream {b}, but the map has "
            f"{int(n_exps[b])} experiences there: expected at most one node per experience (a node "
            "outside the map)"
        )
    if node.dtype == torch.bool or node.dtype.is_floating_point or node.dtype.is_complex:
        raise ValueError(f"{source}: 'extra.node' has dtype {node.dtype}, expected integer node ids")
    node = node.to(graph.device).long()
    bad = (node < -1) | (node >= nodes)
    if bool(bad.any()):
        b = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"{source}: 'extra.node' = {int(node[b])} in stream {b}, expected -1 (none) or one of the "
            f"stream's {int(nodes[b])} nodes"
        )


# ---------------------------------------------------------------------------------- argument checks
def _motion_table(table: Any, num_actions: int | None) -> dict[int, tuple[float, float]]:
    """``action_odometry`` as ``{action: (metres forward, radians counter-clockwise)}``: integer actions
    ``>= 0`` (below ``num_actions`` when given), each a pair of finite numbers."""
    if not isinstance(table, Mapping) or not table:
        raise TypeError(
            f"RatSLAMTransform: action_odometry={table!r}, expected a non-empty dict "
            "{action: (metres, radians)}"
        )
    out = {}
    for a, m in table.items():
        if isinstance(a, bool | np.bool_) or not isinstance(a, numbers.Integral) or a < 0:
            raise ValueError(f"RatSLAMTransform: action_odometry key {a!r}, expected an action index >= 0")
        if num_actions is not None and a >= num_actions:
            raise ValueError(
                f"RatSLAMTransform: action_odometry key {a}, expected an action index below "
                f"num_actions={num_actions}"
            )
        ok = isinstance(m, Sequence) and not isinstance(m, str) and len(m) == 2
        ok = ok and all(_finite_real(v) for v in m)
        if not ok:
            raise ValueError(
                f"RatSLAMTransform: action_odometry[{a}] = {m!r}, expected (metres forward, radians "
                "counter-clockwise): two finite numbers"
            )
        out[int(a)] = (float(m[0]), float(m[1]))
    return out


def _finite_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) and math.isfinite(v)


def _motion_tensor(table: dict[int, tuple[float, float]], num_actions: int, device) -> torch.Tensor:
    """``(num_actions, 2)`` float64 motion per action (actions not in the table do not move)."""
    t = torch.zeros(num_actions, 2, dtype=torch.float64, device=device)
    for a, m in table.items():
        t[a] = torch.tensor(m, dtype=torch.float64)
    return t


def _int_arg(name: str, value: Any, lo: int) -> int:
    """A constructor integer (Python or numpy, not bool) ``>= lo``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise TypeError(f"RatSLAMTransform: {name}={value!r}, expected an integer >= {lo}")
    if int(value) < lo:
        raise ValueError(f"RatSLAMTransform: {name}={value!r}, expected an integer >= {lo}")
    return int(value)


def _bool_arg(name: str, value: Any) -> bool:
    """A constructor flag: ``True`` or ``False`` (numpy bools too)."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"RatSLAMTransform: {name}={value!r}, expected True or False")
    return bool(value)


def _key_arg(name: str, value: Any) -> None:
    """A tensordict key: a non-empty string or a tuple of them (a nested key)."""
    parts = value if isinstance(value, tuple) else (value,)
    if not parts or not all(isinstance(p, str) and p for p in parts):
        raise TypeError(
            f"RatSLAMTransform: {name}={value!r}, expected a non-empty string or a tuple of them (nested key)"
        )


def _distance_arg(name: str, value: Any) -> float:
    """A constructor distance in metres: a finite real number ``>= 0``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(f"RatSLAMTransform: {name}={value!r}, expected a number >= 0 (metres)")
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"RatSLAMTransform: {name}={value!r}, expected a finite number >= 0 (metres)")
    return float(value)


# ---------------------------------------------------------------------------------- input checks
def _bounds(t: torch.Tensor) -> tuple[float, float]:
    """``(min, max)`` of a non-empty tensor in one pass (NaN if it holds a NaN: the checks test these
    two numbers and look for the offending entry only when they fail)."""
    lo, hi = torch.aminmax(t)
    return lo.item(), hi.item()


def _first_false(ok: torch.Tensor) -> tuple[int, int]:
    """``(row, column)`` of the first False of a 2-D bool tensor (for error messages)."""
    i, j = (~ok).nonzero()[0].tolist()
    return int(i), int(j)


def _one_hot_index(a: torch.Tensor, key) -> torch.Tensor:
    """The index of the single 1 in each row of a one-hot ``a (B, A)`` (bool or numbers); ``ValueError``
    naming ``key`` for entries other than 0 / 1 or a row without exactly one 1."""
    A = a.shape[1]
    if a.dtype == torch.bool:
        ones = a
    else:
        binary = (a == 0) | (a == 1)
        if not bool(binary.all()):
            b, i = _first_false(binary)
            raise ValueError(
                f"{key}: one-hot action of stream {b} has entry {a[b, i].item()} at {i}, expected 0 or 1 "
                f"(a ({A},) one-hot or an index in [0, {A}); action_key)"
            )
        ones = a == 1
    count = ones.sum(dim=1)
    if not bool((count == 1).all()):
        b = int((count != 1).nonzero()[0, 0])
        raise ValueError(
            f"{key}: one-hot action of stream {b} has {int(count[b])} ones, expected exactly one "
            f"(a ({A},) one-hot or an index in [0, {A}); action_key)"
        )
    return ones.to(torch.int64).argmax(dim=1)
