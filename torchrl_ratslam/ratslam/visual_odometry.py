"""Visual odometry from column-mean intensity profiles (OpenRatSLAM's scheme, batched).

For each frame the ``vtrans_*`` and ``vrot_*`` crops are reduced to column-mean intensity profiles in
[0, 1]. Each profile is compared with the previous frame's over shifts ``s = -vo_max_shift ..
vo_max_shift`` (mean absolute difference over the overlapping columns, ``current[i + s]`` against
``previous[i]``). The rotation crop's best shift gives
``vrot = s * camera_fov_deg / width * camera_hz * pi / 180`` (rad/s; positive when image content moves
to higher columns, i.e. a counter-clockwise turn for camera-style images); the translation crop's
smallest error gives ``vtrans = min(min_error * vtrans_scaling, vtrans_max)``. The first frame (and the
first after :meth:`reset`) gives zero.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig, VisualOdometry
    >>> vo = VisualOdometry(RatSLAMConfig(camera_fov_deg=360.0, camera_hz=1.0, vo_max_shift=8), batch_size=1)
    >>> img = torch.rand(1, 8, 64)
    >>> vo.step(img)
    (tensor([0.]), tensor([0.]))
    >>> vtrans, vrot = vo.step(torch.roll(img, 2, dims=2))
    >>> round(float(vrot) * 180 / 3.14159265, 2)  # 2 columns of 360/64 degrees, per second
    11.25
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from torchrl_ratslam.ratslam.config import RatSLAMConfig, check_stream_params
from torchrl_ratslam.ratslam.local_view import image_to_grey
from torchrl_ratslam.state import Field, StateSpec, StreamState, state_fields

__all__ = ["STATE_SPEC", "VisualOdometry"]


STATE_SPEC = StateSpec(
    "VisualOdometry",
    {
        "prev_trans": Field(
            ("B", "Wt"), low=0.0, high=1.0, doc="last frame's translation-crop profile ((B, 0) before one)"
        ),
        "prev_rot": Field(
            ("B", "Wr"), low=0.0, high=1.0, doc="last frame's rotation-crop profile ((B, 0) before one)"
        ),
        "has_prev": Field(("B",), "bool", fill=False, doc="the stream has a previous frame to compare with"),
    },
)


@state_fields(STATE_SPEC)
class VisualOdometry:
    """Batched visual odometry; state is the previous frame's two profiles per stream.

    State (:data:`STATE_SPEC`, in :attr:`state`, each field also an attribute): ``prev_trans
    (B, Wt)``, ``prev_rot (B, Wr)`` and ``has_prev (B,)``. The profile widths ``Wt``, ``Wr`` are those of
    the crops, known from the first frame: 0 (empty profiles) until then; a frame of other widths
    starts afresh (zero odometry). ``stream_params`` (optional, ``{key: B values}``, see
    :func:`~torchrl_ratslam.ratslam.config.check_stream_params`) gives streams their own
    ``vtrans_scaling`` and ``vtrans_max``.

    Example:
        >>> import torch
        >>> from torchrl_ratslam.ratslam import RatSLAMConfig, VisualOdometry
        >>> vo = VisualOdometry(RatSLAMConfig.from_preset("virtual_tour"), batch_size=4)
        >>> vtrans, vrot = vo.step(torch.zeros(4, 64, 256, dtype=torch.uint8))
        >>> vtrans.shape
        torch.Size([4])
    """

    def __init__(
        self,
        config: RatSLAMConfig,
        batch_size: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        stream_params: dict | None = None,
    ) -> None:
        self.config = config
        self.num_streams = int(batch_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.stream_params = check_stream_params(config, stream_params, self.num_streams, "VisualOdometry")
        # the config's floats, or (B,) per stream in the profile dtype (a float is rounded to it by the
        # product and the clamp, so one stream's entry acts exactly as its float)
        self._scaling, self._vmax = (self._per_stream(k) for k in ("vtrans_scaling", "vtrans_max"))
        self.state = self._allocate(0, 0)

    def _per_stream(self, key: str) -> float | torch.Tensor:
        """``key``'s value: the config's float, or its ``(B,)`` per-stream values as a tensor."""
        if key not in self.stream_params:
            return getattr(self.config, key)
        return torch.from_numpy(self.stream_params[key].copy()).to(self.device, self.dtype)

    def _allocate(self, w_trans: int, w_rot: int) -> StreamState:
        """Fresh state (no previous frame) for profiles of widths ``w_trans``, ``w_rot``."""
        return STATE_SPEC.allocate(self.num_streams, {"Wt": w_trans, "Wr": w_rot}, self.dtype, self.device)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget the previous frame for masked streams (their next step gives zero odometry)."""
        if mask is None:
            self.has_prev = torch.zeros_like(self.has_prev)
        else:
            self.state.reset_streams(mask.to(self.device), ("has_prev",))

    def _bounds(self, prefix: str, H: int, W: int) -> tuple[int, int, int, int]:
        c = self.config
        x0, x1 = getattr(c, f"{prefix}_image_x_min"), getattr(c, f"{prefix}_image_x_max")
        y0, y1 = getattr(c, f"{prefix}_image_y_min"), getattr(c, f"{prefix}_image_y_max")
        x1 = W if x1 == -1 else min(x1, W)
        y1 = H if y1 == -1 else min(y1, H)
        if x1 - x0 < 2 or y1 - y0 < 1:
            raise ValueError(
                f"image: a {H}x{W} image leaves an empty {prefix}_image_* crop (columns [{x0}, {x1}), "
                f"rows [{y0}, {y1}))"
            )
        return x0, x1, y0, y1

    def check_image_size(self, height: int, width: int) -> None:
        """Raise ``ValueError`` if an image of this size leaves an empty odometry crop."""
        self._bounds("vtrans", height, width)
        self._bounds("vrot", height, width)

    def profiles(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Column-mean profiles ``(B, w)`` of the translation and rotation crops."""
        grey = image_to_grey(images.to(self.device), self.dtype)
        H, W = grey.shape[-2:]
        out = []
        for prefix in ("vtrans", "vrot"):
            x0, x1, y0, y1 = self._bounds(prefix, H, W)
            out.append(grey[:, y0:y1, x0:x1].mean(dim=1))
        return out[0], out[1]

    def _compare(self, cur: torch.Tensor, prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Best shift and its error, comparing ``cur[i + s]`` with ``prev[i]`` over the overlap."""
        w = cur.shape[1]
        m = min(self.config.vo_max_shift, w - 1)
        shifts = torch.arange(-m, m + 1, device=self.device)
        i = torch.arange(w, device=self.device)
        j = i[None, :] + shifts[:, None]  # (n_shift, w): index into cur
        valid = (j >= 0) & (j < w)
        cj = cur[:, j.clamp(0, w - 1)]  # (B, n_shift, w)
        diff = (cj - prev[:, None, :]).abs() * valid
        err = diff.sum(dim=2) / valid.sum(dim=1).to(self.dtype)
        # ties: the smallest |shift| wins (shift 0 first, then -1, +1, ...)
        order = torch.argsort(shifts.abs() * 2 + (shifts > 0).long(), stable=True)
        best = err[:, order].argmin(dim=1)
        k = order[best]
        return shifts[k], err.gather(1, k[:, None])[:, 0]

    def step(
        self, images: torch.Tensor, active: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Odometry ``(vtrans, vrot)`` each (B,) from this frame and the previous one. Streams with
        ``active`` (B,) False report zero and keep their previous frame."""
        c = self.config
        pt, pr = self.profiles(images)
        zero = torch.zeros(self.num_streams, dtype=self.dtype, device=self.device)
        act = (
            torch.ones(self.num_streams, dtype=torch.bool, device=self.device)
            if active is None
            else active.to(self.device)
        )
        if self.prev_trans.shape != pt.shape or self.prev_rot.shape != pr.shape:
            # the first frame (or one of other crop widths): the widths become known, nothing to compare
            self.state = self._allocate(pt.shape[1], pr.shape[1])
            self.prev_trans, self.prev_rot = pt, pr
            self.has_prev = act.clone()
            return zero, zero.clone()
        _, terr = self._compare(pt, self.prev_trans)
        rshift, _ = self._compare(pr, self.prev_rot)
        vtrans = torch.clamp(terr * self._scaling, max=self._vmax)
        vrot = rshift.to(self.dtype) * (c.camera_fov_deg / pr.shape[1]) * c.camera_hz * (math.pi / 180.0)
        vtrans = torch.where(self.has_prev & act, vtrans, zero)
        vrot = torch.where(self.has_prev & act, vrot, zero)
        self.prev_trans = torch.where(act[:, None], pt, self.prev_trans)
        self.prev_rot = torch.where(act[:, None], pr, self.prev_rot)
        self.has_prev = self.has_prev | act
        return vtrans, vrot

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Previous profiles (empty ``(B, 0)`` tensors before the first frame) and the per-stream flag."""
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict` (validated first). The profile widths are the saved ones (0:
        no previous frame yet)."""
        widths = [_width(state, key) for key in ("prev_trans", "prev_rot")]
        fresh = self._allocate(*widths)
        fresh.load_state_dict(state, where="VisualOdometry.load_state_dict")
        self.state = fresh


def _width(state, key: str) -> int:
    """Width of the saved profile ``state[key]`` (0 when it is absent or not ``(B, w)``: the checks of
    :meth:`StreamState.load_state_dict` then name the problem)."""
    t = state.get(key) if isinstance(state, Mapping) else None
    return int(t.shape[1]) if isinstance(t, torch.Tensor) and t.dim() == 2 else 0
