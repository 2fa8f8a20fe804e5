"""Batched RatSLAM experience map: experiences, links, the create/link/jump rule, relaxation, paths.

Re-implements the behaviour of OpenRatSLAM's ``ExperienceMap`` (plus the experience-selection part of
``PosecellNetwork::get_action``) for ``B`` independent streams held in padded tensors with a leading
batch dimension. See :class:`ExperienceMap` and ``docs/experience_map.md``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from torchrl_ratslam.angles import wrap_angle
from torchrl_ratslam.ratslam import cpu_kernels
from torchrl_ratslam.ratslam.config import RatSLAMConfig, check_stream_params, stream_values
from torchrl_ratslam.ratslam.cpu_kernels.experience_map import MapAction
from torchrl_ratslam.state import Field, StateSpec, state_fields

__all__ = ["ExperienceMap", "MapAction", "STATE_SPEC", "wrap_angle"]

_TWO_PI = 2.0 * math.pi


_F = Field
#: The experience map's state: every field has a leading stream dimension ``B``; experiences fill the
#: slots ``N`` (count ``num_exps``) and links the slots ``L`` (count ``num_links``), both padded to a
#: capacity shared by the streams that doubles when any stream fills it.
STATE_SPEC = StateSpec(
    "ExperienceMap",
    {
        "exp_pc": _F(("B", "N", 3), doc="pose-cell centre of each experience (x, y, th in cells)"),
        "exp_vt": _F(("B", "N"), "int64", fill=-1, minimum=0, doc="view template of each experience"),
        "exp_pose": _F(("B", "N", 3), doc="map pose (x, y in metres, th in (-pi, pi])"),
        "num_exps": _F(("B",), "int64", count_of="N", doc="experiences per stream"),
        "link_src": _F(("B", "L"), "int64", minimum=0, index_of="num_exps", doc="link source"),
        "link_dst": _F(("B", "L"), "int64", minimum=0, index_of="num_exps", doc="link destination"),
        "link_d": _F(("B", "L"), low=0.0, doc="link length (m)"),
        "link_heading": _F(("B", "L"), doc="direction of travel relative to the source's th (rad)"),
        "link_facing": _F(("B", "L"), doc="change of facing relative to the source's th (rad)"),
        "link_dt": _F(("B", "L"), low=0.0, doc="time the link took (s)"),
        "num_links": _F(("B",), "int64", count_of="L", doc="links per stream"),
        "current": _F(
            ("B",), "int64", fill=-1, minimum=-1, index_of="num_exps", doc="current experience (-1: none)"
        ),
        "prev_vt": _F(
            ("B",), "int64", fill=-1, minimum=-1, doc="template of the previous active frame (-1: none)"
        ),
        "last_current": _F(
            ("B",),
            "int64",
            fill=-1,
            minimum=-1,
            index_of="num_exps",
            doc="the experience current before the last teleport (-1: none)",
        ),  # fmt: skip
        "accum_x": _F(("B",), doc="odometry since the last map event: x (world metres)"),
        "accum_y": _F(("B",), doc="odometry since the last map event: y (world metres)"),
        "accum_facing": _F(("B",), doc="absolute facing (rad); reset to exp_initial_em_deg on clear"),
        "accum_time": _F(("B",), low=0.0, doc="time since the last map event (s)"),
        "last_action": _F(("B",), "int64", saved=False, doc="the MapAction of the last update"),
    },
    slots={"N": "num_exps", "L": "num_links"},
)
_KERNEL_FIELDS = cpu_kernels.ExperienceArrays._fields
_LINK_FIELDS = ("link_src", "link_dst", "link_d", "link_heading", "link_facing")
_CREATED = (int(MapAction.CREATE), int(MapAction.CREATE_LINKED))
_LOOPS = (int(MapAction.CLOSE_LOOP), int(MapAction.REVISIT))


@state_fields(STATE_SPEC)
class ExperienceMap:
    """Experience maps of ``B`` independent RatSLAM streams (OpenRatSLAM semantics, batched).

    State (all tensors have a leading stream dimension ``B``; node/link storage is padded to a shared
    capacity that doubles whenever any stream fills it; per-stream counts say what is valid):

    * experiences ``exp_pc: (B, N, 3)`` pose-cell centre (x, y, th in cells), ``exp_vt: (B, N)`` template
      id, ``exp_pose: (B, N, 3)`` map pose (x, y in metres, th in ``(-pi, pi]``), ``num_exps: (B,)``;
    * links ``link_src, link_dst: (B, L)``, ``link_d`` (distance), ``link_heading`` (direction of travel
      relative to the source's th), ``link_facing`` (change of facing relative to the source's th),
      ``link_dt`` (seconds), ``num_links: (B,)``;
    * ``current: (B,)`` (-1: none yet / after :meth:`teleport`), ``last_current: (B,)`` (the experience
      current before the last teleport), ``prev_vt: (B,)`` and the odometry accumulated since the last
      event ``accum_x, accum_y`` (world metres), ``accum_facing`` (absolute facing, rad), ``accum_time``.

    Per frame call :meth:`integrate_odometry` (rotate, then translate) and :meth:`update`, which applies
    the create / link / jump rule (see ``docs/experience_map.md``; a loop closure adds no link when the
    two experiences are already linked in either direction) and then ``exp_loops`` relaxation passes
    (thesis Eq. 2.13).

    Relaxation scheme: OpenRatSLAM applies the links one at a time, in place (Gauss-Seidel). Here all
    links of all streams are processed at once as a **degree-normalised Jacobi** step: every link
    ``i -> j`` computes its position error ``e = p_j - (p_i + d * (cos(th_i + heading), sin(th_i +
    heading)))`` and facing error ``f = wrap(th_j - th_i - facing)`` from the same poses; node ``k``
    then moves by ``exp_correction / deg(k)`` times the sum of the errors of its links (``+`` as a
    source, ``-`` as a destination), gathered with ``index_add_``. Without the ``1/deg`` factor the
    summed Jacobi step of Eq. 2.13 with ``alpha = 0.5`` is unstable at nodes of degree >= 3 (the graph
    Laplacian's largest eigenvalue reaches ``2 * deg_max``); with it, the iteration matrix has spectral
    radius < 1 for every ``alpha`` in ``(0, 1]``. A single link (both ends of degree 1) gets exactly
    OpenRatSLAM's per-link correction, and the fixed points are the same as Gauss-Seidel's (every node's
    summed signed link error is zero: the least-squares map when headings agree). Streams whose frame
    has ``allow_create=False`` (frozen maps) are not relaxed.

    Example:
        >>> cfg = RatSLAMConfig(exp_delta_pc_threshold=1.0, exp_initial_em_deg=0.0)
        >>> em = ExperienceMap(cfg, batch_size=1)
        >>> out = em.update(torch.tensor([[5.0, 5.0, 0.0]]), torch.tensor([0]), torch.zeros(1))
        >>> int(out["exp_id"]), bool(out["new_exp"])
        (0, True)
        >>> em.integrate_odometry(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([1.0]))
        >>> out = em.update(torch.tensor([[7.0, 5.0, 0.0]]), torch.tensor([1]), torch.zeros(1))
        >>> int(out["exp_id"]), [round(v, 3) for v in out["pose"][0].tolist()]
        (1, [1.0, 0.0, 0.0])
        >>> em.links(0).tolist()
        [[0, 1]]
    """

    def __init__(
        self,
        config: RatSLAMConfig,
        batch_size: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        capacity: int = 64,
        link_capacity: int = 128,
        backend: str = "auto",
        stream_params: dict | None = None,
    ) -> None:
        if not isinstance(config, RatSLAMConfig):
            raise ValueError(f"ExperienceMap: config must be a RatSLAMConfig, got {type(config).__name__}")
        for name, v in (("batch_size", batch_size), ("capacity", capacity), ("link_capacity", link_capacity)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ExperienceMap: {name} = {v!r}: expected an integer >= 1")
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(f"ExperienceMap: dtype = {dtype!r}: expected a floating torch.dtype")
        self.config = config
        self.num_streams = batch_size
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.backend = cpu_kernels.resolve_backend(backend, self.device, "ExperienceMap")
        self.stream_params = check_stream_params(config, stream_params, batch_size, "ExperienceMap")
        # the creation threshold: the config's float, or (B,) per stream in the map's dtype (a float is
        # rounded to it by the comparisons, so one stream's entry acts exactly as its float)
        self._thr: float | torch.Tensor = float(config.exp_delta_pc_threshold)
        if "exp_delta_pc_threshold" in self.stream_params:
            thr = self.stream_params["exp_delta_pc_threshold"].copy()
            self._thr = torch.from_numpy(thr).to(self.device, dtype)
        self._init_capacity = capacity
        self._rule_constants: tuple | None = None
        # MapAction -> (new experience, loop closure), read by indexing (two flags in one op)
        flags = [[a in _CREATED, a in _LOOPS] for a in range(len(MapAction))]
        self._action_flags = torch.tensor(flags, device=self.device).T.contiguous()
        self._init_link_capacity = link_capacity
        self._allocate(capacity, link_capacity)

    # ------------------------------------------------------------------------------------------------
    # storage
    def _allocate(self, n: int, l: int) -> None:
        self.state = STATE_SPEC.allocate(self.num_streams, {"N": n, "L": l}, self.dtype, self.device)
        self.accum_facing = torch.full_like(self.accum_facing, self._initial_th())

    def _initial_th(self) -> float:
        return float(
            wrap_angle(torch.tensor(math.radians(self.config.exp_initial_em_deg), dtype=torch.float64))
        )

    @property
    def capacity(self) -> int:
        """Allocated experience slots per stream (``N``)."""
        return self.state.size("N")

    @property
    def link_capacity(self) -> int:
        """Allocated link slots per stream (``L``)."""
        return self.state.size("L")

    def _grow(self, need_n: int, need_l: int) -> None:
        """Double the shared capacities until ``need_n`` experiences / ``need_l`` links fit."""
        self.state.grow("N", need_n)
        self.state.grow("L", need_l)

    # ------------------------------------------------------------------------------------------------
    # input checks
    def _check_vector(
        self, name: str, x: Any, *, integer: bool = False, allow_scalar: bool = False
    ) -> torch.Tensor:
        # Python / numpy numbers keep double precision (torch.as_tensor(0.1) would round to float32)
        t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
        t = t.to(self.device)
        B = self.num_streams
        if allow_scalar and t.dim() == 0:
            t = t.expand(B)
        if tuple(t.shape) != (B,):
            raise ValueError(f"ExperienceMap: {name} has shape {tuple(t.shape)}: expected ({B},)")
        if integer:
            if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
                raise ValueError(f"ExperienceMap: {name} has dtype {t.dtype}: expected an integer tensor")
            return t.to(torch.int64)
        if t.dtype.is_complex or t.dtype == torch.bool:
            raise ValueError(f"ExperienceMap: {name} has dtype {t.dtype}: expected a real tensor")
        t = t.to(self.dtype)
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"ExperienceMap: {name} contains non-finite values: expected finite numbers")
        return t

    def _mask(self, name: str, x: Any) -> torch.Tensor:
        B = self.num_streams
        if x is None:
            return torch.ones(B, dtype=torch.bool, device=self.device)
        m = torch.as_tensor(x, device=self.device)
        if tuple(m.shape) != (B,) or m.dtype != torch.bool:
            raise ValueError(
                f"ExperienceMap: {name} has shape {tuple(m.shape)} and dtype {m.dtype}: "
                f"expected a ({B},) bool tensor"
            )
        return m

    # ------------------------------------------------------------------------------------------------
    # odometry
    def integrate_odometry(self, vtrans: Any, vrot: Any, dt: Any) -> None:
        """Accumulate one odometry step per stream: rotate by ``vrot*dt``, then move ``vtrans*dt``.

        Args:
            vtrans: ``(B,)`` forward speed (m/s). ``vrot``: ``(B,)`` turn rate (rad/s).
            dt: ``(B,)`` or scalar time step (s, >= 0).
        """
        vtrans = self._check_vector("vtrans", vtrans, allow_scalar=True)
        vrot = self._check_vector("vrot", vrot, allow_scalar=True)
        dt = self._check_vector("dt", dt, allow_scalar=True)
        if bool((dt < 0).any()):
            raise ValueError("ExperienceMap: dt has negative entries: expected dt >= 0")
        self.integrate_validated(vtrans, vrot, dt)

    def integrate_validated(self, vtrans: torch.Tensor, vrot: torch.Tensor, dt: torch.Tensor) -> None:
        """:meth:`integrate_odometry` without its checks, for callers that validated already (``RatSLAM``'s
        per-frame path): ``(B,)`` tensors of this map's dtype and device, ``dt >= 0``, all finite."""
        facing = wrap_angle(self.accum_facing + vrot * dt)
        step = vtrans * dt
        self.accum_facing = facing
        self.accum_x = self.accum_x + step * torch.cos(facing)
        self.accum_y = self.accum_y + step * torch.sin(facing)
        self.accum_time = self.accum_time + dt

    # ------------------------------------------------------------------------------------------------
    def delta_pc(self, pc_centre: torch.Tensor, vt_rad: torch.Tensor) -> torch.Tensor:
        """Toroidal distance (cells) from each stream's centre to each stored experience: ``(B, N)``.

        ``pc_centre: (B, 3)``; ``vt_rad: (B,)`` the template's relative angle, which corrects the theta
        coordinate: ``th_c = (th - vt_rad / (2 pi) * pc_dim_th) mod pc_dim_th``. Padding slots hold
        meaningless values (mask with ``num_exps``).
        """
        return self._delta_pc(pc_centre, vt_rad, self.exp_pc)

    def _delta_pc(self, pc_centre: torch.Tensor, vt_rad: torch.Tensor, exp_pc: torch.Tensor) -> torch.Tensor:
        dxy, dth = float(self.config.pc_dim_xy), float(self.config.pc_dim_th)
        th_c = pc_centre[:, 2] - vt_rad / _TWO_PI * dth
        centre = torch.stack([pc_centre[:, 0], pc_centre[:, 1], th_c], 1)  # (B, 3)
        centre = torch.remainder(centre, centre.new_tensor([dxy, dxy, dth]))
        dims = pc_centre.new_tensor([dxy, dxy, dth])
        # stored cells lie in [0, dim) (wrapped on creation/load), so |difference| < dim per axis
        diff = (centre[:, None, :] - exp_pc).abs_()  # (B, N, 3)
        diff = torch.minimum(diff, dims - diff)
        return torch.linalg.vector_norm(diff, dim=-1)

    def update(
        self,
        pc_centre: Any,
        vt_id: Any,
        vt_rad: Any,
        allow_create: Any = None,
        active: Any = None,
        pc_vt_rad: Any = None,
    ) -> dict[str, torch.Tensor]:
        """One experience-map step per stream (create / link / jump, then relaxation).

        Args:
            pc_centre: ``(B, 3)`` pose-cell packet centre (x, y, th in cells).
            vt_id: ``(B,)`` integer id (>= 0) of the active view template.
            vt_rad: ``(B,)`` the template's relative angle (rad).
            allow_create: ``(B,)`` bool, default all true; false freezes that stream's map (jump to the
                closest experience of the template instead of creating; nothing is added; no relaxation).
            active: ``(B,)`` bool, default all true; false leaves that stream completely untouched this
                frame (no decision, no relaxation, ``prev_vt`` kept; e.g. no template was seen). Its
                outputs report the unchanged current experience.
            pc_vt_rad: ``(B,)`` the angle (rad) that corrects the packet's theta in the pose-cell distance
                (default ``vt_rad``). :class:`~torchrl_ratslam.ratslam.RatSLAM` passes this frame's
                ``vt_rad`` (``exp_view_angle="frame"``) or the angle of the last view injection,
                as OpenRatSLAM does (``"injection"``; it then also enters loop-closure links and the
                facing after a jump, and ``vt_rad`` is not used).

        Returns:
            dict of ``exp_id (B,)`` int64 current experience (-1: none), ``new_exp (B,)`` bool,
            ``closed_loop (B,)`` bool (loop-closure jump to an existing experience) and ``pose (B, 3)``
            the current experience's map pose after relaxation (NaN where there is none).
        """
        B, dev = self.num_streams, self.device
        pc = torch.as_tensor(pc_centre, device=dev)
        if tuple(pc.shape) != (B, 3):
            raise ValueError(f"ExperienceMap: pc_centre has shape {tuple(pc.shape)}: expected ({B}, 3)")
        if pc.dtype.is_complex or pc.dtype == torch.bool:
            raise ValueError(f"ExperienceMap: pc_centre has dtype {pc.dtype}: expected a real tensor")
        pc = pc.to(self.dtype)
        if not bool(torch.isfinite(pc).all()):
            raise ValueError("ExperienceMap: pc_centre contains non-finite values: expected finite numbers")
        vt = self._check_vector("vt_id", vt_id, integer=True)
        if bool((vt < 0).any()):
            raise ValueError("ExperienceMap: vt_id has negative entries: expected template ids >= 0")
        vt_rad = self._check_vector("vt_rad", vt_rad)
        pc_rad = vt_rad if pc_vt_rad is None else self._check_vector("pc_vt_rad", pc_vt_rad)
        allow = self._mask("allow_create", allow_create)
        act = self._mask("active", active)
        # from here on nothing can fail: inputs are valid
        return self.update_validated(pc, vt, vt_rad, allow, act, pc_rad)

    def update_validated(
        self,
        pc: torch.Tensor,
        vt: torch.Tensor,
        vt_rad: torch.Tensor,
        allow: torch.Tensor,
        act: torch.Tensor,
        pc_rad: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`update` without its checks, for callers that validated already (``RatSLAM``'s per-frame
        path): ``pc (B, 3)``, ``vt_rad (B,)`` and ``pc_rad (B,)`` (default
        ``vt_rad``) of this map's dtype, ``vt (B,)`` int64 >= 0, ``allow`` / ``act`` (B,) bool, all on this
        map's device."""
        B, dev = self.num_streams, self.device
        pc_rad = vt_rad if pc_rad is None else pc_rad
        if self.backend == "numba":
            action = self._rule_numba(pc, vt, vt_rad, pc_rad, allow, act)
        else:
            action, target = self._decide(pc, vt, pc_rad, allow, act)
            self._apply(action, target, pc, vt, vt_rad, pc_rad)
        self.last_action = action
        new_exp, closed_loop = self._action_flags[:, action].to(dev).unbind(0)
        relax = allow & act
        if self.config.exp_relaxation == "gauss_seidel":  # OpenRatSLAM relaxes after a map event only
            relax = relax & (new_exp | closed_loop)
        self._relax(relax)
        self.prev_vt = torch.where(act, vt, self.prev_vt)
        cur = self.current
        has = cur >= 0
        pose = self.exp_pose[torch.arange(B, device=dev), cur.clamp(min=0)]
        pose = torch.where(has[:, None], pose, torch.full_like(pose, float("nan")))
        return {
            "exp_id": cur.clone(),
            "new_exp": new_exp,
            "closed_loop": closed_loop,
            "action": action.clone(),
            "pose": pose,
        }

    # ------------------------------------------------------------------------------------------------
    # the rule, decided then applied (tensor path; the numba kernels make the same split per stream)
    def _nearest_of_template(self, pc: torch.Tensor, vt: torch.Tensor, pc_rad: torch.Tensor):
        """Per stream: whether the map holds experiences of template ``vt``, the closest of them, the
        closest other than the current one and its distance, and the current one's distance (toroidal
        cell distances to the packet centre whose theta ``pc_rad`` corrects)."""
        N = max(int(self.num_exps.max()), 1)  # only the used slots matter
        ar_n = torch.arange(N, device=self.device)
        cur = self.current
        valid = ar_n[None, :] < self.num_exps[:, None]  # (B, N)
        same = valid & (self.exp_vt[:, :N] == vt[:, None])  # experiences of this template
        delta = self._delta_pc(pc, pc_rad, self.exp_pc[:, :N])  # (B, N)
        inf = torch.full_like(delta, float("inf"))
        _, best_any = torch.where(same, delta, inf).min(1)
        other = same & (ar_n[None, :] != cur[:, None])
        best_other_d, best_other = torch.where(other, delta, inf).min(1)
        delta_cur = delta[torch.arange(self.num_streams, device=self.device), cur.clamp(min=0)]
        return same.any(1), best_any, best_other, best_other_d, delta_cur

    def _linked(self, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: each stream's map has a link between experiences ``i`` and ``j`` (either way)."""
        valid = torch.arange(self.link_capacity, device=self.device)[None, :] < self.num_links[:, None]
        s, d = self.link_src, self.link_dst
        i, j = i[:, None], j[:, None]
        return (valid & (((s == i) & (d == j)) | ((s == j) & (d == i)))).any(1)

    def _decide(
        self, pc: torch.Tensor, vt: torch.Tensor, pc_rad: torch.Tensor, allow: torch.Tensor, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action, target)`` per stream: the :class:`MapAction` and the experience current afterwards
        (``num_exps`` for a new one); the tensor form of the kernels' ``decide``."""
        thr = self._thr
        cur, n_exps = self.current, self.num_exps
        has_cur = cur >= 0
        has_tpl, best_any, best_other, best_other_d, delta_cur = self._nearest_of_template(pc, vt, pc_rad)
        moved = has_cur & has_tpl & ((delta_cur > thr) | (vt != self.prev_vt))
        loop = moved & (best_other_d < thr)
        moved_on = moved & ~loop
        new_link = allow & ~self._linked(cur, best_other)
        A = MapAction
        rules = [  # (condition, action, target); later rules never overlap earlier ones
            (~has_cur & has_tpl, A.JUMP, best_any),
            (~has_cur & ~has_tpl & allow, A.CREATE, n_exps),
            (has_cur & ~has_tpl & allow, A.CREATE_LINKED, n_exps),
            (loop & new_link, A.CLOSE_LOOP, best_other),
            (loop & ~new_link, A.REVISIT, best_other),
            (moved_on & allow, A.CREATE_LINKED, n_exps),
            (moved_on & ~allow & (best_any != cur), A.JUMP, best_any),
        ]
        action = torch.full_like(cur, int(A.NOTHING))
        target = cur
        for cond, code, tgt in rules:
            cond = cond & act
            action = torch.where(cond, int(code), action)
            target = torch.where(cond, tgt, target)
        return action, target

    def _apply(
        self,
        action: torch.Tensor,
        target: torch.Tensor,
        pc: torch.Tensor,
        vt: torch.Tensor,
        vt_rad: torch.Tensor,
        pc_rad: torch.Tensor,
    ) -> None:
        """Carry out the decided actions of all streams at once: new experiences, new links, the new
        current experience and the restarted odometry accumulators (the kernels' ``apply``)."""
        create = (action == _CREATED[0]) | (action == _CREATED[1])
        link_new = action == int(MapAction.CREATE_LINKED)
        add_link = link_new | (action == int(MapAction.CLOSE_LOOP))
        first = (action == int(MapAction.CREATE)) & (self.current < 0) & (self.num_exps == 0)
        new_pose = self._new_experience_pose(first, vt_rad)
        link = self._new_link_geometry(link_new, vt_rad, pc_rad)
        self._grow(int((self.num_exps + create.long()).max()), int((self.num_links + add_link.long()).max()))
        self._write_experiences(create, pc, vt, new_pose)
        self._write_links(add_link, target, *link)
        self._restart_accumulators(action != int(MapAction.NOTHING), first, create, target, vt_rad, pc_rad)
        self.current = target

    def _new_experience_pose(self, first: torch.Tensor, vt_rad: torch.Tensor) -> torch.Tensor:
        """``(B, 3)`` map pose of a new experience: the current experience (or, after a teleport, the
        last current one) plus the accumulated odometry; the very first one at the origin unless
        ``exp_first_experience="odometry"``."""
        cfg, ar_b = self.config, torch.arange(self.num_streams, device=self.device)
        base_idx = torch.where(self.current >= 0, self.current, self.last_current)
        base = self.exp_pose[ar_b, base_idx.clamp(min=0)]
        base_xy = torch.where((base_idx >= 0)[:, None], base[:, :2], torch.zeros_like(base[:, :2]))
        if cfg.exp_view_angle == "injection":  # OpenRatSLAM: new experiences face the accumulated facing
            new_th = wrap_angle(self.accum_facing)
        else:  # an experience's th is the facing its view was stored at: the robot faces th + vt_rad there
            new_th = wrap_angle(self.accum_facing - vt_rad)
        new_pose = torch.stack([base_xy[:, 0] + self.accum_x, base_xy[:, 1] + self.accum_y, new_th], 1)
        if cfg.exp_first_experience == "origin":
            init = torch.tensor([0.0, 0.0, self._initial_th()], dtype=self.dtype, device=self.device)
            new_pose = torch.where(first[:, None], init.expand(self.num_streams, 3), new_pose)
        return new_pose

    def _new_link_geometry(
        self, link_new: torch.Tensor, vt_rad: torch.Tensor, pc_rad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(d, heading, facing)`` of a link from the current experience made by the accumulated
        odometry; OpenRatSLAM's loop-closure links (``exp_view_angle="injection"``) add ``pc_rad``."""
        th_cur = self.exp_pose[
            torch.arange(self.num_streams, device=self.device), self.current.clamp(min=0), 2
        ]
        if self.config.exp_view_angle == "injection":
            facing = wrap_angle(self.accum_facing + torch.where(link_new, 0.0, pc_rad) - th_cur)
        else:
            facing = wrap_angle(self.accum_facing - vt_rad - th_cur)
        d = torch.hypot(self.accum_x, self.accum_y)
        heading = wrap_angle(torch.atan2(self.accum_y, self.accum_x) - th_cur)
        return d, heading, facing

    def _write_experiences(
        self, create: torch.Tensor, pc: torch.Tensor, vt: torch.Tensor, pose: torch.Tensor
    ) -> None:
        ci = create.nonzero().squeeze(1)
        if not ci.numel():
            return
        slot = self.num_exps[ci]
        c = self.config
        self.exp_pc[ci, slot] = torch.remainder(
            pc[ci], pc.new_tensor([c.pc_dim_xy, c.pc_dim_xy, c.pc_dim_th])
        )
        self.exp_vt[ci, slot] = vt[ci]
        self.exp_pose[ci, slot] = pose[ci]
        self.num_exps = self.num_exps + create.long()

    def _write_links(
        self,
        add: torch.Tensor,
        target: torch.Tensor,
        d: torch.Tensor,
        heading: torch.Tensor,
        facing: torch.Tensor,
    ) -> None:
        li = add.nonzero().squeeze(1)
        if not li.numel():
            return
        slot = self.num_links[li]
        self.link_src[li, slot] = self.current[li]
        self.link_dst[li, slot] = target[li]
        self.link_d[li, slot] = d[li]
        self.link_heading[li, slot] = heading[li]
        self.link_facing[li, slot] = facing[li]
        self.link_dt[li, slot] = self.accum_time[li]
        self.num_links = self.num_links + add.long()

    def _restart_accumulators(
        self,
        event: torch.Tensor,
        first: torch.Tensor,
        create: torch.Tensor,
        target: torch.Tensor,
        vt_rad: torch.Tensor,
        pc_rad: torch.Tensor,
    ) -> None:
        """After a map event the odometry restarts at the new current experience, facing its th plus the
        view's angle (OpenRatSLAM: plus the injection's angle after a jump). The first experience keeps
        the odometry when it was placed by it."""
        keep = first & (self.config.exp_first_experience == "odometry")
        reset = event & ~keep
        th_new = self.exp_pose[torch.arange(self.num_streams, device=self.device), target.clamp(min=0), 2]
        zero = torch.zeros_like(self.accum_x)
        self.accum_x = torch.where(reset, zero, self.accum_x)
        self.accum_y = torch.where(reset, zero, self.accum_y)
        self.accum_time = torch.where(reset, zero, self.accum_time)
        injection = self.config.exp_view_angle == "injection"
        facing = wrap_angle(th_new + (torch.where(create, 0.0, pc_rad) if injection else vt_rad))
        self.accum_facing = torch.where(reset & (target >= 0), facing, self.accum_facing)

    def _rule_numba(
        self,
        pc: torch.Tensor,
        vt: torch.Tensor,
        vt_rad: torch.Tensor,
        pc_rad: torch.Tensor,
        allow: torch.Tensor,
        act: torch.Tensor,
    ) -> torch.Tensor:
        """The rule through :func:`~torchrl_ratslam.ratslam.cpu_kernels.experience_rule`; returns the
        ``(B,)`` actions. Storage is grown first so one more experience and link fit; the per-stream
        scalars are fresh copies (callers may hold the old tensors)."""
        self._grow(int(self.num_exps.max()) + 1, int(self.num_links.max()) + 1)
        for name in ("num_exps", "num_links", "current", "accum_x", "accum_y", "accum_facing", "accum_time"):
            self.state[name] = self.state[name].clone()
        c = self.config
        # plain tuples in the kernels' field order (numba types them faster than named tuples)
        frame = tuple(t.contiguous().numpy() for t in (pc, vt, vt_rad, pc_rad, allow, act))
        arrays = tuple(self.state[k].numpy() for k in _KERNEL_FIELDS)
        if self._rule_constants is None:  # RuleConstants; the config never changes
            self._rule_constants = (
                np.array([c.pc_dim_xy, c.pc_dim_xy, c.pc_dim_th], dtype=np.float64),
                stream_values(c, self.stream_params, "exp_delta_pc_threshold", self.num_streams).copy(),
                self._initial_th(),
                c.exp_view_angle == "injection",
                c.exp_first_experience == "odometry",
            )
        action = torch.empty(self.num_streams, dtype=torch.int64)
        cpu_kernels.experience_rule(frame, arrays, self._rule_constants, action.numpy())
        return action

    # ------------------------------------------------------------------------------------------------
    def relax(self, loops: int | None = None, mask: torch.Tensor | None = None) -> None:
        """Run ``loops`` (default ``exp_loops``) relaxation passes on the streams in ``mask`` (default all).

        :meth:`update` calls this itself; use it to settle a map further (e.g. after loading).
        """
        loops = self.config.exp_loops if loops is None else loops
        if isinstance(loops, bool) or not isinstance(loops, int) or loops < 0:
            raise ValueError(f"ExperienceMap.relax: loops = {loops!r}: expected an integer >= 0")
        if mask is None:
            mask = torch.ones(self.num_streams, dtype=torch.bool, device=self.device)
        else:
            mask = torch.as_tensor(mask, device=self.device)
            if tuple(mask.shape) != (self.num_streams,) or mask.dtype != torch.bool:
                raise ValueError(f"ExperienceMap.relax: mask: expected a ({self.num_streams},) bool tensor")
        self._relax(mask, loops)

    def _relax(self, active: torch.Tensor, loops: int | None = None) -> None:
        """Relaxation (Eq. 2.13) over all links of all active streams: degree-normalised Jacobi, or
        OpenRatSLAM's in-place Gauss-Seidel sweeps (``exp_relaxation``)."""
        loops = self.config.exp_loops if loops is None else loops
        n_links = torch.where(active, self.num_links, torch.zeros_like(self.num_links))
        Lm = int(n_links.max())
        if loops == 0 or Lm == 0:
            return
        sequential = self.config.exp_relaxation == "gauss_seidel"
        if self.backend == "numba":
            self._relax_numba(sequential, n_links, active, loops)
        elif sequential:
            self._relax_sequential(n_links, Lm, loops)
        else:
            self._relax_jacobi(active, n_links, Lm, loops)

    def _relax_numba(self, sequential: bool, n_links: torch.Tensor, active: torch.Tensor, loops: int) -> None:
        """The relaxation kernels, on a copy of the poses (callers may hold the old tensor)."""
        pose = self.exp_pose.contiguous().clone()
        links = (*(self.state[k].contiguous().numpy() for k in _LINK_FIELDS), n_links.numpy())  # LinkArrays
        kernel = cpu_kernels.relax_links_sequential if sequential else cpu_kernels.relax_links
        kernel(
            pose.numpy(), links, active.contiguous().numpy(), float(self.config.exp_correction), int(loops)
        )
        self.exp_pose = pose

    def _relax_jacobi(self, active: torch.Tensor, n_links: torch.Tensor, Lm: int, loops: int) -> None:
        """The degree-normalised Jacobi passes as tensor operations over the flattened nodes of all
        streams (see the class docstring)."""
        B, dev = self.num_streams, self.device
        Nm = int(self.num_exps.max())
        M = B * Nm  # flattened nodes; index M is a dummy node that absorbs padding links
        valid = torch.arange(Lm, device=dev)[None, :] < n_links[:, None]  # (B, Lm)
        offs = (torch.arange(B, device=dev) * Nm)[:, None]
        dummy = torch.full_like(self.link_src[:, :Lm], M)
        gsrc = torch.where(valid, self.link_src[:, :Lm] + offs, dummy).reshape(-1)
        gdst = torch.where(valid, self.link_dst[:, :Lm] + offs, dummy).reshape(-1)
        L = gsrc.numel()
        idx = torch.cat([gsrc, gdst])  # (2L,)
        deg = torch.zeros(M + 1, dtype=self.dtype, device=dev).index_add_(
            0, idx, torch.ones(2 * L, dtype=self.dtype, device=dev)
        )
        node_scale = self.config.exp_correction / deg.clamp(min=1.0)  # (M+1,)
        # per-link scales: the source end moves by +alpha/deg * error, the destination end by -alpha/deg
        scale = node_scale.index_select(0, idx).reshape(2, L)  # (source ends, destination ends)
        scale[1].neg_()
        d = self.link_d[:, :Lm].reshape(-1)
        heading = self.link_heading[:, :Lm].reshape(-1)
        facing = self.link_facing[:, :Lm].reshape(-1)
        # poses in (3, M + 1) column layout: gathers/scatters along dim 1 are contiguous per row.
        P = torch.zeros(3, M + 1, dtype=self.dtype, device=dev)
        P[:, :M] = self.exp_pose[:, :Nm].reshape(M, 3).T
        # preallocated buffers and their views (keeps the per-pass op count and allocations low)
        G = P.new_empty(3, 2 * L)
        gi, gj = G[:, :L], G[:, L:]
        th_i = gi[2]
        err = P.new_empty(3, L)
        ef = err[2]
        # err -= coef * trig in one op: rows (d, d, facing) * (cos, sin, 1) of th_i + heading
        coef = torch.stack([d, d, facing])  # (3, L)
        trig = P.new_ones(3, L)
        cos_row, sin_row = trig[0], trig[1]
        ang, tmp, corr = P.new_empty(L), P.new_empty(L), P.new_empty(3, 2 * L)
        corr_ends = corr.view(3, 2, L)  # corrections of the source ends, then of the destination ends
        inv_two_pi = 1.0 / _TWO_PI
        for _ in range(loops):
            torch.index_select(P, 1, idx, out=G)  # source ends, then destination ends
            torch.sub(gj, gi, out=err)
            torch.add(th_i, heading, out=ang)
            torch.cos(ang, out=cos_row)
            torch.sin(ang, out=sin_row)
            # x, y errors p_j - p_i - d (cos, sin)(th_i + heading); facing error th_j - th_i - facing
            err.addcmul_(coef, trig, value=-1.0)
            torch.mul(ef, inv_two_pi, out=tmp)  # wrap the facing error to [-pi, pi]
            ef.sub_(tmp.round_(), alpha=_TWO_PI)
            torch.mul(err[:, None, :], scale, out=corr_ends)
            P.index_add_(1, idx, corr)
        P[2] = wrap_angle(P[2])
        poses = P[:, :M].T.reshape(B, Nm, 3)
        keep = active[:, None, None]
        self.exp_pose[:, :Nm] = torch.where(keep, poses, self.exp_pose[:, :Nm])

    def _relax_sequential(self, n_links: torch.Tensor, Lm: int, loops: int) -> None:
        """OpenRatSLAM's Gauss-Seidel passes on the tensor path (see
        :func:`~torchrl_ratslam.ratslam.cpu_kernels.relax_links_sequential`): one link of every stream
        at a time, links ordered by source experience then creation; streams are vectorised."""
        B, dev = self.num_streams, self.device
        ar = torch.arange(B, device=dev)
        pos = torch.arange(Lm, device=dev)[None, :]
        valid = pos < n_links[:, None]  # (B, Lm)
        key = torch.where(valid, self.link_src[:, :Lm] * Lm + pos, torch.iinfo(torch.int64).max)
        order = key.argsort(dim=1)
        src, dst = self.link_src.gather(1, order), self.link_dst.gather(1, order)
        links = (self.link_d, self.link_heading, self.link_facing)
        d, heading, facing = (t[:, :Lm].gather(1, order) for t in links)
        valid = valid.gather(1, order)
        alpha = self.config.exp_correction
        P = self.exp_pose.clone()
        for _ in range(loops):
            for k in range(Lm):
                i, j, ok = src[:, k], dst[:, k], valid[:, k, None]
                pi, pj = P[ar, i], P[ar, j]  # (B, 3)
                ang = pi[:, 2] + heading[:, k]
                ex = pj[:, 0] - (pi[:, 0] + d[:, k] * torch.cos(ang))
                ey = pj[:, 1] - (pi[:, 1] + d[:, k] * torch.sin(ang))
                df = wrap_angle(pj[:, 2] - (pi[:, 2] + facing[:, k]))
                err = torch.stack([ex, ey, df], 1) * alpha
                new_i, new_j = pi + err, pj - err
                new_i[:, 2], new_j[:, 2] = wrap_angle(new_i[:, 2]), wrap_angle(new_j[:, 2])
                P[ar, i] = torch.where(ok, new_i, pi)
                P[ar, j] = torch.where(ok, new_j, P[ar, j])
        self.exp_pose = P

    # ------------------------------------------------------------------------------------------------
    def clear(self, mask: torch.Tensor) -> None:
        """Empty the maps of the masked streams ``(B,)`` bool (experiences, links, accumulators)."""
        m = torch.as_tensor(mask, device=self.device)
        if tuple(m.shape) != (self.num_streams,) or m.dtype != torch.bool:
            raise ValueError(f"ExperienceMap.clear: mask: expected a ({self.num_streams},) bool tensor")
        kept = ("exp_pc", "exp_pose", "link_src", "link_dst", "link_d", "link_heading", "link_facing")
        kept += ("link_dt", "last_action")  # unused slots keep stale values; counts say what is valid
        self.state.reset_streams(m, tuple(k for k in STATE_SPEC.fields if k not in kept))
        self.accum_facing = torch.where(
            m, torch.full_like(self.accum_facing, self._initial_th()), self.accum_facing
        )

    def teleport(self, mask: Any) -> None:
        """For streams in ``mask (B,)`` bool: forget the current experience and zero the accumulators.

        The next :meth:`update` of such a stream makes no link across the teleport: it jumps to the
        closest experience of the seen template, or creates an unlinked experience at the last current
        pose plus the odometry accumulated after the teleport. ``accum_facing`` is reset to the last
        current experience's th (zero change of facing).
        """
        m = torch.as_tensor(mask, device=self.device)
        if tuple(m.shape) != (self.num_streams,) or m.dtype != torch.bool:
            raise ValueError(f"ExperienceMap.teleport: mask: expected a ({self.num_streams},) bool tensor")
        ar_b = torch.arange(self.num_streams, device=self.device)
        had = m & (self.current >= 0)
        self.last_current = torch.where(had, self.current, self.last_current)
        th_last = self.exp_pose[ar_b, self.last_current.clamp(min=0), 2]
        facing = torch.where(self.last_current >= 0, th_last, torch.full_like(th_last, self._initial_th()))
        zero = torch.zeros_like(self.accum_x)
        self.accum_x = torch.where(m, zero, self.accum_x)
        self.accum_y = torch.where(m, zero, self.accum_y)
        self.accum_time = torch.where(m, zero, self.accum_time)
        self.accum_facing = torch.where(m, facing, self.accum_facing)
        self.current = torch.where(m, torch.full_like(self.current, -1), self.current)

    # ------------------------------------------------------------------------------------------------
    # read-outs
    def _check_stream(self, stream: int) -> int:
        if (
            isinstance(stream, bool)
            or not isinstance(stream, int | np.integer)
            or not 0 <= stream < self.num_streams
        ):
            raise ValueError(
                f"ExperienceMap: stream = {stream!r}: expected an integer in [0, {self.num_streams})"
            )
        return int(stream)

    def poses(self, stream: int = 0) -> torch.Tensor:
        """Map poses ``(n, 3)`` (x, y, th) of stream ``stream``'s experiences (a copy)."""
        s = self._check_stream(stream)
        return self.exp_pose[s, : int(self.num_exps[s])].clone()

    def links(self, stream: int = 0) -> torch.Tensor:
        """Links ``(m, 2)`` int64 (source, destination) of stream ``stream`` (a copy)."""
        s = self._check_stream(stream)
        m = int(self.num_links[s])
        return torch.stack([self.link_src[s, :m], self.link_dst[s, :m]], 1).clone()

    def _graph(self, stream: int, weight: str) -> tuple[csr_matrix, int]:
        if weight not in ("distance", "time"):
            raise ValueError(f"ExperienceMap: weight = {weight!r}: expected 'distance' or 'time'")
        s = self._check_stream(stream)
        n, m = int(self.num_exps[s]), int(self.num_links[s])
        src = self.link_src[s, :m].cpu().numpy()
        dst = self.link_dst[s, :m].cpu().numpy()
        w = (self.link_d if weight == "distance" else self.link_dt)[s, :m].to(torch.float64).cpu().numpy()
        a, b, ww = np.concatenate([src, dst]), np.concatenate([dst, src]), np.concatenate([w, w])
        keep = a != b
        a, b, ww = a[keep], b[keep], ww[keep]
        # parallel links (i->j twice, or i->j and j->i): keep the lightest; csr would sum duplicates
        order = np.lexsort((ww, b, a))
        a, b, ww = a[order], b[order], ww[order]
        first = np.ones(a.shape[0], dtype=bool)
        first[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1])
        a, b, ww = a[first], b[first], ww[first]
        # zero-weight edges must stay edges: csgraph treats explicit zeros of a sparse matrix as edges
        g = csr_matrix((ww, (a, b)), shape=(n, n))
        return g, n

    def _check_node(self, name: str, v: int, n: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v < n:
            raise ValueError(f"ExperienceMap: {name} = {v!r}: expected an experience id in [0, {n})")
        return int(v)

    def distances_from(self, stream: int, src: int, weight: str = "distance") -> torch.Tensor:
        """Shortest-path lengths ``(n,)`` float64 from ``src`` to every experience (inf: unreachable).

        Links are usable in both directions; ``weight`` is ``"distance"`` (link_d) or ``"time"`` (link_dt).
        """
        g, n = self._graph(stream, weight)
        src = self._check_node("src", src, n)
        dist = dijkstra(g, directed=True, indices=src)
        return torch.from_numpy(np.asarray(dist, dtype=np.float64))

    def shortest_path(self, stream: int, src: int, dst: int, weight: str = "distance") -> list[int]:
        """Experience ids on a shortest path ``src -> ... -> dst`` (Dijkstra); ``[]`` if unreachable."""
        g, n = self._graph(stream, weight)
        src = self._check_node("src", src, n)
        dst = self._check_node("dst", dst, n)
        dist, pred = dijkstra(g, directed=True, indices=src, return_predecessors=True)
        if not np.isfinite(dist[dst]):
            return []
        path = [dst]
        while path[-1] != src:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def plot(self, stream: int = 0, ax: Any = None) -> Any:
        """Draw stream ``stream``'s experiences (dots, current one ringed) and links: ``(fig, ax)``."""
        from torchrl_ratslam.plotting import FigAx, draw_experience_map, figure_and_axes

        s = self._check_stream(stream)
        fig, ax = figure_and_axes(ax, figsize=(5, 5))
        p = self.poses(s).to(torch.float64).cpu().numpy()
        e = self.links(s).cpu().numpy()
        draw_experience_map(ax, p, e, current=int(self.current[s]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"experience map, stream {s}: {p.shape[0]} experiences, {e.shape[0]} links")
        return FigAx(fig, ax)

    # ------------------------------------------------------------------------------------------------
    # persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """All state as tensors only, trimmed to the largest per-stream counts (copies)."""
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Replace the state by ``state`` (from :meth:`state_dict`); validates everything first.

        Raises ``ValueError`` naming the offending key on a missing key, a wrong shape or dtype, or
        an out-of-range count or index (checked against :data:`STATE_SPEC`); the map is unchanged then.
        Float tensors are cast to ``dtype``; stored cells are wrapped onto the grid.
        """
        self.state.load_state_dict(state, where="ExperienceMap.load_state_dict")
        c = self.config
        self.exp_pc = torch.remainder(
            self.exp_pc, self.exp_pc.new_tensor([c.pc_dim_xy, c.pc_dim_xy, c.pc_dim_th])
        )

    def clone(self) -> ExperienceMap:
        """An independent deep copy (same config, device, dtype and capacities)."""
        other = ExperienceMap.__new__(ExperienceMap)
        other.__dict__.update(self.__dict__)
        other.state = self.state.clone()
        return other

    def __repr__(self) -> str:
        return (
            f"ExperienceMap(batch_size={self.num_streams}, experiences={self.num_exps.tolist()}, "
            f"links={self.num_links.tolist()}, device={self.device}, dtype={self.dtype})"
        )
