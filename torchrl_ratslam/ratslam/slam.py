"""RatSLAM: one synchronous, deterministic step per frame for B independent streams.

Per frame (README, "RatSLAM core"): visual odometry (when no odometry is given) -> local view cells
(match / new template) -> pose cells (view injection, attractor dynamics, path integration, packet
centre) -> experience map (odometry, create / link / jump, relaxation). OpenRatSLAM runs these as
asynchronous ROS nodes, so its maps depend on playback speed; here they do not.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
    >>> slam = RatSLAM(RatSLAMConfig.from_preset("irat"), batch_size=(2,))
    >>> frames = torch.randint(0, 256, (2, 240, 320), dtype=torch.uint8)
    >>> out = slam.step(frames, vtrans=0.1, vrot=0.0, dt=0.1)
    >>> out["exp_id"].tolist(), out["new_template"].tolist()
    ([0, 0], [True, True])
    >>> out["pose"].shape
    torch.Size([2, 3])
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_ratslam.backends import resolve_backend
from torchrl_ratslam.ratslam.config import PER_STREAM_KEYS, RatSLAMConfig, check_stream_params
from torchrl_ratslam.ratslam.experience_map import ExperienceMap
from torchrl_ratslam.ratslam.io import read_map_file, save_ratslam
from torchrl_ratslam.ratslam.local_view import LocalViewCells
from torchrl_ratslam.ratslam.pose_cells import PoseCellNetwork
from torchrl_ratslam.ratslam.visual_odometry import VisualOdometry
from torchrl_ratslam.state import Field, Ref, StateSpec, check_refs, state_fields

__all__ = ["REFS", "RatSLAM", "STATE_SPEC"]

#: RatSLAM's own per-stream state (its modules declare theirs); saved as ``slam.<field>``.
STATE_SPEC = StateSpec(
    "RatSLAM",
    {
        "frame": Field(("B",), "int64", minimum=0, doc="frames processed per stream"),
        "relocalise": Field(
            ("B",), "bool", doc="teleported: the next recognised view re-localises the pose-cell packet"
        ),
    },
)

#: Ids and counts of one module that refer to another module's slots (each module's own ids are checked
#: by its ``STATE_SPEC``): checked by :meth:`RatSLAM.load_state_dict` before anything is installed.
REFS = (
    Ref("experience_map.exp_vt", "local_view.num_templates"),
    Ref("experience_map.prev_vt", "local_view.num_templates"),
    Ref("pose_cells.num_vt", "local_view.num_templates", same=True),  # one association per template
)

_FLOAT_IMAGE_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


@state_fields(STATE_SPEC)
class RatSLAM:
    """Batched RatSLAM (local view cells, pose cells, experience map, visual odometry).

    Args:
        config: a :class:`RatSLAMConfig` (or a preset name).
        batch_size: ``()`` for one stream, ``B`` or ``(B,)`` (any shape; streams are flattened inside).
        device: torch device of all state (CPU or CUDA, same code).
        dtype: float32 (default) or float64 (for comparisons with the C++ reference).
        pose_cell_method: ``"auto"`` (sub-torus updates around the packet on large grids) or ``"full"``.
        backend: ``"auto"`` (compiled numba kernels for the pose cells and the relaxation on the CPU,
            tensor operations elsewhere), ``"numba"`` or ``"torch"``
            (:mod:`~torchrl_ratslam.ratslam.cpu_kernels`; same results up to float rounding). The
            attribute :attr:`backend` holds the resolved choice, ``"numba"`` or ``"torch"``; map files
            record it and :meth:`load` continues with it.
        stream_params: optional ``{key: values}`` giving each stream its own value of a parameter of
            :data:`~torchrl_ratslam.ratslam.PER_STREAM_KEYS` (``vt_match_threshold``,
            ``pc_vt_inject_energy``, ``exp_delta_pc_threshold``, ``pc_cell_x_size``, ``vtrans_scaling``,
            ``vtrans_max``): ``B`` values (a list, numpy array or tensor of the flattened batch or of the
            batch shape) or one scalar; keys left out take ``config``'s value. Stream ``b`` then computes
            exactly what ``RatSLAM(slam.stream_config(b))`` computes on its frames, so a population of
            parameter sets (e.g. for automatic tuning) runs as the streams of one batched RatSLAM (also
            :meth:`from_configs`). Checked before any state exists: an unknown key, a wrong length, NaN or
            a value its :class:`RatSLAMConfig` field refuses raises ``ValueError`` naming the key. Map
            files keep them (:meth:`save`, :meth:`load`); merging (:mod:`~torchrl_ratslam.ratslam.merge`)
            refuses maps that have them.

    :meth:`step` takes ``image (*batch, H, W)`` grey or ``(*batch, H, W, 3)`` RGB, uint8 (0..255) or
    float (0..1), and optional odometry ``vtrans`` (m/s), ``vrot`` (rad/s), ``dt`` (s; default
    ``1 / camera_hz``) as floats or tensors of the batch shape. Without odometry, visual odometry
    supplies it. It returns a :class:`~tensordict.TensorDict` of the batch shape with

    ``template_id``, ``new_template``, ``vt_rad``, ``vt_error``, ``pc_centre (3,)``, ``exp_id``,
    ``new_exp``, ``closed_loop``, ``pose (3,)`` (map x, y, th), ``vtrans``, ``vrot``,
    ``num_templates``, ``num_exps``.

    ``image=None`` is an odometry-only frame (path integration only, no view, no map decision; ``vt_error``
    is NaN): use it for frames whose image should not be matched, e.g. the motion frames of a maze move.

    Bad input (shape, dtype, NaN/inf, negative dt, a frame size that differs from the first frame's)
    raises ``ValueError`` naming the argument before any state changes.

    Example:
        >>> import torch
        >>> from torchrl_ratslam.ratslam import RatSLAM
        >>> slam = RatSLAM("openratslam")
        >>> out = slam.step(torch.zeros(60, 80, dtype=torch.uint8), vtrans=1.0, vrot=0.0, dt=1.0)
        >>> int(out["exp_id"]), int(out["num_templates"])
        (0, 1)

    Three match thresholds as three streams of one RatSLAM:

        >>> thresholds = {"vt_match_threshold": [0.01, 0.03, 0.1]}
        >>> pop = RatSLAM("openratslam", batch_size=3, stream_params=thresholds)
        >>> pop.stream_config(2).vt_match_threshold, pop.stream_params["vt_match_threshold"].tolist()
        (0.1, [0.01, 0.03, 0.1])
    """

    def __init__(
        self,
        config: RatSLAMConfig | str = "openratslam",
        batch_size: int | Sequence[int] = (),
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        pose_cell_method: str = "auto",
        backend: str = "auto",
        stream_params: Mapping[str, Any] | None = None,
    ) -> None:
        if isinstance(config, str):
            config = RatSLAMConfig.from_preset(config)
        if not isinstance(config, RatSLAMConfig):
            raise ValueError(
                f"RatSLAM: config must be a RatSLAMConfig or a preset name, got {type(config).__name__}"
            )
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"RatSLAM: dtype={dtype}, expected torch.float32 or torch.float64")
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = tuple(int(b) for b in batch_size)
        if any(b < 1 for b in batch_size):
            raise ValueError(f"RatSLAM: batch_size={batch_size}, expected positive sizes")
        num_streams = int(np.prod(batch_size)) if batch_size else 1
        sp = check_stream_params(config, stream_params, num_streams, "RatSLAM", batch_size)
        self.config = config
        self.batch_size = torch.Size(batch_size)
        self.num_streams = num_streams
        self._stream_params = sp
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.pose_cell_method = pose_cell_method
        self.backend = resolve_backend(backend, self.device, "RatSLAM")
        B, kw = self.num_streams, {"backend": self.backend, "stream_params": sp}
        self.local_view = LocalViewCells(config, B, self.device, dtype, **kw)
        self.pose_cells = PoseCellNetwork(config, B, self.device, dtype, method=pose_cell_method, **kw)
        self.experience_map = ExperienceMap(config, B, self.device, dtype, **kw)
        self.visual_odometry = VisualOdometry(config, B, self.device, dtype, stream_params=sp)
        self.image_shape: tuple[int, ...] | None = None
        self.state = STATE_SPEC.allocate(self.num_streams, device=self.device)

    # ------------------------------------------------------------------------- per-stream parameters
    @classmethod
    def from_configs(cls, configs: Sequence[RatSLAMConfig], **kwargs: Any) -> RatSLAM:
        """One RatSLAM whose ``B = len(configs)`` streams run the ``B`` configs: they may differ only in
        :data:`~torchrl_ratslam.ratslam.PER_STREAM_KEYS`; the RatSLAM gets ``configs[0]`` as its
        :attr:`config` and, for each of those keys on which the configs differ, their values as
        ``stream_params``. ``kwargs`` go to the constructor (``batch_size`` defaults to ``(B,)``; another
        shape must hold ``B`` streams). A config that differs in any other field raises ``ValueError``
        naming the field.

        Example:
            >>> from torchrl_ratslam.ratslam import RatSLAMConfig
            >>> base = RatSLAMConfig.from_preset("irat")
            >>> pop = RatSLAM.from_configs([base.replace(exp_delta_pc_threshold=t) for t in (1.0, 2.0, 4.0)])
            >>> pop.num_streams, pop.stream_config(1) == base.replace(exp_delta_pc_threshold=2.0)
            (3, True)
            >>> sorted(pop.stream_params)
            ['exp_delta_pc_threshold']
        """
        where = "RatSLAM.from_configs"
        if isinstance(configs, (str, RatSLAMConfig)) or not isinstance(configs, Sequence) or not configs:
            raise ValueError(f"{where}: configs must be a non-empty sequence of RatSLAMConfig")
        for i, c in enumerate(configs):
            if not isinstance(c, RatSLAMConfig):
                raise ValueError(f"{where}: configs[{i}] is a {type(c).__name__}, expected a RatSLAMConfig")
        if "stream_params" in kwargs:
            raise ValueError(f"{where}: stream_params come from the configs; do not pass them as well")
        base = configs[0].to_dict()
        for i, c in enumerate(configs[1:], start=1):
            for name, value in c.to_dict().items():
                if name not in PER_STREAM_KEYS and value != base[name]:
                    raise ValueError(
                        f"{where}: configs[{i}].{name} = {value!r} but configs[0].{name} = {base[name]!r}: "
                        f"{name} cannot vary per stream (only {list(PER_STREAM_KEYS)} can)"
                    )
        n = len(configs)
        batch_size = kwargs.pop("batch_size", (n,))
        shape = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
        if int(np.prod(shape)) != n:
            raise ValueError(f"{where}: batch_size={batch_size} does not hold the {n} configs' streams")
        params = {
            key: [float(getattr(c, key)) for c in configs]
            for key in PER_STREAM_KEYS
            if any(getattr(c, key) != base[key] for c in configs)
        }
        return cls(configs[0], batch_size=batch_size, stream_params=params or None, **kwargs)

    @property
    def stream_params(self) -> dict[str, torch.Tensor]:
        """The per-stream parameters (``{key: (B,) float64 tensor}`` over the flattened streams; ``{}``
        when every stream runs :attr:`config`), copies."""
        return {k: torch.from_numpy(v.copy()) for k, v in self._stream_params.items()}

    def stream_config(self, b: int) -> RatSLAMConfig:
        """The config stream ``b`` (an index into the flattened streams) runs: :attr:`config` with that
        stream's :attr:`stream_params`. A separate ``RatSLAM(slam.stream_config(b))`` fed stream ``b``'s
        frames computes exactly what stream ``b`` computes.

        Example:
            >>> slam = RatSLAM("irat", batch_size=2, stream_params={"vtrans_max": [1.0, 2.0]})
            >>> slam.stream_config(1).vtrans_max
            2.0
        """
        n = self.num_streams
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)) or not 0 <= int(b) < n:
            raise ValueError(f"RatSLAM.stream_config: b = {b!r}: expected a stream index in [0, {n})")
        if not self._stream_params:
            return self.config
        return self.config.replace(**{k: float(v[int(b)]) for k, v in self._stream_params.items()})

    # ----------------------------------------------------------------------------------- checks
    def _flat_image(self, image: Any) -> torch.Tensor:
        if isinstance(image, np.ndarray):
            image = torch.from_numpy(np.ascontiguousarray(image))
        if not isinstance(image, torch.Tensor):
            raise ValueError(f"image: expected a torch.Tensor or numpy array, got {type(image).__name__}")
        if image.dtype != torch.uint8 and image.dtype not in _FLOAT_IMAGE_DTYPES:
            raise ValueError(
                f"image: dtype {image.dtype} not supported, expected uint8 (0..255) or float (0..1)"
            )
        nb = len(self.batch_size)
        bs = tuple(self.batch_size)
        if tuple(image.shape[:nb]) != bs or image.dim() not in (nb + 2, nb + 3):
            raise ValueError(
                f"image: shape {tuple(image.shape)}, expected (*{bs}, H, W) grey or (*{bs}, H, W, 3) RGB"
            )
        if image.dim() == nb + 3 and image.shape[-1] != 3:
            raise ValueError(
                f"image: shape {tuple(image.shape)}: an image with a channel axis must have 3 channels"
            )
        if image.dtype != torch.uint8:
            if not bool(torch.isfinite(image).all()):
                raise ValueError("image: contains NaN or inf")
            lo, hi = float(image.min()), float(image.max())
            if lo < -1e-6 or hi > 1 + 1e-6:
                raise ValueError(
                    f"image: float images must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}] "
                    "(pass uint8 for 0..255 images)"
                )
        frame_shape = tuple(image.shape[nb:])
        if self.image_shape is None:
            self.local_view.check_image_size(frame_shape[0], frame_shape[1])
        elif frame_shape != self.image_shape:
            raise ValueError(
                f"image: frame shape {frame_shape} differs from the first frame's {self.image_shape}"
            )
        return image.reshape(self.num_streams, *frame_shape)

    def _flat_scalar(self, name: str, value: Any, default: float | None = None) -> torch.Tensor | None:
        if value is None:
            return (
                None
                if default is None
                else torch.full((self.num_streams,), default, dtype=self.dtype, device=self.device)
            )
        t = _as_tensor(name, value, self.device)
        if t.dtype == torch.bool or t.dtype.is_complex:
            raise ValueError(f"{name}: dtype {t.dtype}, expected a real number or tensor")
        t = t.to(self.dtype)
        if t.dim() == 0:
            t = t.expand(self.num_streams)
        elif tuple(t.shape) == tuple(self.batch_size):
            t = t.reshape(self.num_streams)
        else:
            raise ValueError(
                f"{name}: shape {tuple(t.shape)}, expected a scalar or the batch shape "
                f"{tuple(self.batch_size)}"
            )
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or inf")
        return t

    def _flat_mask(self, name: str, value: Any) -> torch.Tensor:
        if value is None or value is False:
            return torch.zeros(self.num_streams, dtype=torch.bool, device=self.device)
        if value is True:
            return torch.ones(self.num_streams, dtype=torch.bool, device=self.device)
        t = torch.as_tensor(value, device=self.device)
        if t.dtype != torch.bool or (t.dim() > 0 and tuple(t.shape) != tuple(self.batch_size)):
            raise ValueError(
                f"{name}: expected a bool or a bool tensor of the batch shape {tuple(self.batch_size)}"
            )
        return (
            t.expand(self.batch_size).reshape(self.num_streams)
            if t.dim() == 0
            else t.reshape(self.num_streams)
        )

    # ------------------------------------------------------------------------------------- step
    def step(
        self,
        image: Any,
        vtrans: Any = None,
        vrot: Any = None,
        dt: Any = None,
        *,
        frozen: Any = None,
        active: Any = None,
    ) -> TensorDict:
        """Process one frame per stream (see the class docstring).

        ``frozen`` (bool or batch-shaped bool tensor): localise only; no template, experience or link is
        created for those streams. ``active`` (default all): streams with False are left exactly as they
        are (their image and odometry are ignored; e.g. the streams of a batch that were not reset)."""
        out = self.step_flat(image, vtrans, vrot, dt, frozen=frozen, active=active)
        bs = tuple(self.batch_size)
        return TensorDict(
            {k: v.reshape(bs + tuple(v.shape[1:])) for k, v in out.items()}, batch_size=bs, device=self.device
        )

    def step_flat(
        self,
        image: Any,
        vtrans: Any = None,
        vrot: Any = None,
        dt: Any = None,
        *,
        frozen: Any = None,
        active: Any = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`step`, returning its outputs as a plain dict of tensors with the streams flattened
        (``(B,)`` or ``(B, 3)``) instead of a batch-shaped TensorDict (cheaper inside a loop)."""
        img = None if image is None else self._flat_image(image)
        vtrans_t = self._flat_scalar("vtrans", vtrans)
        vrot_t = self._flat_scalar("vrot", vrot)
        dt_t = self._flat_scalar("dt", dt, default=1.0 / self.config.camera_hz)
        if bool((dt_t < 0).any()):
            raise ValueError("dt: negative time step")
        frozen_mask = self._flat_mask("frozen", frozen)
        act = ~self._flat_mask("active", False) if active is None else self._flat_mask("active", active)
        if img is None:
            if vtrans_t is None or vrot_t is None:
                raise ValueError("image: None (an odometry-only frame) needs vtrans and vrot")
            return self._odometry_only(vtrans_t * act, vrot_t * act, dt_t * act, act)
        if vtrans_t is None or vrot_t is None:
            self.visual_odometry.check_image_size(*img.shape[1:3])
        # ---- all inputs valid: from here on state changes
        if self.image_shape is None:
            self.image_shape = tuple(img.shape[1:])
        if vtrans_t is None or vrot_t is None:
            vo_t, vo_r = self.visual_odometry.step(img, active=act)
            vtrans_t = vo_t if vtrans_t is None else vtrans_t
            vrot_t = vo_r if vrot_t is None else vrot_t
        vtrans_t, vrot_t, dt_t = vtrans_t * act, vrot_t * act, dt_t * act  # inactive: no motion
        lv = self.local_view.step(img, allow_create=~frozen_mask, active=act)
        tid, rad = lv["template_id"], lv["vt_rad"]
        seen = tid >= 0  # frozen streams that matched nothing have no template this frame
        reloc = self.relocalise & seen & ~lv["new_template"]
        if bool(reloc.any()):  # after a teleport: put the packet where the recognised view was stored
            cell = self.pose_cells.vt_cell[
                torch.arange(self.num_streams, device=self.device), tid.clamp(min=0)
            ].clone()
            cell[:, 2] = torch.remainder(
                cell[:, 2] + rad / (2 * math.pi) * self.config.pc_dim_th, self.config.pc_dim_th
            )
            self.pose_cells.reset(reloc, cell.round())
        self.relocalise = self.relocalise & ~seen
        self.pose_cells.on_view_template(tid, rad, active=seen)
        centre = self.pose_cells.step(vtrans_t, vrot_t, dt_t, active=act)
        em = self.experience_map
        em.integrate_validated(vtrans_t.to(em.dtype), vrot_t.to(em.dtype), dt_t.to(em.dtype))
        em_vt = torch.where(seen, tid, em.prev_vt)
        em_active = act & (seen | (em.prev_vt >= 0))
        em_rad = torch.where(seen, rad, torch.zeros_like(rad)).to(em.dtype)
        em_centre = centre.to(em.dtype)
        if self.config.exp_view_angle == "injection":  # OpenRatSLAM's vt_delta_pc_th
            pc_rad = self.pose_cells.vt_delta_rad.to(em.dtype)
        else:
            em_centre, pc_rad = self._template_frame_centre(em_centre, em_rad), torch.zeros_like(em_rad)
        em_out = em.update_validated(em_centre, em_vt.clamp(min=0), em_rad, ~frozen_mask, em_active, pc_rad)
        self.frame = self.frame + act.long()
        return self._output(
            template_id=tid,
            new_template=lv["new_template"],
            vt_rad=rad,
            vt_error=lv["vt_error"],
            centre=centre,
            em_out=em_out,
            vtrans=vtrans_t,
            vrot=vrot_t,
        )

    def _template_frame_centre(self, centre: torch.Tensor, vt_rad: torch.Tensor) -> torch.Tensor:
        """The packet centre ``(B, 3)`` with its theta turned back by the view's angle ``vt_rad (B,)``:
        ``th - vt_rad / (2 pi) * pc_dim_th`` (mod ``pc_dim_th``), the heading the view's template was
        stored at (``exp_view_angle="frame"``).

        The experience map compares experiences with this corrected theta, so it must also store it: a
        second experience of a known template, made while the robot faces another way (``vt_rad != 0``),
        would otherwise keep the raw theta and lie ``vt_rad`` away from every later corrected packet (6
        theta cells after a quarter turn on 24 cells, over ``exp_delta_pc_threshold``): it could never be
        matched again, and each later drift past the threshold at that place made yet another experience.
        The experience map is given this centre with a zero correction angle, which decides exactly as
        before and stores the corrected theta.

        Example:
            >>> import math, torch
            >>> slam = RatSLAM("maze")  # 24 theta cells: a quarter turn is 6 cells
            >>> c = torch.tensor([[3.0, 4.0, 2.0]], dtype=torch.float64)
            >>> slam._template_frame_centre(c, torch.tensor([math.pi / 2], dtype=torch.float64)).tolist()
            [[3.0, 4.0, 20.0]]
        """
        dth = float(self.config.pc_dim_th)
        th = torch.remainder(centre[:, 2] - vt_rad / (2 * math.pi) * dth, dth)
        return torch.stack([centre[:, 0], centre[:, 1], th], 1)

    def step_odometry(self, vtrans: Any, vrot: Any, dt: Any = None, *, active: Any = None) -> torch.Tensor:
        """``F`` odometry-only frames at once: the same state as ``F`` calls of
        ``step(None, vtrans[..., f], vrot[..., f], dt[..., f], active=active)``, without their outputs.

        ``vtrans`` (m/s), ``vrot`` (rad/s), ``dt`` (s; default ``1 / camera_hz``): tensors of shape
        ``(*batch, F)`` (``dt`` may also be a scalar). Returns the pose-cell packet centre after the last
        frame, ``(*batch, 3)``. Validation happens once, before any state changes.

        Example:
            >>> import torch
            >>> from torchrl_ratslam.ratslam import RatSLAM
            >>> slam = RatSLAM("maze", batch_size=(2,))
            >>> slam.step_odometry(torch.full((2, 7), 0.125), torch.zeros(2, 7), 1.0).shape
            torch.Size([2, 3])
        """
        bs = tuple(self.batch_size)
        vt = self._frames_tensor("vtrans", vtrans)
        F = vt.shape[1]
        vr = self._frames_tensor("vrot", vrot, F)
        d = (
            torch.full(
                (self.num_streams, F), 1.0 / self.config.camera_hz, dtype=self.dtype, device=self.device
            )
            if dt is None
            else self._frames_tensor("dt", dt, F)
        )
        if bool((d < 0).any()):
            raise ValueError("dt: negative time step")
        act = ~self._flat_mask("active", False) if active is None else self._flat_mask("active", active)
        # ---- all inputs valid: from here on state changes
        if F == 0:
            return self.pose_cells.centre.reshape(*bs, 3)
        a = act[:, None]
        vt, vr, d = vt * a, vr * a, d * a
        all_active = bool(act.all())
        centre = self.pose_cells.step_many(vt, vr, d, active=None if all_active else act)
        em = self.experience_map
        vt, vr, d = vt.to(em.dtype), vr.to(em.dtype), d.to(em.dtype)
        for f in range(F):
            em.integrate_validated(vt[:, f], vr[:, f], d[:, f])
        self.frame = self.frame + F * act.long()
        return centre.reshape(*bs, 3)

    def _frames_tensor(self, name: str, value: Any, frames: int | None = None) -> torch.Tensor:
        """A ``(*batch, F)`` tensor (or, with ``frames`` given, also a scalar) as validated ``(B, F)``."""
        t = _as_tensor(name, value, self.device)
        if t.dtype == torch.bool or t.dtype.is_complex:
            raise ValueError(f"{name}: dtype {t.dtype}, expected a real number or tensor")
        t = t.to(self.dtype)
        nb = len(self.batch_size)
        if frames is not None and t.dim() == 0:
            t = t.expand(self.num_streams, frames)
        elif (
            t.dim() == nb + 1
            and tuple(t.shape[:nb]) == tuple(self.batch_size)
            and (frames is None or t.shape[-1] == frames)
        ):
            t = t.reshape(self.num_streams, t.shape[-1])
        else:
            want = f"(*{tuple(self.batch_size)}, {'F' if frames is None else frames})"
            raise ValueError(f"{name}: shape {tuple(t.shape)}, expected {want}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or inf")
        return t

    def _odometry_only(
        self, vtrans: torch.Tensor, vrot: torch.Tensor, dt: torch.Tensor, act: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """A frame without an image: path integration in the pose cells and the experience map's odometry
        accumulator only; no view is matched and the map makes no create / link / jump decision."""
        centre = self.pose_cells.step(vtrans, vrot, dt, active=act)
        em = self.experience_map
        em.integrate_validated(vtrans.to(em.dtype), vrot.to(em.dtype), dt.to(em.dtype))
        self.frame = self.frame + act.long()
        cur = em.current
        pose = em.exp_pose[torch.arange(self.num_streams, device=self.device), cur.clamp(min=0)]
        pose = torch.where((cur >= 0)[:, None], pose, torch.full_like(pose, float("nan")))
        no = torch.zeros(self.num_streams, dtype=torch.bool, device=self.device)
        em_out = {"exp_id": cur.clone(), "new_exp": no, "closed_loop": no, "pose": pose}
        zero = torch.zeros(self.num_streams, dtype=self.dtype, device=self.device)
        return self._output(
            template_id=self.local_view.current_id.clone(),
            new_template=no,
            vt_rad=zero,
            vt_error=torch.full_like(zero, float("nan")),
            centre=centre,
            em_out=em_out,
            vtrans=vtrans,
            vrot=vrot,
        )

    def _output(
        self, *, template_id, new_template, vt_rad, vt_error, centre, em_out, vtrans, vrot
    ) -> dict[str, torch.Tensor]:
        return {
            "template_id": template_id,
            "new_template": new_template,
            "vt_rad": vt_rad,
            "vt_error": vt_error,
            "pc_centre": centre.clone(),
            "exp_id": em_out["exp_id"],
            "new_exp": em_out["new_exp"],
            "closed_loop": em_out["closed_loop"],
            "pose": em_out["pose"],
            "vtrans": vtrans.clone(),
            "vrot": vrot.clone(),
            "num_templates": self.local_view.num_templates.clone(),
            "num_exps": self.experience_map.num_exps.clone(),
        }

    def clear(self, mask: Any = True) -> None:
        """Forget everything the masked streams have mapped (templates, pose-cell associations,
        experiences, links, odometry history); they start afresh as if newly created."""
        m = self._flat_mask("mask", mask)
        self.local_view.clear(m)
        self.pose_cells.clear(m)
        self.experience_map.clear(m)
        self.visual_odometry.reset(m)
        self.relocalise = self.relocalise & ~m
        self.frame = torch.where(m, torch.zeros_like(self.frame), self.frame)

    def teleport(self, mask: Any = True) -> None:
        """The masked streams were moved without odometry (e.g. an env reset): no link is made across the
        jump, visual odometry forgets the previous frame, and the next recognised view re-localises the
        pose-cell packet at the cell stored with that view (thesis multisession type (i))."""
        m = self._flat_mask("mask", mask)
        self.experience_map.teleport(m)
        self.visual_odometry.reset(m)
        self.relocalise = self.relocalise | m

    # --------------------------------------------------------------------------------- read-out
    @property
    def num_templates(self) -> torch.Tensor:
        return self.local_view.num_templates.reshape(self.batch_size)

    @property
    def num_exps(self) -> torch.Tensor:
        return self.experience_map.num_exps.reshape(self.batch_size)

    def plot_map(self, stream: int = 0, ax=None):
        """Experience map (nodes and links) of one stream: ``(fig, ax)``."""
        return self.experience_map.plot(stream, ax=ax)

    def plot_pose_cells(self, stream: int = 0, ax=None):
        """Max projections of one stream's pose-cell activity: ``(fig, axes)`` (``ax``: three axes to draw
        into, as :meth:`PoseCellNetwork.plot`)."""
        return self.pose_cells.plot(stream, ax=ax)

    # ------------------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the state, prefixed by module (``local_view.``, ``pose_cells.``, ...; RatSLAM's
        own fields ``slam.``)."""
        return {
            f"{prefix}.{k}": v
            for prefix, state in self._states().items()
            for k, v in state.state_dict().items()
        }

    def state_fields(self) -> dict[str, str]:
        """What every tensor of :meth:`state_dict` holds: ``{key: "(B, N, 3) float: map pose ..."}``, from
        the modules' state declarations (written into map files as the ``fields`` metadata)."""
        out = {}
        for prefix, state in self._states().items():
            for k, f in state.spec.fields.items():
                if f.saved:
                    out[f"{prefix}.{k}"] = f.describe()
        return out

    def load_state_dict(
        self, state: dict[str, torch.Tensor], image_shape: Sequence[int] | None = None
    ) -> None:
        """Restore from :meth:`state_dict`. Everything is validated on scratch modules first, so a bad
        state raises ``ValueError`` naming the key and leaves this instance unchanged: each module's
        fields by its ``STATE_SPEC`` (dtypes, shapes, finite values, bounds, counts, ids), then the ids
        between modules (:data:`REFS`: experiences' templates, one pose-cell association per template)
        and ``image_shape`` (the first frame's ``(H, W)`` or ``(H, W, 3)``, or ``None``): the template
        crop must fit in it and saved visual-odometry profiles must have its crops' widths."""
        if not isinstance(state, dict):
            raise ValueError(
                f"RatSLAM.load_state_dict: expected a dict of tensors, got {type(state).__name__}"
            )
        scratch = RatSLAM(
            self.config, self.batch_size, self.device, self.dtype, self.pose_cell_method, self.backend,
            stream_params=self._stream_params or None,
        )  # fmt: skip
        states = scratch._states()
        unknown = [k for k in state if k.split(".", 1)[0] not in states]
        if unknown:
            raise ValueError(
                f"RatSLAM.load_state_dict: unknown key {unknown[0]!r} (expected {sorted(states)}.*)"
            )
        for prefix, mod in scratch._modules().items():
            mod.load_state_dict(
                {k[len(prefix) + 1 :]: v for k, v in state.items() if k.startswith(prefix + ".")}
            )
        own = {k[len("slam.") :]: v for k, v in state.items() if k.startswith("slam.")}
        scratch.state.load_state_dict(own, where="RatSLAM.load_state_dict: 'slam.*'")
        check_refs(scratch._states(), REFS, "RatSLAM.load_state_dict")
        shape = scratch._checked_image_shape(image_shape)
        self.local_view, self.pose_cells = scratch.local_view, scratch.pose_cells
        self.experience_map, self.visual_odometry = scratch.experience_map, scratch.visual_odometry
        self.state = scratch.state
        self.image_shape = shape

    def _checked_image_shape(self, image_shape: Any) -> tuple[int, ...] | None:
        """``image_shape`` as a tuple after checking it against the config and the (loaded) visual
        odometry profiles; ``ValueError`` naming ``image_shape`` otherwise."""
        if image_shape is None:
            return None
        where = "RatSLAM.load_state_dict: image_shape"
        shape = tuple(image_shape) if isinstance(image_shape, Sequence) else ()
        ints = all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
        if not ints or len(shape) not in (2, 3) or shape[2:] not in ((), (3,)):
            raise ValueError(f"{where} = {image_shape!r}: expected None, (H, W) or (H, W, 3), all positive")
        try:
            self.local_view.check_image_size(*shape[:2])
        except ValueError as e:
            raise ValueError(f"{where} = {shape} does not fit the templates: {e}") from None
        vo = self.visual_odometry
        for key, crop in (("prev_trans", "vtrans"), ("prev_rot", "vrot")):
            saved = vo.state[key].shape[1]
            if saved == 0:  # no frame seen by visual odometry yet
                continue
            try:
                x0, x1, _, _ = vo._bounds(crop, *shape[:2])
            except ValueError as e:
                raise ValueError(f"{where} = {shape} leaves no visual odometry crop: {e}") from None
            if saved != x1 - x0:
                raise ValueError(
                    f"{where} = {shape} gives {crop}_image_* crops {x1 - x0} columns wide, but "
                    f"'visual_odometry.{key}' has {saved}"
                )
        return shape

    def _modules(self) -> dict[str, Any]:
        return {
            "local_view": self.local_view,
            "pose_cells": self.pose_cells,
            "experience_map": self.experience_map,
            "visual_odometry": self.visual_odometry,
        }

    def _states(self) -> dict[str, Any]:
        """Every state container by key prefix: the modules' and RatSLAM's own (``slam``)."""
        return {**{k: m.state for k, m in self._modules().items()}, "slam": self.state}

    def save(self, path: str | Path) -> Path:
        """Write the whole state to a safetensors map file (atomic: temporary file, then rename), with
        the config, the per-stream parameters (if any), the frame shape and the backend
        (:mod:`~torchrl_ratslam.ratslam.io`)."""
        return save_ratslam(self, path)

    @classmethod
    def load(
        cls, path: str | Path, device: torch.device | str | None = None, backend: str = "auto"
    ) -> RatSLAM:
        """Read a map file written by :meth:`save`; continuing from it gives exactly the result of
        never stopping. Corrupt, truncated, foreign or newer-version files, and files whose values are
        invalid (see :meth:`load_state_dict`), raise ``ValueError`` naming the file and what was wrong.

        ``backend="auto"`` continues with the backend the map was made with (recorded in the file), so
        that a ``"torch"`` map continues exactly as on ``"torch"``; when that one cannot run here (a
        ``"numba"`` map on CUDA or without numba) it warns and resolves ``"auto"`` as usual. An explicit
        ``"numba"`` or ``"torch"`` that differs from the recorded one is honoured with a warning: the
        continuation may then differ from an uninterrupted run by float rounding. Files written before
        the backend was recorded resolve ``backend`` as :class:`RatSLAM` does."""
        return cls.load_with_extra(path, device, backend)[0]

    @classmethod
    def load_with_extra(
        cls, path: str | Path, device: torch.device | str | None = None, backend: str = "auto"
    ) -> tuple[RatSLAM, dict[str, torch.Tensor], dict[str, Any]]:
        """:meth:`load`, plus the ``extra.*`` tensors and the extra metadata that
        :func:`~torchrl_ratslam.ratslam.io.save_ratslam` stored beside the map (e.g. a transform's
        topology graph)."""
        tensors, f = read_map_file(path)
        where = f"map file {str(path)!r}"
        dev = torch.device(device) if device is not None else torch.device("cpu")
        chosen = _load_backend(f["backend"], backend, dev, where)
        try:
            slam = cls(
                f["config"], batch_size=f["batch_size"], device=device, dtype=f["dtype"],
                pose_cell_method=f["pose_cell_method"], backend=chosen,
                stream_params=f["stream_params"],
            )  # fmt: skip
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        if f["format_version"] >= 2:  # every declared field is present (version 1 predates some)
            missing = sorted(set(slam.state_fields()) - set(tensors))
            if missing:
                raise ValueError(f"{where} (format_version 2) is missing {missing[0]!r}")
        state = {k: v for k, v in tensors.items() if not k.startswith("extra.")}
        try:
            slam.load_state_dict(state, image_shape=f["image_shape"])
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        extra = {k: v for k, v in tensors.items() if k.startswith("extra.")}
        return slam, extra, f["extra"]

    def __repr__(self) -> str:
        return (
            f"RatSLAM(batch_size={tuple(self.batch_size)}, "
            f"templates={self.local_view.num_templates.tolist()}, "
            f"experiences={self.experience_map.num_exps.tolist()}, device={self.device}, dtype={self.dtype})"
        )


def _load_backend(recorded: str | None, backend: str, device: torch.device, where: str) -> str:
    """The backend to continue a map made with ``recorded`` (``None``: not recorded) on, given the
    ``backend`` asked for (see :meth:`RatSLAM.load`)."""
    if backend == "auto" and recorded is not None:
        try:
            return resolve_backend(recorded, device, "RatSLAM.load")
        except ValueError as e:
            chosen = resolve_backend("auto", device, "RatSLAM.load")
            warnings.warn(
                f"{where} was made with backend {recorded!r}, which cannot run here ({e}); continuing "
                f"with {chosen!r}: results may differ from an uninterrupted run by float rounding",
                stacklevel=4,
            )
            return chosen
    chosen = resolve_backend(backend, device, "RatSLAM.load")
    if recorded is not None and chosen != recorded:
        warnings.warn(
            f"{where} was made with backend {recorded!r}; continuing with {chosen!r} as asked: results "
            "may differ from an uninterrupted run by float rounding",
            stacklevel=4,
        )
    return chosen


def _as_tensor(name: str, value: Any, device: torch.device) -> torch.Tensor:
    """A tensor of ``value``; Python and numpy numbers keep their double precision (``torch.as_tensor(0.1)``
    would round 0.1 to float32 before a float64 map sees it)."""
    if isinstance(value, torch.Tensor):
        return value.to(device)
    try:
        return torch.from_numpy(np.array(value)).to(device)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: {value!r} is not a number or a numeric array ({e})") from None
