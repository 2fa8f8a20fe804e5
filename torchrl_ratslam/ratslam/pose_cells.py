"""Pose cell network: a 3-D continuous attractor network over (x, y, theta), batched over B streams.

Axis convention: ``activity[b, x, y, th]``. Theta layer ``k`` encodes heading ``k * 2*pi / pc_dim_th``
measured counter-clockwise from the +x axis, and path integration moves layer ``k`` along
``(cos, sin)`` of that heading in (x, y) index space (OpenRatSLAM mirrors x/y; we do not). All three
axes wrap around.

One :meth:`PoseCellNetwork.step` is, in this order:

1. view-cell injection (:meth:`on_view_template`, called first by :class:`~torchrl_ratslam.ratslam.RatSLAM`),
2. attractor dynamics: excitation ``P <- K_e * P``, inhibition ``P <- P - K_i * P``, global inhibition
   ``P <- max(P - pc_global_inhib, 0)``, normalisation to sum 1,
3. path integration: rotation along theta, then translation of each theta layer along its heading
   (rotate-then-translate is the order OpenRatSLAM's experience map integrates odometry in; a maze step
   that turns and drives in one frame is then integrated correctly); with
   ``pc_path_integration_order="translate_rotate"`` OpenRatSLAM's pose-cell order, translation first.
   Both moves cost constant time per frame whatever the odometry: the translation is clipped to
   ``pc_max_cells_per_frame`` cells (default ``pc_dim_xy``, one lap of the torus; a faster frame is a
   sensor glitch and warns once per network), and the rotation is reduced modulo ``pc_dim_th`` (whole
   turns, an exact reduction),
4. packet centre: argmax, wrapped +-``pc_cells_to_avg`` window, circular mean per axis in OpenRatSLAM's
   form (cell ``k`` at angle ``(k + 1) 2 pi / n``, one cell subtracted after ``atan2``).

``docs/fidelity.md`` compares all of this with OpenRatSLAM's own output.

Both Gaussian kernels are exactly separable, so each 3-D circular convolution is three 1-D circular
convolutions, applied as small banded circulant matrix products along x, y and theta (six matrix
products per step instead of a dense 7^3 / 5^3 stencil; equal to the dense convolution up to float
rounding). On large grids
(``method="auto"`` and more than 40,000 cells) the whole step runs on the sub-torus around the active
packet that holds all non-zero activity plus the distance the step can spread it (activity outside the
packet is exactly zero after global inhibition), which gives the same result as the full grid at a
fraction of the cost.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig, PoseCellNetwork
    >>> pc = PoseCellNetwork(RatSLAMConfig.from_preset("irat"), batch_size=2)
    >>> centre = pc.step(vtrans=torch.tensor([0.015, 0.0]), vrot=torch.zeros(2), dt=torch.ones(2))
    >>> centre.shape, round(float(pc.activity[0].sum()), 5)
    (torch.Size([2, 3]), 1.0)
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from torchrl_ratslam.ratslam import cpu_kernels
from torchrl_ratslam.ratslam.config import RatSLAMConfig, check_stream_params, stream_values
from torchrl_ratslam.ratslam.cpu_kernels import pose_cells as pc_kernels
from torchrl_ratslam.state import Field, StateSpec, state_fields

__all__ = ["STATE_SPEC", "PoseCellNetwork", "gaussian_kernel_1d", "circulant"]

_SPARSE_MIN_CELLS = 40_000
_ROLL_MAX_CELLS = 40_000  # up to this many cells a rolled copy is cheaper than shifted-slice updates


def gaussian_kernel_1d(width: int, std: float, dtype=torch.float64) -> torch.Tensor:
    """Normalised 1-D Gaussian ``exp(-d^2 / (2 std^2))``, ``d = -width//2 .. width//2``: (width,)."""
    d = torch.arange(width, dtype=torch.float64) - width // 2
    w = torch.exp(-(d**2) / (2.0 * std**2))
    return (w / w.sum()).to(dtype)


def circulant(kernel: torch.Tensor, n: int) -> torch.Tensor:
    """``(n, n)`` matrix ``C`` with ``(C @ v)[i] = sum_d kernel[d + h] * v[(i + d) mod n]``, ``h = len//2``:
    circular correlation with a symmetric kernel (= convolution). Taps that wrap onto the same cell add."""
    width = kernel.numel()
    h = width // 2
    C = torch.zeros(n, n, dtype=torch.float64)
    rows = torch.arange(n)[:, None].expand(n, width)
    cols = (torch.arange(n)[:, None] + torch.arange(width)[None, :] - h) % n
    C.index_put_((rows.reshape(-1), cols.reshape(-1)), kernel.to(torch.float64).repeat(n), accumulate=True)
    return C


STATE_SPEC = StateSpec(
    "PoseCellNetwork",
    {
        "activity": Field(
            ("B", "X", "Y", "TH"), cast=False, low=0.0, doc="pose-cell activity, sums to 1 per stream"
        ),
        "centre": Field(("B", 3), cast=False, doc="packet centre (x, y, th) in cells after the last step"),
        "vt_cell": Field(
            ("B", "T", 3), cast=False, doc="packet centre stored when each view template was new"
        ),
        "vt_decay": Field(("B", "T"), cast=False, low=0.0, doc="decay of each view template's injection"),
        "num_vt": Field(("B",), "int64", count_of="T", doc="view templates registered per stream"),
        "current_vt": Field(
            ("B",), "int64", fill=-1, minimum=-1, index_of="num_vt", doc="the last template seen (-1: none)"
        ),
        "vt_delta_rad": Field(
            ("B",),
            "float64",
            optional=True,
            cast=False,
            doc="relative angle (rad) of the last view injection (absent from map files written before it)",
        ),
        "injected": Field(("B",), saved=False, doc="energy injected by the last view template (per frame)"),
    },
    slots={"T": "num_vt"},
)


@state_fields(STATE_SPEC)
class PoseCellNetwork:
    """Batched 3-D pose cell attractor network with view-cell injection.

    Args:
        config: RatSLAM parameters (``pc_*``, ``vt_active_decay``, ``pc_vt_restore``).
        batch_size: number of independent streams B.
        device, dtype: where and in which precision the activity lives (float32 default).
        method: ``"full"`` (full grid every step), or ``"auto"`` (sub-torus around the packet on large grids).
        backend: ``"auto"`` (compiled numba kernels on the CPU, tensor operations elsewhere), ``"numba"``
            or ``"torch"``; see :mod:`torchrl_ratslam.ratslam.cpu_kernels`. Both give the same results up
            to float rounding. The choice is one engine object (:class:`_NumbaEngine` or
            :class:`_TensorEngine`) that runs the frames, the packet read-out and the view-cell injection.
        stream_params: optional per-stream ``pc_vt_inject_energy`` and ``pc_cell_x_size`` (``{key: B
            values}``, see :func:`~torchrl_ratslam.ratslam.config.check_stream_params`): each stream
            injects, and turns metres into cells, with its own value.

    State (:data:`STATE_SPEC`, in :attr:`state`, each field also an attribute): ``activity (B, X, Y,
    TH)``, ``centre (B, 3)`` (x, y, th in cells), view-template associations ``vt_cell (B, T, 3)`` (cell
    stored at template creation), ``vt_decay (B, T)``, ``num_vt (B,)``, ``current_vt (B,)``,
    ``vt_delta_rad (B,)`` and, not saved, ``injected (B,)``.

    Example:
        >>> import torch
        >>> from torchrl_ratslam.ratslam import RatSLAMConfig, PoseCellNetwork
        >>> pc = PoseCellNetwork(RatSLAMConfig(), batch_size=1)
        >>> for _ in range(10):
        ...     c = pc.step(vtrans=torch.tensor([1.0]), vrot=torch.tensor([0.0]), dt=torch.tensor([1.0]))
        >>> round(float(c[0, 0]))  # the packet sits in layer 18 (heading pi): x went from 10 to 0
        0
    """

    def __init__(
        self,
        config: RatSLAMConfig,
        batch_size: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        method: str = "auto",
        capacity: int = 64,
        backend: str = "auto",
        stream_params: dict | None = None,
    ) -> None:
        if method not in ("auto", "full"):
            raise ValueError(f"PoseCellNetwork: method={method!r}, expected 'auto' or 'full'")
        if int(batch_size) < 1:
            raise ValueError(f"PoseCellNetwork: batch_size={batch_size}, expected >= 1")
        self.config = config
        self.num_streams = int(batch_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.method = method
        self.backend = cpu_kernels.resolve_backend(backend, self.device, "PoseCellNetwork")
        self.stream_params = check_stream_params(config, stream_params, self.num_streams, "PoseCellNetwork")
        # the config's float, or (B,) per stream: the energy in the activity dtype (a float is rounded to it
        # by the product, so one stream's entry acts exactly as its float), the cell size in float64
        self._energy = self._per_stream("pc_vt_inject_energy", dtype)
        self._cell_size = self._per_stream("pc_cell_x_size", torch.float64)
        X, TH = config.pc_dim_xy, config.pc_dim_th
        self.shape = (X, X, TH)
        self._ke = gaussian_kernel_1d(config.pc_w_e_dim, config.pc_w_e_var)
        self._ki = gaussian_kernel_1d(config.pc_w_i_dim, config.pc_w_i_var)
        self._circ_cache: dict[tuple[str, int], torch.Tensor] = {}
        self._consts: dict | None = None
        self._centre_stale = False  # only inside step_many: the centre is read out after its last frame
        self._translate_first = config.pc_path_integration_order == "translate_rotate"
        self._max_cells = _translation_cap(config)
        self._clip_warned = False  # the one-time warning of a clipped translation (:meth:`_cells`)
        sizes = {"X": X, "Y": X, "TH": TH, "T": max(1, int(capacity))}
        self.state = STATE_SPEC.allocate(self.num_streams, sizes, dtype, self.device)
        self.reset()
        self._engine = _NumbaEngine(self) if self.backend == "numba" else _TensorEngine(self)

    def _per_stream(self, key: str, dtype: torch.dtype) -> float | torch.Tensor:
        """``key``'s value: the config's float, or its ``(B,)`` per-stream values as a tensor of ``dtype``."""
        if key not in self.stream_params:
            return getattr(self.config, key)
        return torch.from_numpy(self.stream_params[key].copy()).to(self.device, dtype)

    # ------------------------------------------------------------------------------------------ state
    def reset(self, mask: torch.Tensor | None = None, cell: torch.Tensor | None = None) -> None:
        """Put a single unit of activity at ``cell (B, 3)`` (default the grid centre) for masked streams."""
        X, _, TH = self.shape
        if cell is None:
            cell = torch.tensor([X // 2, X // 2, TH // 2], device=self.device).expand(self.num_streams, 3)
        cell = cell.to(self.device).long() % torch.tensor(self.shape, device=self.device)
        mask = (
            torch.ones(self.num_streams, dtype=torch.bool, device=self.device)
            if mask is None
            else mask.to(self.device)
        )
        fresh = torch.zeros_like(self.activity)
        fresh[torch.arange(self.num_streams, device=self.device), cell[:, 0], cell[:, 1], cell[:, 2]] = 1.0
        self.activity = torch.where(mask[:, None, None, None], fresh, self.activity)
        self.centre = torch.where(mask[:, None], cell.to(self.dtype), self.centre)

    def clear(self, mask: torch.Tensor) -> None:
        """Masked streams (B,) forget their view-template associations and restart at the grid centre."""
        self.reset(mask)
        self.state.reset_streams(mask, ("num_vt", "current_vt", "vt_delta_rad", "injected"))

    def state_dict(self) -> dict[str, torch.Tensor]:
        """All state as tensors (view-template tables trimmed to the largest count)."""
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict`; validates every key before changing anything. ``vt_delta_rad``
        may be absent (map files written before it existed): it is then 0."""
        self.state.load_state_dict(state, where="PoseCellNetwork.load_state_dict")

    # ---------------------------------------------------------------------------------- view cells
    def _grow_vt(self, needed: int) -> None:
        """Room for ``needed`` view templates per stream (the tables double until they fit)."""
        if needed > self.vt_decay.shape[1]:
            self.state.grow("T", needed)

    def on_view_template(
        self, vt_id: torch.Tensor, vt_rad: torch.Tensor, active: torch.Tensor | None = None
    ) -> None:
        """Register this frame's template ``vt_id (B,)`` seen at relative angle ``vt_rad (B,)`` (rad).

        OpenRatSLAM's ``on_view_template``, per stream:

        * a template id equal to the stream's template count is new: it stores the current centre and
          decay ``vt_active_decay``;
        * a known template ``vt`` injects only if it is not among the ``pc_vt_recent_exclusion`` (10)
          most recent templates, tested as OpenRatSLAM's unsigned ``vt < size() - 10``: with fewer than
          10 templates the subtraction wraps and every template injects, with exactly 10 none does.
          Inside that test the same template twice in a row first adds ``vt_active_decay`` to its decay,
          then ``pc_vt_inject_energy * (30 - exp(1.2 * decay)) / 30`` (if positive) is added at the
          template's stored cell (coordinates truncated to integers), theta shifted by ``vt_rad``;
          :attr:`vt_delta_rad` remembers that ``vt_rad`` (the experience map corrects the packet's
          theta by it) and :attr:`injected` the energy;
        * then every template's decay drops by ``pc_vt_restore`` (floor ``vt_active_decay``).

        Streams with ``active`` False are left untouched. An active stream's id must be a known
        template or the next new one (``0 <= vt_id <= num_vt``), else ``ValueError`` and nothing changes.
        """
        active = (
            torch.ones(self.num_streams, dtype=torch.bool, device=self.device) if active is None else active
        )
        active = active.to(self.device)
        vt_id = vt_id.to(self.device).long()
        num_vt = self.num_vt
        self._check_view_template(vt_id, active, num_vt)
        is_new = active & (vt_id == num_vt)
        self._grow_vt(int((num_vt + is_new.long()).max()))
        self._engine.view_template(vt_id, vt_rad, active, is_new)

    @staticmethod
    def _check_view_template(vt_id: torch.Tensor, active: torch.Tensor, num_vt: torch.Tensor) -> None:
        """``ValueError`` unless every active stream's ``vt_id`` is in ``[0, num_vt]``."""
        bad = active & ((vt_id < 0) | (vt_id > num_vt))
        if bool(bad.any()):
            b = int(bad.nonzero()[0, 0])
            raise ValueError(
                f"PoseCellNetwork.on_view_template: vt_id[{b}] = {int(vt_id[b])}: expected a known template "
                f"id or the next new one, in [0, {int(num_vt[b])}]"
            )

    def _vt_store(self, ar: torch.Tensor, safe: torch.Tensor, is_new: torch.Tensor) -> None:
        """Tensor path of :meth:`on_view_template`, step 1: a new template (``is_new``, table row
        ``safe``) remembers where the packet is and starts at decay ``vt_active_decay``."""
        cell_now = self.vt_cell[ar, safe]
        self.vt_cell[ar, safe] = torch.where(is_new[:, None], self.centre, cell_now)
        self.vt_decay[ar, safe] = torch.where(
            is_new,
            torch.full_like(self.vt_decay[ar, safe], self.config.vt_active_decay),
            self.vt_decay[ar, safe],
        )
        self.num_vt = self.num_vt + is_new.long()

    def _vt_inject(self, vt_id, vt_rad, ar, safe, known, active) -> None:
        """Step 2: a ``known`` template outside the recent window: decay bookkeeping, then the energy
        injection at its stored cell (theta shifted by ``vt_rad``)."""
        cfg = self.config
        excl = cfg.pc_vt_recent_exclusion
        old_enough = known & ((self.num_vt < excl) | (vt_id < self.num_vt - excl))
        repeat = old_enough & (vt_id == self.current_vt)
        # the increment in the network's dtype: torch.where with two Python numbers makes a float32 tensor,
        # which rounded e.g. 0.1 to 0.10000000149 in float64 networks (the numba kernel adds it exactly)
        dec = self.vt_decay[ar, safe] + repeat.to(self.dtype) * cfg.vt_active_decay
        self.vt_decay[ar, safe] = torch.where(old_enough, dec, self.vt_decay[ar, safe])
        energy = self._energy * (30.0 - torch.exp(1.2 * dec)) / 30.0
        inject = old_enough & (energy > 0)
        cell = self.vt_cell[ar, safe]
        TH = self.shape[2]
        rad = vt_rad.to(self.device, self.dtype)
        th = torch.remainder(cell[:, 2] + rad / (2 * math.pi) * TH, TH)
        ix = cell[:, 0].long() % self.shape[0]
        iy = cell[:, 1].long() % self.shape[1]
        ith = th.long() % TH
        add = torch.where(inject, energy, torch.zeros_like(energy))
        self.activity.index_put_((ar, ix, iy, ith), add, accumulate=True)
        self.vt_delta_rad = torch.where(inject, vt_rad.to(self.device, torch.float64), self.vt_delta_rad)
        self.injected = torch.where(active, add, self.injected)

    def _vt_restore(self, vt_id: torch.Tensor, active: torch.Tensor) -> None:
        """Step 3: every decay of an active stream drops by ``pc_vt_restore`` (floor
        ``vt_active_decay``); ``vt_id`` becomes the current template."""
        cfg = self.config
        n = self.vt_decay.shape[1]
        valid = torch.arange(n, device=self.device)[None, :] < self.num_vt[:, None]
        restored = torch.clamp(self.vt_decay - cfg.pc_vt_restore, min=cfg.vt_active_decay)
        self.vt_decay = torch.where(valid & active[:, None], restored, self.vt_decay)
        self.current_vt = torch.where(active, vt_id, self.current_vt)

    # ---------------------------------------------------------------------------------- dynamics
    def step(
        self, vtrans: torch.Tensor, vrot: torch.Tensor, dt: torch.Tensor, active: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Attractor dynamics then path integration for speeds ``vtrans`` (m/s), ``vrot`` (rad/s)
        over ``dt`` (s), each (B,). Streams with ``active`` (B,) False keep their state.
        Returns the packet centre ``(B, 3)`` in cells. A translation of more than
        ``pc_max_cells_per_frame`` cells (default ``pc_dim_xy``) is clipped to it, with a one-time
        warning (:meth:`_cells`): a frame costs constant time whatever the odometry."""
        trans, rot = self._cells(vtrans, vrot, dt)
        return self._run(trans[:, None], rot[:, None], active)

    def step_many(
        self, vtrans: torch.Tensor, vrot: torch.Tensor, dt: torch.Tensor, active: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``F`` consecutive :meth:`step` calls for speeds ``vtrans``, ``vrot`` and ``dt``, each (B, F).

        Gives exactly the state of ``F`` calls of :meth:`step`; the packet centre is read out only after
        the last frame (a frame whose activity dies re-seeds at the centre of its input, as :meth:`step`
        does). Returns the final centre ``(B, 3)``. Streams with ``active`` (B,) False keep their state."""
        trans, rot = self._cells(vtrans, vrot, dt)
        return self._run(trans, rot, active)

    def _run(
        self, trans: torch.Tensor, rot: torch.Tensor, active: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The frames of ``trans``, ``rot (B, F)`` (float64 cells), then the packet read-out; streams with
        ``active (B,)`` False keep their activity and centre. The compiled engine steps only the active
        streams; the tensor engine steps all and puts the inactive ones back (:meth:`_run_masked`)."""
        if trans.shape[1] == 0:
            return self.centre
        if active is not None and not bool(active.all()):
            return self._run_masked(trans, rot, active.to(self.device))
        centre = self._engine.advance(trans, rot)
        self.centre = self._engine.centre(self.activity) if centre is None else centre
        self._centre_stale = False
        return self.centre

    def _run_masked(self, trans: torch.Tensor, rot: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """:meth:`_run` for the ``active (B,)`` streams only: one call of the engine's
        ``advance_streams`` where it can leave streams out (the compiled one: the paused streams of a batch
        cost nothing), else frame by frame on all streams, putting the inactive ones back after each."""
        centre = self._engine.advance_streams(trans, rot, active)
        if centre is None:
            for f in range(trans.shape[1]):
                old_a, old_c = self.activity, self.centre
                self._run(trans[:, f : f + 1], rot[:, f : f + 1])
                self.activity = torch.where(active[:, None, None, None], self.activity, old_a)
                self.centre = torch.where(active[:, None], self.centre, old_c)
            return self.centre
        self.centre = centre
        self._centre_stale = False
        return self.centre

    def _frame(self, trans: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """The activity after one frame (``trans``, ``rot (B,)`` float64 cells): on large grids on the
        sub-torus around the packet (:meth:`_packet_region`, stepped by the engine's ``block``), else,
        or when a stream's activity died there, on the full grid (re-seeding dead streams)."""
        if self._use_sparse():
            region = self._packet_region(trans, rot)
            if region is not None:
                flat, th_index = region
                sub = self._engine.block(torch.take(self.activity, flat), trans, rot, th_index)
                if sub is not None:
                    P = torch.zeros_like(self.activity)
                    P.view(-1).index_copy_(0, flat.reshape(-1), sub.reshape(-1))
                    return P
        return self._advance(self.activity, trans, rot, self._tables()["th_index"], allow_reseed=True)

    def _cells(self, vtrans: torch.Tensor, vrot: torch.Tensor, dt: torch.Tensor):
        """Translation and rotation in cells (float64, same shape as the inputs), bounded so that a frame
        costs constant time on both backends:

        * the translation is clipped to ``[-cap, cap]``, ``cap = pc_max_cells_per_frame`` (default
          ``pc_dim_xy``), with a one-time ``RuntimeWarning`` per network; a speed within the cap is
          returned bit for bit (a frame then takes ``ceil(|trans|) <= ceil(cap)`` one-cell sub-steps);
        * the rotation is reduced modulo ``pc_dim_th`` by ``fmod`` (exact: it subtracts whole turns, so
          the floor and the fraction that :meth:`_rotate` and the kernels use shift by whole turns only);
          rotations below one turn are unchanged."""
        cfg = self.config
        dt64 = dt.to(self.device, torch.float64)
        # out of place: ``.to`` returns the caller's own tensor when it already is float64 on this device
        size = self._cell_size
        if isinstance(size, torch.Tensor):  # per stream: (B,) against (B,) or (B, F) speeds
            size = size.reshape(-1, *([1] * (vtrans.dim() - 1)))
        trans = vtrans.to(self.device, torch.float64) * dt64 / size
        rot = vrot.to(self.device, torch.float64) * dt64 / cfg.pc_c_size_th
        cap = self._max_cells
        if not self._clip_warned and trans.numel() and float(trans.abs().max()) > cap:
            self._clip_warned = True
            warnings.warn(
                f"PoseCellNetwork: a translation of {float(trans.abs().max()):.6g} cells in one frame "
                f"exceeds pc_max_cells_per_frame = {cap:g} cells; clipped to {cap:g} (an implausible "
                "odometry value; this warning is shown once per network)",
                RuntimeWarning,
                stacklevel=3,
            )
        return trans.clamp(-cap, cap), torch.fmod(rot, self.shape[2])

    def _use_sparse(self) -> bool:
        X, Y, TH = self.shape
        return self.method == "auto" and X * Y * TH > _SPARSE_MIN_CELLS

    def _packet_region(self, trans: torch.Tensor, rot: torch.Tensor):
        """A sub-torus (same extent for every stream, centred on each stream's argmax) holding all
        non-zero activity plus the margin the step can spread it by, as ``(flat, th_index)``: the flat
        indices ``(B, sx, sy, st)`` of its cells into ``activity`` and the theta layer of each of its
        theta slots ``(B, st)``; or ``None`` when it would cover the full grid.

        The extent is measured exactly on the per-axis slab maxima: every positive cell lies within
        ``e_a`` cells (circularly) of the argmax along axis ``a``, where ``e_a`` is the farthest
        positive slab of that axis. The sub-torus spans ``e_a + margin + shift`` cells either side
        (``margin``: kernel half-widths; ``shift``: the path integration distance); an axis it would
        wrap onto itself is taken whole. All activity the step creates then lies inside it, and the
        circular convolutions on it equal those on the full grid."""
        B = self.num_streams
        X, Y, TH = self.shape
        margin = self.config.pc_w_e_dim // 2 + self.config.pc_w_i_dim // 2
        shift_xy = int(math.ceil(float(trans.abs().max()))) + 1
        shift_th = int(math.ceil(float(rot.abs().max()))) + 1
        pad = (margin + shift_xy, margin + shift_xy, margin + shift_th)
        if all(2 * p + 1 >= n for p, n in zip(pad, self.shape, strict=True)):
            return None
        P = self.activity
        m = P.amax(dim=3)  # (B, X, Y)
        cell = self._argmax_cell(P, m)
        th_full = 2 * pad[2] + 1 >= TH
        slabs = [m.amax(dim=2), m.amax(dim=1)]  # (B, X), (B, Y)
        slabs.append(torch.zeros_like(P[:, 0, 0]) if th_full else P.reshape(B, X * Y, TH).amax(dim=1))
        t = self._tables()
        d = torch.remainder(t["pos"] - cell.index_select(1, t["axis"]), t["n"])  # (B, X+Y+TH)
        dist = torch.where(torch.cat(slabs, dim=1) > 0, torch.minimum(d, t["n"] - d), 0)
        ext = torch.stack([dist[:, :X].amax(), dist[:, X : X + Y].amax(), dist[:, X + Y :].amax()])
        sizes = [
            n if 2 * (e + p) + 1 >= n or (a == 2 and th_full) else 2 * (e + p) + 1
            for a, (n, e, p) in enumerate(zip(self.shape, ext.tolist(), pad, strict=True))
        ]
        if sizes == list(self.shape):
            return None
        idx = []
        for a, (n, s) in enumerate(zip(self.shape, sizes, strict=True)):
            if s == n:
                idx.append(t["arange"][a][None, :].expand(B, n))
            else:
                idx.append(torch.remainder(cell[:, a : a + 1] + (t["arange"][a][:s] - s // 2), n))
        stride = (Y * TH, TH, 1)
        ix = (idx[0] * stride[0] + t["batch"][:, None] * (X * Y * TH))[:, :, None, None]
        flat = ix + (idx[1] * stride[1])[:, None, :, None] + idx[2][:, None, None, :]
        return flat, idx[2]

    def _tables(self) -> dict:
        """Per-grid constants, built once: index ranges, the packet read-out window and its angles,
        and the per-position axis tables used by the sparse-region check."""
        if self._consts is not None:
            return self._consts
        X, Y, TH = self.shape
        dev, dt = self.device, self.dtype
        r = self.config.pc_cells_to_avg
        off = torch.arange(-r, r + 1, device=dev)
        heading = torch.arange(TH, device=dev, dtype=torch.float64) * (2 * math.pi / TH)
        heading = heading[None, :] + torch.tensor([[0.0], [math.pi]], dtype=torch.float64, device=dev)
        win, trig = [], []
        for n in self.shape:
            pos = (torch.arange(n, device=dev)[:, None] + off[None, :]) % n  # (n, 2r+1)
            ang = (pos.to(torch.float64) + 1) * 2.0 * math.pi / n  # OpenRatSLAM: cell k at (k + 1) 2 pi / n
            win.append(pos)
            trig.append(torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).to(dt))
        self._consts = {
            "batch": torch.arange(self.num_streams, device=dev),
            "arange": [torch.arange(n, device=dev) for n in self.shape],
            "th_index": torch.arange(TH, device=dev)[None, :].expand(self.num_streams, TH),
            # per direction (forward, backwards): max(c, 0), max(-c, 0), |c| of c = (cos, sin)(heading)
            "heading_w": _heading_weights(torch.stack([torch.cos(heading), torch.sin(heading)], dim=1), 1),
            "win": torch.cat(win),  # (X+Y+TH, 2r+1) window positions around each centre coordinate
            "trig": torch.cat(trig),  # (X+Y+TH, 2r+1, 2) sin, cos of those positions' angles
            "base": torch.tensor([0, X, X + Y], device=dev),
            "dims": torch.tensor(self.shape, device=dev, dtype=dt),
            "pos": torch.cat([torch.arange(n, device=dev) for n in self.shape]),
            "axis": torch.cat([torch.full((n,), a, device=dev) for a, n in enumerate(self.shape)]),
            "n": torch.cat([torch.full((n,), n, device=dev) for n in self.shape]),
        }
        return self._consts

    def _circ(self, which: str, n: int) -> torch.Tensor:
        key = (which, n)
        if key not in self._circ_cache:
            k = self._ke if which == "e" else self._ki
            self._circ_cache[key] = circulant(k, n).to(self.device, self.dtype)
        return self._circ_cache[key]

    def _conv3(self, P: torch.Tensor, which: str, subtract_from: torch.Tensor | None = None) -> torch.Tensor:
        """Separable circular 3-D convolution of ``P (B, x, y, th)`` with kernel ``which`` ('e' or 'i');
        with ``subtract_from`` (same shape) returns ``subtract_from - conv(P)``.

        Each 1-D convolution is one batched matrix product ``C @ Q_b^T`` whose input is the previous
        result viewed with the convolved axis last: the output has that axis first (after B), so three
        products cycle the layout (x, y, th) -> (th, x, y) -> (y, th, x) -> (x, y, th) without copies."""
        B, nx, ny, nt = P.shape
        Q = torch.matmul(self._circ(which, nt), P.reshape(B, nx * ny, nt).transpose(1, 2))  # (B, th, x, y)
        Q = torch.matmul(self._circ(which, ny), Q.reshape(B, nt * nx, ny).transpose(1, 2))  # (B, y, th, x)
        Qt = Q.reshape(B, ny * nt, nx).transpose(1, 2)
        Cx = self._circ(which, nx)
        if subtract_from is None:
            return torch.matmul(Cx, Qt).reshape(B, nx, ny, nt)
        out = torch.baddbmm(subtract_from.reshape(B, nx, ny * nt), Cx.expand(B, nx, nx), Qt, alpha=-1.0)
        return out.reshape(B, nx, ny, nt)

    def _advance(
        self,
        P: torch.Tensor,
        trans: torch.Tensor,
        rot: torch.Tensor,
        th_index: torch.Tensor,
        allow_reseed: bool,
    ) -> torch.Tensor | None:
        """Attractor + path integration on a torus-shaped block ``P (B, x, y, th)`` whose theta slots
        hold layers ``th_index (B, th)``. Returns ``None`` if activity died and ``allow_reseed`` is off."""
        E = self._conv3(P, "e")
        P = self._conv3(E, "i", subtract_from=E)  # E - K_i * E
        P = P.sub_(self.config.pc_global_inhib).clamp_(min=0.0)
        total = P.sum(dim=(1, 2, 3))
        if float(total.min()) <= 0:
            if not allow_reseed:
                return None
            P = self._reseed(P, total <= 0)
            total = P.sum(dim=(1, 2, 3))
        if self._translate_first:  # OpenRatSLAM: normalise, translate, rotate
            P = self._translate(P.div_(total[:, None, None, None]), trans, th_index)
            return self._rotate(P, rot) if bool(rot.any()) else P
        if bool(rot.any()):
            P = self._rotate(P, rot, scale=1.0 / total)  # normalisation folded into the rotation
        else:
            P = P.div_(total[:, None, None, None])
        return self._translate(P, trans, th_index)

    def _reseed(self, P: torch.Tensor, dead: torch.Tensor) -> torch.Tensor:
        """Streams whose activity died (e.g. a uniform field) get one unit at their last centre."""
        centre = self._find_centre(self.activity) if self._centre_stale else self.centre
        c = torch.round(centre).long() % torch.tensor(self.shape, device=self.device)
        seed = torch.zeros_like(P)
        ar = torch.arange(self.num_streams, device=self.device)
        seed[ar, c[:, 0], c[:, 1], c[:, 2]] = 1.0
        return torch.where(dead[:, None, None, None], seed, P)

    def _rotate(self, P: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """Shift along theta by ``rot (B,)`` cells: ``out[k] = (1-f) P[k-s] + f P[k-s-1]`` with
        ``s = floor(rot)``, ``f = rot - s`` (circular), optionally times ``scale (B,)``; one batched
        matrix product with a per-stream two-band circulant."""
        B, nx, ny, nt = P.shape
        fl = torch.floor(rot)
        frac = (rot - fl).to(P.dtype)
        s = fl.long()
        k = torch.arange(nt, device=P.device)
        diff = (k[None, :] - k[:, None]) % nt  # diff[m, k] = (k - m) mod nt
        w_lo, w_hi = 1 - frac, frac
        if scale is not None:
            w_lo, w_hi = w_lo * scale.to(P.dtype), w_hi * scale.to(P.dtype)
        R = (diff == (s % nt)[:, None, None]) * w_lo[:, None, None]
        R = R + (diff == ((s + 1) % nt)[:, None, None]) * w_hi[:, None, None]  # (B, m, k)
        return torch.bmm(P.reshape(B, nx * ny, nt), R).reshape(B, nx, ny, nt)

    def _translate(self, P: torch.Tensor, trans: torch.Tensor, th_index: torch.Tensor) -> torch.Tensor:
        """Move each theta layer by ``trans (B,)`` cells along its heading (sub-stepped to <= 1 cell; at
        most ``ceil(pc_max_cells_per_frame)`` sub-steps, since :meth:`_cells` clips ``trans`` to the cap).

        ``th_index (B, th)``: which layer each theta slot of ``P`` holds (all layers on the full grid).
        Each sub-step moves a layer by ``d = v * (cos, sin)(heading)`` cells, ``v = |trans| / n_sub``
        (heading + pi when ``trans < 0``), as a linear-interpolation shift along x, then along y
        (:func:`_shift_axis`). Since ``v >= 0`` the weights are ``v`` times per-heading constants:
        ``max(d, 0) = v max(c, 0)``, ``max(-d, 0) = v max(-c, 0)``, ``1 - |d| = 1 - v |c|``."""
        speed = trans.abs()
        top = float(speed.max())
        if top == 0:
            return P
        n_max = max(math.ceil(top), 1)
        backwards = (trans < 0).long()
        if th_index is self._tables()["th_index"]:
            heading_w = self._tables()["heading_w"][backwards]  # (B, 3, 2, TH)
        else:
            heading = th_index.to(torch.float64) * (2 * math.pi / self.shape[2])
            ang = heading + backwards[:, None].to(torch.float64) * math.pi  # (B, th)
            heading_w = _heading_weights(torch.stack([torch.cos(ang), torch.sin(ang)], dim=1), dim=1)
        n_sub = torch.clamp(torch.ceil(speed), min=1)  # per-stream sub-steps (batched == separate)
        v = speed / n_sub
        for s in range(n_max):
            vs = (v * (s < n_sub)) if n_max > 1 else v
            # (B, 3, 2, 1, 1, th)
            w = (vs[:, None, None, None] * heading_w).to(P.dtype)[:, :, :, None, None, :]
            pos, neg = w[:, 0], w[:, 1]
            keep = 1 - w[:, 2]
            P = _shift_axis(P, keep[:, 0], pos[:, 0], neg[:, 0], 1)
            P = _shift_axis(P, keep[:, 1], pos[:, 1], neg[:, 1], 2)
        return P

    # ---------------------------------------------------------------------------------- read-out
    def _argmax_cell(self, P: torch.Tensor, m: torch.Tensor | None = None) -> torch.Tensor:
        """Cell ``(B, 3)`` of the first maximum of ``P (B, X, Y, TH)`` in flat order (= ``argmax``):
        the first (x, y) whose theta row holds the maximum, then the first theta in that row."""
        B = P.shape[0]
        Y = P.shape[2]
        if m is None:
            m = P.amax(dim=3)
        fxy = m.reshape(B, -1).argmax(dim=1)
        cx = torch.div(fxy, Y, rounding_mode="floor")
        cy = fxy - cx * Y
        cth = P[self._tables()["batch"], cx, cy].argmax(dim=1)
        return torch.stack([cx, cy, cth], dim=1)

    def _find_centre(self, P: torch.Tensor) -> torch.Tensor:
        """Packet centre ``(B, 3)``: argmax, then the wrapped +-``pc_cells_to_avg`` window around it,
        its marginal sums along each axis and their circular means (in cells, in ``[0, n)``)."""
        t = self._tables()
        g = self._argmax_cell(P) + t["base"]  # rows of the per-axis window tables
        w = t["win"][g]  # (B, 3, 2r+1)
        win = P[
            t["batch"][:, None, None, None],
            w[:, 0, :, None, None],
            w[:, 1, None, :, None],
            w[:, 2, None, None, :],
        ]
        marg = torch.stack([win.sum(dim=(2, 3)), win.sum(dim=(1, 3)), win.sum(dim=(1, 2))], dim=1)
        sc = (marg[..., None] * t["trig"][g]).sum(dim=2)  # (B, 3, 2): weighted sin, cos sums
        # OpenRatSLAM's read-out: cell k sits at angle (k + 1) 2 pi / n, so subtract one cell after atan2
        c = torch.atan2(sc[..., 0], sc[..., 1]) * t["dims"] / (2.0 * math.pi) - 1.0
        c = torch.where(c < 0, c + t["dims"], c)
        return torch.where(c >= t["dims"], c - t["dims"], c)

    def packet_count(self, stream: int = 0, threshold: float = 1e-4) -> int:
        """Number of separate activity packets (connected components on the torus above ``threshold``)."""
        import numpy as np
        from scipy import ndimage

        a = (self.activity[stream] > threshold).cpu().numpy()
        lab, n = ndimage.label(a, structure=np.ones((3, 3, 3)))
        if n <= 1:
            return int(n)
        parent = list(range(n + 1))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for axis in range(3):  # merge components touching across each wrapped face
            first = np.take(lab, 0, axis=axis)
            last = np.take(lab, -1, axis=axis)
            for u, v in zip(first.ravel(), last.ravel(), strict=True):
                if u and v:
                    parent[find(u)] = find(v)
        return len({find(i) for i in range(1, n + 1)})

    def plot(self, stream: int = 0, ax=None):
        """Three max-projections of the activity (x-y, x-th, y-th), drawn into ``ax`` (three axes) or a new
        figure; returns ``(fig, axes)`` (:class:`~torchrl_ratslam.plotting.FigAx`)."""
        import matplotlib.pyplot as plt

        from torchrl_ratslam.plotting import FigAx

        a = self.activity[stream].detach().cpu().float()
        if ax is None:
            fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
        else:
            axes, fig = ax, ax[0].figure
        for axi, (img, lab) in zip(
            axes,
            ((a.amax(2).T, ("x", "y")), (a.amax(1).T, ("x", "th")), (a.amax(0).T, ("y", "th"))),
            strict=True,
        ):
            axi.imshow(img.numpy(), origin="lower", cmap="viridis", aspect="auto")
            axi.set_xlabel(lab[0])
            axi.set_ylabel(lab[1])
        axes[0].set_title("pose-cell activity (max projections)")
        fig.tight_layout()
        return FigAx(fig, axes)


class _TensorEngine:
    """The tensor-operation backend of a :class:`PoseCellNetwork` (any device; the reference): the
    frames by :meth:`PoseCellNetwork._advance`, the read-out by :meth:`PoseCellNetwork._find_centre`
    and the view-cell injection by the network's ``_vt_*`` steps."""

    def __init__(self, net: PoseCellNetwork) -> None:
        self.net = net

    def advance(self, trans: torch.Tensor, rot: torch.Tensor) -> torch.Tensor | None:
        """Run the frames of ``trans``, ``rot (B, F)`` (float64 cells) on ``net.activity``. Returns the
        packet centre after the last frame where it was read out on the way, else ``None``."""
        net = self.net
        for f in range(trans.shape[1]):
            net.activity = net._frame(trans[:, f], rot[:, f])
            net._centre_stale = True  # a re-seed in the next frame reads the centre of its input
        return None

    def advance_streams(
        self, trans: torch.Tensor, rot: torch.Tensor, active: torch.Tensor
    ) -> torch.Tensor | None:
        """:meth:`advance` of the ``active (B,)`` streams only, returning the centre after the frames
        (inactive streams: unchanged); ``None`` where the engine cannot leave streams out (this one: the
        caller steps all streams and puts the inactive ones back)."""
        return None

    def block(
        self, block: torch.Tensor, trans: torch.Tensor, rot: torch.Tensor, th_index: torch.Tensor
    ) -> torch.Tensor | None:
        """One frame on a sub-torus ``block (B, x, y, th)``; ``None`` if any stream's activity died."""
        return self.net._advance(block, trans, rot, th_index, allow_reseed=False)

    def centre(self, P: torch.Tensor) -> torch.Tensor:
        """Packet centre ``(B, 3)`` of the full grids ``P (B, X, Y, TH)``."""
        return self.net._find_centre(P)

    def view_template(self, vt_id, vt_rad, active, is_new) -> None:
        """:meth:`PoseCellNetwork.on_view_template` after its checks (the tables have room)."""
        net = self.net
        ar = torch.arange(net.num_streams, device=net.device)
        safe = vt_id.clamp(min=0, max=net.vt_cell.shape[1] - 1)
        net._vt_store(ar, safe, is_new)
        net._vt_inject(vt_id, vt_rad, ar, safe, active & ~is_new, active)
        net._vt_restore(vt_id, active)


class _NumbaEngine(_TensorEngine):
    """The compiled CPU kernels of :mod:`~torchrl_ratslam.ratslam.cpu_kernels.pose_cells`: full-grid frames
    and their read-out in one :func:`~cpu_kernels.pose_cell_frames` call, sub-torus blocks (large grids)
    by :func:`~cpu_kernels.pose_cell_block`, the read-out by :func:`~cpu_kernels.pose_cell_centres` and
    the injection by :func:`~cpu_kernels.view_template_injection`. Blocks larger than
    ``_SPARSE_MIN_CELLS`` and the full-grid fall-back of a large grid take the tensor path."""

    def __init__(self, net: PoseCellNetwork) -> None:
        super().__init__(net)
        cfg = net.config
        dt = torch.empty(0, dtype=net.dtype).numpy().dtype
        self.params = pc_kernels.AttractorParams(
            ke=net._ke.numpy().astype(dt),
            ki=net._ki.numpy().astype(dt),
            g=float(cfg.pc_global_inhib),
            heading_w=np.ascontiguousarray(net._tables()["heading_w"].numpy()),
            r=int(cfg.pc_cells_to_avg),
            translate_first=net._translate_first,
        )
        self.injection = pc_kernels.InjectionParams(
            decay0=float(cfg.vt_active_decay),
            restore=float(cfg.pc_vt_restore),
            energy0=stream_values(cfg, net.stream_params, "pc_vt_inject_energy", net.num_streams).copy(),
            excl=int(cfg.pc_vt_recent_exclusion),
        )
        # the kernels take the named tuples' fields as plain tuples: dispatched faster (cpu_kernels docs)
        self._params, self._injection = tuple(self.params), tuple(self.injection)

    def advance(self, trans: torch.Tensor, rot: torch.Tensor) -> torch.Tensor | None:
        if self.net._use_sparse():
            return super().advance(trans, rot)
        return self._kernel_frames(trans, rot, np.arange(self.net.num_streams, dtype=np.int64))

    def advance_streams(
        self, trans: torch.Tensor, rot: torch.Tensor, active: torch.Tensor
    ) -> torch.Tensor | None:
        if self.net._use_sparse():
            return None
        return self._kernel_frames(trans, rot, active.nonzero()[:, 0].numpy())

    def _kernel_frames(self, trans: torch.Tensor, rot: torch.Tensor, streams: np.ndarray) -> torch.Tensor:
        """The full-grid frames of the ``streams`` (int64 indices) by one kernel call; the others keep
        their activity and centre. Returns the centre ``(B, 3)``."""
        net = self.net
        P = net.activity.contiguous().clone()
        centre = net.centre.clone()
        if streams.shape[0]:
            cpu_kernels.run_pose_cell_frames(
                cpu_kernels.threads_for(int(streams.shape[0])),
                P.numpy(),
                centre.numpy(),
                trans.contiguous().numpy(),
                rot.contiguous().numpy(),
                self._params,
                bool(net._centre_stale),
                np.ascontiguousarray(streams, dtype=np.int64),
            )
        net.activity = P
        return centre

    def block(self, block, trans, rot, th_index):
        if block[0].numel() > _SPARSE_MIN_CELLS:
            return super().block(block, trans, rot, th_index)
        heading = th_index.to(torch.float64) * (2 * math.pi / self.net.shape[2])  # (B, th)
        ang = heading[:, None, :] + torch.tensor([0.0, math.pi], dtype=torch.float64)[None, :, None]
        # (B, 2, 3, 2, th)
        heading_w = _heading_weights(torch.stack([torch.cos(ang), torch.sin(ang)], dim=2), dim=2)
        totals = np.empty(self.net.num_streams)
        cpu_kernels.pose_cell_block(
            block.numpy(),
            trans.contiguous().numpy(),
            rot.contiguous().numpy(),
            tuple(self.params._replace(heading_w=heading_w.contiguous().numpy())),
            totals,
        )
        return None if float(totals.min()) <= 0 else block

    def centre(self, P: torch.Tensor) -> torch.Tensor:
        centre = self.net.centre.clone()
        cpu_kernels.pose_cell_centres(P.numpy(), self.params.r, centre.numpy())
        return centre

    def view_template(self, vt_id, vt_rad, active, is_new) -> None:
        net = self.net
        net.vt_delta_rad = net.vt_delta_rad.clone()  # callers may hold the old tensors
        net.injected = net.injected.clone()
        tensors = net.state.tensors
        cells = tuple([tensors[k].numpy() for k in pc_kernels.ViewCells._fields])
        cpu_kernels.view_template_injection(
            cells,
            vt_id.contiguous().numpy(),
            vt_rad.to(net.device, torch.float64).contiguous().numpy(),
            active.contiguous().numpy(),
            self._injection,
        )


def _translation_cap(config: RatSLAMConfig) -> float:
    """Cells per frame that path integration translates at most: ``pc_max_cells_per_frame``, or
    ``pc_dim_xy`` (one lap of the torus) when it is null."""
    cap = config.pc_max_cells_per_frame
    return float(config.pc_dim_xy if cap is None else cap)


def _heading_weights(cs: torch.Tensor, dim: int) -> torch.Tensor:
    """``max(c, 0)``, ``max(-c, 0)`` and ``|c|`` of direction components ``cs``, stacked at ``dim``."""
    return torch.stack([torch.clamp(cs, min=0), torch.clamp(-cs, min=0), cs.abs()], dim=dim)


def _shift_axis(
    P: torch.Tensor, keep: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, dim: int
) -> torch.Tensor:
    """Linear-interpolation circular shift along ``dim`` with weights broadcast over ``P``:
    ``keep * P + pos * roll(P, +1) + neg * roll(P, -1)`` (``keep = 1 - |d|``, ``pos = max(d, 0)``,
    ``neg = max(-d, 0)`` for shifts ``|d| <= 1``); conserves the total. On large blocks the rolls are
    read as shifted slices (the body plus the one wrapped slab) instead of rolled copies: fewer
    memory passes, same arithmetic."""
    out = P * keep
    if P.numel() <= _ROLL_MAX_CELLS:
        out.addcmul_(torch.roll(P, 1, dim), pos)
        return out.addcmul_(torch.roll(P, -1, dim), neg)
    n = P.shape[dim]
    out.narrow(dim, 1, n - 1).addcmul_(P.narrow(dim, 0, n - 1), pos)
    out.narrow(dim, 0, 1).addcmul_(P.narrow(dim, n - 1, 1), pos)
    out.narrow(dim, 0, n - 1).addcmul_(P.narrow(dim, 1, n - 1), neg)
    out.narrow(dim, n - 1, 1).addcmul_(P.narrow(dim, 0, 1), neg)
    return out
