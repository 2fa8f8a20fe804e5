"""Local view cells: image -> template, matching against every stored template, template store.

Batched over B streams; templates live in padded, growable storage ``templates (B, T, ty, tx)`` with
per-stream counts. Matching is exact (the template, error and offset of an exhaustive search) and its
working set does not grow with the number of templates:

1. Template of the current frame: crop, grey (mean of RGB), block-mean resize to
   ``template_x_size x template_y_size`` (OpenRatSLAM block sizes: ``crop_width // template_x_size``;
   the remainder columns/rows at the far edge are dropped), scale to [0, 1] (uint8 images: the exact
   integer sum of each block divided by ``255 * pixels``), then optional ``vt_normalisation`` and
   ``vt_patch_normalise`` (OpenRatSLAM's: per cell over a ``(2p+1)^2`` window whose indices are clamped
   to the template, so edge cells repeat, mean and population std both divided by ``(2p+1)^2``,
   ``clip(((v - mu) / sigma + 3) / 6, 0, 1)``; 0.5 where ``sigma < vt_min_patch_normalisation_std`` or
   the window is flat, i.e. all its cells are equal, which OpenRatSLAM leaves to rounding noise).
2. Candidates: templates whose mean differs from the current one by at most
   ``vt_match_threshold + 0.005`` (OpenRatSLAM's pre-filter).
3. A cheap exact lower bound: the mean absolute difference of the column means over the same overlap
   (triangle inequality per column), for every template and offset. Only (template, offset) pairs whose
   bound is within the threshold, and within an upper bound ``e1`` of the best error (the exact error of
   some pair, plus a rounding slack), can match or win; the full mean absolute difference is computed
   for those pairs only. The matched template is therefore the same as an exhaustive search's (ties:
   lowest template id, then lowest offset).
4. Tensor path (any device), panoramic only, before step 3: a coarser bound on blocks of up to 8
   columns (``|sum of differences|`` per block, again a lower bound) for every pair; ``e1`` is the exact
   error of each stream's pair of least coarse bound, so only pairs whose bound is within ``min(e1,
   threshold)`` are scored. Streams with ``e1`` above the threshold (they may end unmatched and then
   report the least column bound) or with too many coarse survivors get the column bound of step 3.
   Results equal steps 1-3 alone.

The tensor path runs steps 2-4 on chunks of templates holding at most ``_CHUNK_PAIRS`` (stream,
template, offset) pairs and gathers at most ``_GATHER_CELLS`` compared cells at once; each chunk's best
pair replaces a stream's best so far only when strictly better. The numba backend runs them in one
kernel (:func:`~torchrl_ratslam.ratslam.cpu_kernels.local_view.best_matches`) without any array that
grows with the templates: ``e1`` comes from the last template seen (``current_id``) or, when that does
not match, from the template of least column bound (a first pass), and the exact errors of a template's
offsets are summed side by side (in :func:`~torchrl_ratslam.ratslam.cpu_kernels.local_view.exact_errors`'
order, so the errors are that kernel's bit for bit), stopped once all exceed the limit.
``tests/test_local_view_scale.py`` checks both against a brute force, ties and chunk edges included,
and bounds the search's allocations.

Non-panoramic offsets ``o = 0..2S`` (step ``vt_step_match``, ``S = vt_shift_match``) compare current
columns ``[S, X-S)`` with template columns ``[o, o+X-2S)``. Panoramic offsets ``o = 0..X-1`` (step
``vt_step_match``) compare, with ``vt_panoramic_column_order = "ccw"`` (the default), ``current[c]`` with
``template[(c + o) mod X]`` as OpenRatSLAM does, and with ``"cw"`` ``current[(c + o) mod X]`` with
``template[c]`` (OpenRatSLAM's comparison of the column-mirrored images). The best offset gives
``vt_relative_rad = wrap(o / X * 2 pi)`` in (-pi, pi], computed in float64 in OpenRatSLAM's order of
operations: the robot's heading now minus its heading when the template was stored when the column
index of the panorama turns the stated way (``"cw"``: camera order, left to right, as
:class:`~torchrl_ratslam.envs.renderer.PanoramaRenderer` draws). ``docs/local_view.md`` lists the
deviations from OpenRatSLAM and the agreement measured on OpenRatSLAM's own traces.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig, LocalViewCells
    >>> cfg = RatSLAMConfig(template_x_size=32, template_y_size=8, vt_shift_match=4, vt_step_match=1)
    >>> lv = LocalViewCells(cfg, batch_size=1)
    >>> img = torch.randint(0, 255, (1, 64, 128), dtype=torch.uint8)
    >>> out = lv.step(img)
    >>> int(out["template_id"]), bool(out["new_template"])
    (0, True)
    >>> out = lv.step(img)
    >>> int(out["template_id"]), bool(out["new_template"]), float(out["vt_error"])
    (0, False, 0.0)
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from torchrl_ratslam.ratslam import cpu_kernels
from torchrl_ratslam.ratslam.config import RatSLAMConfig, check_stream_params, stream_values
from torchrl_ratslam.ratslam.cpu_kernels import local_view as lv_kernels
from torchrl_ratslam.state import Field, StateSpec, state_fields

__all__ = ["STATE_SPEC", "LocalViewCells", "image_to_grey"]

_LB_SLACK = 1e-5  # float rounding allowance between the lower bound and the exact error
_DENSE_PAIRS = 4  # tensor path, panoramic: all pairs by cdist once 1 / _DENSE_PAIRS are candidates
_CHUNK_PAIRS = 1 << 18  # tensor path: (stream, template, offset) pairs whose bounds one chunk holds
_GATHER_CELLS = 1 << 20  # tensor path: compared cells gathered at once for exact errors
_NEAR_PAIRS = 16  # numba, coarse panoramic bound: near-least pairs listed per stream (see _near_bounds)


def image_to_grey(images: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(B, H, W)`` or ``(B, H, W, 3)`` uint8 (0..255) or float (0..1) -> grey ``(B, H, W)`` in [0, 1]."""
    x = images
    if x.dtype == torch.uint8:
        x = x.to(dtype) / 255.0
    else:
        x = x.to(dtype)
    if x.dim() == 4:
        x = x.mean(dim=-1)
    return x


class _Query(NamedTuple):
    """What every chunk of a tensor-path match compares against."""

    view: torch.Tensor  # (B, ty, tx)
    mean: torch.Tensor  # (B,): the view's mean (pre-filter)
    ext: torch.Tensor | None  # panoramic: the view's column means twice (B, 2 tx)
    q: torch.Tensor  # compared current columns: (B, n_off, tx) panoramic, (B, 1, tx - 2S) otherwise


class _Best:
    """Each stream's best pair so far in a chunked match: ``error``, ``template`` (-1: none yet) and
    ``offset`` (offset number), and ``bound``, the least lower bound seen (what an unmatched stream
    reports); each ``(B,)``."""

    def __init__(self, error, template, offset, bound) -> None:
        self.error, self.template, self.offset, self.bound = error, template, offset, bound

    @classmethod
    def empty(cls, num_streams: int, dtype: torch.dtype, device) -> _Best:
        """No pair yet: errors and bounds ``inf``, templates -1."""
        inf = torch.full((num_streams,), math.inf, dtype=dtype, device=device)
        none = torch.full((num_streams,), -1, dtype=torch.long, device=device)
        return cls(inf, none, torch.zeros_like(none), inf.clone())


STATE_SPEC = StateSpec(
    "LocalViewCells",
    {
        "templates": Field(
            ("B", "T", "ty", "tx"),
            cast=False,
            low=0.0,
            high=1.0,
            doc="stored view templates (grey levels), slots [0, num_templates) in use",
        ),
        "means": Field(
            ("B", "T"), saved=False, doc="mean of each template (mean pre-filter); rebuilt on load"
        ),
        "profiles": Field(
            ("B", "T", "R", "w"),
            saved=False,
            doc="lower-bound bank of each template (see LocalViewCells._profiles); rebuilt on load",
        ),
        "num_templates": Field(("B",), "int64", count_of="T", doc="templates stored per stream"),
        "current_id": Field(
            ("B",),
            "int64",
            fill=-1,
            minimum=-1,
            index_of="num_templates",
            doc="template of the last frame that matched or created one (-1: none yet)",
        ),
    },
    slots={"T": "num_templates"},
)


@state_fields(STATE_SPEC)
class LocalViewCells:
    """Batched view-template store and matcher (see the module docstring for the exact semantics).

    Args:
        config: RatSLAM parameters (``image_crop_*``, ``template_*_size``, ``vt_*``).
        batch_size: number of independent streams B.
        device, dtype: storage device and precision.
        capacity: initial template capacity per stream (doubles when full).
        stream_params: optional per-stream ``vt_match_threshold`` (``{"vt_match_threshold": B values}``,
            see :func:`~torchrl_ratslam.ratslam.config.check_stream_params`): each stream matches, and
            pre-filters by ``vt_match_threshold + 0.005``, with its own threshold.

    State (:data:`STATE_SPEC`, in :attr:`state`, each field also an attribute): ``templates (B, T,
    ty, tx)``, ``num_templates (B,)``, ``current_id (B,)`` and, rebuilt from the templates rather than
    saved, ``means (B, T)`` and ``profiles (B, T, R, w)`` (column means of each template: ``R = 1``,
    ``w = tx`` panoramic, or the ``R = n_offsets`` compared windows of them, ``w = tx - 2S``, otherwise).

    Example:
        >>> import torch
        >>> from torchrl_ratslam.ratslam import RatSLAMConfig, LocalViewCells
        >>> cfg = RatSLAMConfig(template_x_size=16, template_y_size=4, vt_shift_match=2, vt_step_match=1)
        >>> lv = LocalViewCells(cfg, batch_size=2)
        >>> view = lv.preprocess(torch.rand(2, 32, 64))
        >>> view.shape
        torch.Size([2, 4, 16])
    """

    def __init__(
        self,
        config: RatSLAMConfig,
        batch_size: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        capacity: int = 64,
        backend: str = "auto",
        stream_params: dict | None = None,
    ) -> None:
        if int(batch_size) < 1:
            raise ValueError(f"LocalViewCells: batch_size={batch_size}, expected >= 1")
        self.config = config
        self.num_streams = int(batch_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.stream_params = check_stream_params(config, stream_params, self.num_streams, "LocalViewCells")
        self._thresholds()
        self.backend = cpu_kernels.resolve_backend(backend, self.device, "LocalViewCells")
        ty, tx = config.template_y_size, config.template_x_size
        self.shift = config.vt_shift_match
        if config.vt_panoramic:
            self._panoramic_offsets()
        else:
            self._shifted_offsets()
        n_off = self.offsets.numel()
        R, w = (1, tx) if config.vt_panoramic else (n_off, tx - 2 * self.shift)
        sizes = {"T": max(1, int(capacity)), "ty": ty, "tx": tx, "R": R, "w": w}
        self.state = STATE_SPEC.allocate(self.num_streams, sizes, dtype, self.device)
        self._kernel_setup()

    def _thresholds(self) -> None:
        """The match threshold, the mean pre-filter limit (``+ 0.005``) and the candidate limit (``+
        _LB_SLACK``) of the tensor path: Python floats (one for all streams, as the config's), or ``(B,)``
        tensors in the storage dtype with per-stream ``vt_match_threshold`` (a Python float is rounded to
        the storage dtype by every comparison, so one stream's tensor entry acts exactly as its float)."""
        if "vt_match_threshold" not in self.stream_params:
            thr = self.config.vt_match_threshold
            self._thr, self._pre, self._thr_slack = thr, thr + 0.005, thr + _LB_SLACK
            return
        thr = self.stream_params["vt_match_threshold"]

        def as_tensor(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(self.device, self.dtype)

        self._thr, self._pre, self._thr_slack = (
            as_tensor(thr),
            as_tensor(thr + 0.005),
            as_tensor(thr + _LB_SLACK),
        )

    def _panoramic_offsets(self) -> None:
        """Panoramic offsets ``0, step, ..`` below ``tx`` and where each one's compared current columns
        start. The compared current columns at offset number i are ext[start_i + c] for c < tx, ext the
        current columns twice: start o ("cw": current[(c + o) mod X] against template[c]) or X - o
        ("ccw": current[c] against template[(c + o) mod X], i.e. current[(c - o) mod X] against
        template[c]). A slice keeps "cw" windows a strided view."""
        c = self.config
        tx = c.template_x_size
        self.offsets = torch.arange(0, tx, c.vt_step_match, device=self.device)
        if c.vt_panoramic_column_order == "cw":
            self._starts = self.offsets
            self._start_sel: slice | torch.Tensor = slice(0, tx, c.vt_step_match)
        else:
            self._starts = tx - self.offsets
            self._start_sel = self._starts

    def _shifted_offsets(self) -> None:
        """Non-panoramic offsets ``0, step, .. <= 2S`` (template column of the first compared column)."""
        c = self.config
        tx = c.template_x_size
        if 2 * self.shift >= tx:
            # only reachable with template_x_size == 1 (OpenRatSLAM's code default; RatSLAMConfig
            # refuses it for wider templates): a one-column template has no shift to compare
            self.shift = (tx - 1) // 2
        self.offsets = torch.arange(0, 2 * self.shift + 1, c.vt_step_match, device=self.device)
        if self.shift % c.vt_step_match:
            warnings.warn(
                f"LocalViewCells: vt_shift_match={self.shift} is not a multiple of "
                f"vt_step_match={c.vt_step_match}, so the unshifted comparison is skipped "
                "(OpenRatSLAM behaves the same); an identical image then matches with a non-zero error",
                stacklevel=3,
            )

    def _kernel_setup(self) -> None:
        """The constant inputs of the numba match kernel (:class:`~cpu_kernels.local_view.MatchGeometry`,
        the pre-filter and threshold in the storage dtype, the near-pair tolerance); its working arrays
        come on first use (:meth:`_kernel_arrays`). The limits are ``(B, 2)``: each stream's pre-filter
        ``vt_match_threshold + 0.005`` and threshold."""
        c = self.config
        tx = c.template_x_size
        w = tx if c.vt_panoramic else tx - 2 * self.shift
        starts = self._starts if c.vt_panoramic else self.offsets
        self._geometry = tuple(
            lv_kernels.MatchGeometry(
                bool(c.vt_panoramic), starts.cpu().numpy().astype(np.int64), self.shift, c.vt_step_match, w
            )
        )
        np_dtype = torch.empty(0, dtype=self.dtype).numpy().dtype
        thr = stream_values(c, self.stream_params, "vt_match_threshold", self.num_streams)
        self._limits = np.ascontiguousarray(np.stack([thr + 0.005, thr], axis=1).astype(np_dtype))
        # two float sums of one column bound differ by at most about 2 (w + 3) rounding units each way
        self._near_rel = 4.0 * (w + 4) * torch.finfo(self.dtype).eps
        self._coarse = bool(c.vt_panoramic) and _block_size(tx) > 1
        self._scratch: tuple | None = None
        self._near = np.zeros((self.num_streams, 0, 2), np.int64)

    # ------------------------------------------------------------------------------ preprocessing
    def crop_bounds(self, height: int, width: int) -> tuple[int, int, int, int]:
        """Pixel bounds ``(x0, x1, y0, y1)`` of the template crop for an image of this size."""
        c = self.config
        x1 = width if c.image_crop_x_max == -1 else min(c.image_crop_x_max, width)
        y1 = height if c.image_crop_y_max == -1 else min(c.image_crop_y_max, height)
        return c.image_crop_x_min, x1, c.image_crop_y_min, y1

    def check_image_size(self, height: int, width: int) -> None:
        """Raise ``ValueError`` if an image of this size cannot produce a template."""
        c = self.config
        x0, x1, y0, y1 = self.crop_bounds(height, width)
        if x1 - x0 < c.template_x_size or y1 - y0 < c.template_y_size:
            raise ValueError(
                f"image: a {height}x{width} image cropped to columns [{x0}, {x1}) and rows [{y0}, {y1}) is "
                f"smaller than the template ({c.template_y_size}x{c.template_x_size}); check image_crop_* "
                "and template_*_size"
            )

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """Images ``(B, H, W[, 3])`` -> templates ``(B, ty, tx)`` in [0, 1]."""
        c = self.config
        images = images.to(self.device)
        rgb = images.dim() == 4
        H, W = images.shape[1:3]
        self.check_image_size(H, W)
        x0, x1, y0, y1 = self.crop_bounds(H, W)
        ty, tx = c.template_y_size, c.template_x_size
        bx, by = (x1 - x0) // tx, (y1 - y0) // ty
        if images.dtype == torch.uint8 and self.backend == "numba":
            view = torch.empty(images.shape[0], ty, tx, dtype=self.dtype)
            cpu_kernels.block_means_u8(images.numpy(), y0, x0, by, bx, view.numpy())
        elif images.dtype == torch.uint8:
            # exact integer block sums (over the block's pixels and, for RGB, channels), one division
            crop = images[:, y0 : y0 + by * ty, x0 : x0 + bx * tx]
            nc = 3 if rgb else 1
            s = crop.reshape(-1, ty * by, tx, bx * nc).sum(dim=3, dtype=torch.int32)
            s = s.reshape(-1, ty, by, tx).sum(dim=2)
            view = s.to(self.dtype) / (255.0 * by * bx * nc)
        else:
            grey = image_to_grey(images, self.dtype)
            crop = grey[:, y0 : y0 + by * ty, x0 : x0 + bx * tx]
            view = crop.reshape(-1, ty, by, tx, bx).mean(dim=(2, 4))
        if c.vt_normalisation > 0:
            mean = view.mean(dim=(1, 2), keepdim=True)
            # OpenRatSLAM's order of operations: v * N / mean (a zero mean leaves the view as it is)
            scaled = torch.clamp(view * c.vt_normalisation / mean.clamp(min=1e-12), 0.0, 1.0)
            view = torch.where(mean > 0, scaled, view)
        if c.vt_patch_normalise > 0:
            view = _patch_normalise(
                view, c.vt_patch_normalise, c.vt_min_patch_normalisation_std, self.backend == "numba"
            )
        return view

    # ------------------------------------------------------------------------------------- match
    def match(self, view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Best stored template for each stream's ``view (B, ty, tx)``.

        Returns ``(best_id, best_error, vt_rad)``, each (B,). ``best_id`` is -1 where no template is
        within ``vt_match_threshold``; ``best_error`` is then a lower bound of the true best error
        (``inf`` when no template passes the mean pre-filter), otherwise the exact error.

        The working set does not grow with the number of templates. numba backend: one kernel call
        (:meth:`_match_numba`). Tensor path: chunks of at most ``_CHUNK_PAIRS`` (stream, template, offset)
        pairs (:meth:`_match_tensors`), each through the stages of the module docstring, steps 2-4:
        :meth:`_prefilter` (the mean pre-filter), :meth:`_lower_bounds` (column or coarse block bounds),
        :meth:`_candidates` (the pairs whose bound can still match or win) and :meth:`_score_chunk` (their
        exact errors and each stream's best pair so far).

        ``view`` must be a floating tensor of shape ``(num_streams, template_y_size, template_x_size)``
        without NaN or inf (``TypeError`` / ``ValueError`` naming ``view`` otherwise).
        """
        return self._match_checked(self._check_view(view, "LocalViewCells.match"))

    def _match_checked(
        self, view: torch.Tensor, active: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`match` of a view that passed :meth:`_check_view`; streams with ``active (B,)`` False
        report no match (id -1, error ``inf``, angle 0), and the compiled kernel does not search for them
        (a batch whose finished streams are paused pays only for its running ones)."""
        T = int(self.num_templates.max())
        if not T:
            return self._no_match()
        if self.backend == "numba":
            return self._match_numba(view, active)
        best, err, rad = self._match_tensors(view, T)
        if active is None:
            return best, err, rad
        return (
            torch.where(active, best, torch.full_like(best, -1)),
            torch.where(active, err, torch.full_like(err, math.inf)),
            torch.where(active, rad, torch.zeros_like(rad)),
        )

    def _check_view(self, view, where: str) -> torch.Tensor:
        """``view`` on this module's device and in its dtype, or ``TypeError`` / ``ValueError`` naming it."""
        if not isinstance(view, torch.Tensor):
            raise TypeError(f"{where}: view must be a torch.Tensor, got {type(view).__name__}")
        if not view.is_floating_point():
            raise TypeError(f"{where}: view has dtype {view.dtype}, expected a floating dtype ({self.dtype})")
        want = (self.num_streams, self.config.template_y_size, self.config.template_x_size)
        if tuple(view.shape) != want:
            raise ValueError(
                f"{where}: view has shape {tuple(view.shape)}, expected {want} "
                "(num_streams, template_y_size, template_x_size)"
            )
        view = view.detach().to(self.device, self.dtype)
        finite = np.isfinite(view.numpy()).all() if view.device.type == "cpu" else torch.isfinite(view).all()
        if not bool(finite):
            raise ValueError(f"{where}: view contains NaN or inf")
        return view

    def _check_mask(self, mask, name: str, where: str) -> torch.Tensor | None:
        """``mask`` (``None`` or a ``(B,)`` bool tensor) on this module's device, or ``TypeError`` /
        ``ValueError`` naming ``name``."""
        if mask is None:
            return None
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise TypeError(f"{where}: {name} must be a bool tensor, got {got}")
        if tuple(mask.shape) != (self.num_streams,):
            raise ValueError(f"{where}: {name} has shape {tuple(mask.shape)}, expected ({self.num_streams},)")
        return mask.to(self.device)

    def _no_match(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The result of a match without any candidate: id -1, error ``inf``, angle 0."""
        B, dev = self.num_streams, self.device
        none = torch.full((B,), -1, dtype=torch.long, device=dev)
        inf = torch.full((B,), math.inf, dtype=self.dtype, device=dev)
        return none, inf, torch.zeros(B, dtype=self.dtype, device=dev)

    def _relative_rad(self, o_idx: torch.Tensor, matched: torch.Tensor) -> torch.Tensor:
        """``vt_relative_rad (B,)`` of offset numbers ``o_idx (B,)`` (0 where not ``matched``, and for
        non-panoramic matching): float64 in OpenRatSLAM's order of operations (bit-equal), then the
        storage dtype."""
        if not self.config.vt_panoramic:
            return torch.zeros(self.num_streams, dtype=self.dtype, device=self.device)
        rad = self.offsets[o_idx].to(torch.float64) / self.config.template_x_size * 2.0 * math.pi
        rad = torch.where(rad > math.pi, rad - 2.0 * math.pi, rad)
        return torch.where(matched, rad.to(self.dtype), torch.zeros_like(rad, dtype=self.dtype))

    # ------------------------------------------------------------------------- match: numba kernel
    def _match_numba(
        self, view: torch.Tensor, active: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`match` by :func:`cpu_kernels.local_view.best_matches`: the last template seen
        (``current_id``) or, when it does not match, one pass over the templates for the least column
        bound gives an upper bound of the best error; a second pass computes the exact errors of the
        templates whose bound allows a match or a win. The working arrays are sized by the template
        geometry (:meth:`_kernel_arrays`). Only the ``active (B,)`` streams (default all) are searched; the
        others report id -1, error ``inf`` and angle 0."""
        B = self.num_streams
        scratch, near, state = self._kernel_arrays()
        ints = np.zeros((3, B), np.int64)
        ints[0] = -1
        reals = np.zeros((2, B), self._limits.dtype)
        reals[0] = math.inf
        streams = np.arange(B, dtype=np.int64) if active is None else active.nonzero()[:, 0].numpy()
        cur_prof = view.mean(dim=1)  # (B, tx): the column means, as in the lower-bound bank
        cur_mean = view.mean(dim=(1, 2))
        unmatched = lv_kernels.best_matches(
            view.numpy(),
            *state,
            cur_prof.numpy(),
            cur_mean.numpy(),
            self.num_templates.numpy(),
            self.current_id.numpy(),
            self._geometry,
            self._limits,
            _LB_SLACK,
            self._near_rel,
            scratch,
            (ints, reals, near),
            np.ascontiguousarray(streams, dtype=np.int64),
        )
        tmpl, err, rad = torch.from_numpy(ints[0]), torch.from_numpy(reals[0]), torch.from_numpy(reals[1])
        if unmatched and near.shape[1]:
            self._near_bounds(view, err, tmpl >= 0, torch.from_numpy(near), torch.from_numpy(ints[2]))
        return tmpl, err, rad

    def _kernel_arrays(self) -> tuple[tuple, np.ndarray, tuple]:
        """The working arrays of :func:`~cpu_kernels.local_view.best_matches` (a
        :class:`~cpu_kernels.local_view.MatchScratch`, as a tuple; allocated on first use), its near-least
        pair list ``(B, M, 2)`` (``M = _NEAR_PAIRS`` with the coarse panoramic bound, else 0), both sized
        by the template geometry and the number of streams only, and the numpy views of ``templates``,
        ``means`` and ``profiles``."""
        if self._scratch is None:
            c = self.config
            ty, tx, n_off = c.template_y_size, c.template_x_size, self.offsets.numel()
            w = self._geometry[4]
            pano = c.vt_panoramic
            self._scratch = tuple(
                lv_kernels.MatchScratch(
                    np.empty((ty, tx, n_off) if pano else (1, 1, 1), self._limits.dtype),
                    np.empty((w, n_off), self._limits.dtype),
                    np.empty(tx, self._limits.dtype),
                    np.empty(n_off, self._limits.dtype),
                    np.empty(n_off),
                )
            )
            self._near = np.zeros((self.num_streams, _NEAR_PAIRS if self._coarse else 0, 2), np.int64)
        return self._scratch, self._near, (self.templates.numpy(), self.means.numpy(), self.profiles.numpy())

    def _near_bounds(self, view, err, matched, near, count) -> None:
        """Coarse panoramic bound: an unmatched stream reports its least column bound as the tensor path
        computes it (:func:`_column_l1`), written into ``err``. The kernel listed the pairs whose own
        column bound is within a relative ``_near_rel`` of its least one (which covers the rounding of
        both sums), so the least of those is the least of all; a stream whose list overflowed gets
        :meth:`_least_column_bound`."""
        need = ~matched & torch.isfinite(err)
        if not bool(need.any()):
            return
        query = self._query(view)
        listed = need & (count <= near.shape[1])
        sel = listed[:, None] & (torch.arange(near.shape[1])[None, :] < count[:, None])  # (B, M)
        b_idx = sel.nonzero(as_tuple=True)[0]
        pairs = near[sel]
        rows = self.profiles[b_idx, pairs[:, 0], 0][:, None]
        vals = _column_l1(query.q[b_idx, pairs[:, 1]][:, None], rows)[:, 0, 0]
        least = torch.full_like(err, math.inf).scatter_reduce(0, b_idx, vals, reduce="amin")
        err.copy_(torch.where(listed, least, err))
        for b in (need & ~listed).nonzero(as_tuple=True)[0].tolist():
            err[b] = self._least_column_bound(query, b)

    # ------------------------------------------------------------------------ match: tensor chunks
    def _match_tensors(self, view: torch.Tensor, T: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`match` as tensor operations over the chunks of :meth:`_chunks`. With the coarse
        panoramic bound a first pass (:meth:`_coarse_limit`) finds each stream's ``e1``; the second scores
        each chunk's candidates and keeps each stream's best pair (:class:`_Best`)."""
        query = self._query(view)
        coarse = self.config.vt_panoramic and _block_size(self.config.template_x_size) > 1
        e1 = bnd = None
        if coarse:
            e1, bnd = self._coarse_limit(query, T)
        best = _Best.empty(self.num_streams, self.dtype, self.device)
        for t0, t1 in self._chunks(T):
            ok = self._prefilter(query, t0, t1)
            if not bool(ok.any()):
                continue
            lb = self._lower_bounds(query, ok, t0, t1, coarse)
            cand = self._candidates(query, lb, ok, t0, t1, e1, bnd)
            best.bound = torch.minimum(best.bound, lb.flatten(1).amin(dim=1))
            self._score_chunk(view, cand, t0, t1, best)
        matched = (best.error <= self._thr) & (best.template >= 0)
        best_id = torch.where(matched, best.template, -1)
        return best_id, torch.where(matched, best.error, best.bound), self._relative_rad(best.offset, matched)

    def _query(self, view: torch.Tensor) -> _Query:
        """What every chunk compares against (:class:`_Query`)."""
        tx = self.config.template_x_size
        cur_prof = view.mean(dim=1)  # (B, tx)
        if self.config.vt_panoramic:
            # the compared current columns at each offset: windows of the column profile repeated twice
            ext = torch.cat([cur_prof, cur_prof], dim=1)  # (B, 2 tx)
            q = ext.unfold(1, tx, 1)[:, self._start_sel]  # (B, n_off, tx)
        else:
            ext = None
            q = cur_prof[:, None, self.shift : tx - self.shift]  # (B, 1, w)
        return _Query(view, view.mean(dim=(1, 2)), ext, q)

    def _chunks(self, T: int) -> list[tuple[int, int]]:
        """Template ranges ``[t0, t1)`` covering ``[0, T)``, each of at most ``_CHUNK_PAIRS`` (stream,
        template, offset) pairs (at least one template)."""
        step = max(1, _CHUNK_PAIRS // (self.num_streams * self.offsets.numel()))
        return [(t0, min(T, t0 + step)) for t0 in range(0, T, step)]

    def _prefilter(self, query: _Query, t0: int, t1: int) -> torch.Tensor:
        """Templates ``(B, t1 - t0)`` of ``[t0, t1)`` in use whose mean is within ``vt_match_threshold +
        0.005`` of the view's (OpenRatSLAM's pre-filter)."""
        valid = torch.arange(t0, t1, device=self.device)[None, :] < self.num_templates[:, None]
        near = (self.means[:, t0:t1] - query.mean[:, None]).abs() <= _per_row(self._pre, 2)
        return valid & near

    def _lower_bounds(self, query: _Query, ok: torch.Tensor, t0: int, t1: int, coarse: bool) -> torch.Tensor:
        """Lower bounds ``(B, t1 - t0, n_off)`` of every pair's error in the chunk, ``inf`` where ``ok`` is
        False: the coarse block bound (``coarse``) or the column bound."""
        if coarse:
            k = _block_size(self.config.template_x_size)
            lb = _block_l1(query.ext, self.profiles[:, t0:t1, 0], k, self._start_sel)
        else:
            lb = self._column_bounds(query, slice(None), t0, t1)
        return lb.masked_fill_(~ok[:, :, None], math.inf)

    def _column_bounds(self, query: _Query, streams, t0: int, t1: int) -> torch.Tensor:
        """Column bound ``(b, t1 - t0, n_off)`` of the ``streams`` (an index or slice) by ``cdist``."""
        prof = self.profiles[streams, t0:t1]  # (b, C, R, w)
        if self.config.vt_panoramic:
            return _column_l1(query.q[streams], prof[:, :, 0])
        b, C, n_off, w = prof.shape
        return torch.cdist(query.q[streams], prof.reshape(b, C * n_off, w), p=1).reshape(b, C, n_off) / w

    def _coarse_limit(self, query: _Query, T: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Coarse panoramic bound, first pass: the exact error ``e1 (B,)`` of each stream's pair of least
        coarse bound over all templates (an upper bound of its best error) and the candidate limit
        ``min(e1, threshold) + slack (B,)``; chunk by chunk."""
        B = self.num_streams
        ar = torch.arange(B, device=self.device)
        least = torch.full((B,), math.inf, dtype=self.dtype, device=self.device)
        t_best = torch.zeros(B, dtype=torch.long, device=self.device)
        o_best = torch.zeros_like(t_best)
        for t0, t1 in self._chunks(T):
            lb = self._lower_bounds(query, self._prefilter(query, t0, t1), t0, t1, True)
            t = lb.amin(dim=2).argmin(dim=1)  # (B,) (cheaper than one argmin over C * n_off)
            o = lb[ar, t].argmin(dim=1)
            value = lb[ar, t, o]
            better = value < least
            least = torch.where(better, value, least)
            t_best = torch.where(better, t + t0, t_best)
            o_best = torch.where(better, o, o_best)
        e1 = self._errors(query.view, ar, t_best, o_best)
        return e1, (e1 + _LB_SLACK).clamp(max=self._thr_slack)

    def _candidates(self, query: _Query, lb, ok, t0: int, t1: int, e1, bnd) -> torch.Tensor:
        """The chunk's pairs ``(B, C, n_off)`` bool whose lower bound ``lb`` is within the threshold (plus
        slack), or, with the coarse bound (``e1`` and ``bnd`` given), within ``bnd``: a pair whose bound
        exceeds ``e1`` (plus slack) can neither win nor tie. Streams whose best error may exceed the
        threshold (they then report the column bound), or whose coarse bound leaves more exact errors to
        compute than a column bound costs, get the column bound, written into ``lb``."""
        thr = self._thr
        if bnd is None:
            return lb <= _per_row(self._thr_slack, 3)
        cand = lb <= bnd[:, None, None]
        n_c = cand.sum(dim=(1, 2))
        hard = ok.any(dim=1) & ((e1 > thr) | (n_c * self.config.template_y_size > cand[0].numel()))
        hard = hard.nonzero(as_tuple=True)[0]
        if hard.numel():
            lbf = self._column_bounds(query, hard, t0, t1).masked_fill_(~ok[hard][:, :, None], math.inf)
            lb[hard] = lbf
            cand[hard] = lbf <= bnd[hard][:, None, None]
        return cand

    def _score_chunk(self, view: torch.Tensor, cand: torch.Tensor, t0: int, t1: int, best: _Best) -> None:
        """Exact errors of the chunk's candidate pairs ``cand (B, C, n_off)``; a stream's best pair of the
        chunk (ties: the first, i.e. lowest template id, then lowest offset) replaces its best so far when
        strictly better, so ties keep the lower template id across chunks too."""
        b_idx, t_idx, o_idx = cand.nonzero(as_tuple=True)  # lexicographic: stream, template, offset
        K = b_idx.numel()
        if not K:
            return
        t_idx = t_idx + t0
        err = self._errors(view, b_idx, t_idx, o_idx, (t0, t1))
        B = self.num_streams
        low = torch.full((B,), math.inf, dtype=err.dtype, device=self.device)
        low = low.scatter_reduce(0, b_idx, err, reduce="amin")
        pos = torch.arange(K, device=self.device)
        first = torch.full((B,), K, dtype=torch.long, device=self.device)
        first = first.scatter_reduce(0, b_idx, torch.where(err == low[b_idx], pos, K), reduce="amin")
        better = (low < best.error) & (first < K)
        sel = first.clamp(max=K - 1)
        best.error = torch.where(better, low, best.error)
        best.template = torch.where(better, t_idx[sel], best.template)
        best.offset = torch.where(better, o_idx[sel], best.offset)

    def _least_column_bound(self, query: _Query, b: int) -> torch.Tensor:
        """Least column bound (:meth:`_column_bounds`) of stream ``b`` over its pre-filtered templates,
        chunk by chunk (``inf`` without one)."""
        least = torch.tensor(math.inf, dtype=self.dtype, device=self.device)
        for t0, t1 in self._chunks(int(self.num_templates[b])):
            ok = self._prefilter(query, t0, t1)[b]
            lb = self._column_bounds(query, slice(b, b + 1), t0, t1)[0]
            least = torch.minimum(least, lb.masked_fill_(~ok[:, None], math.inf).amin())
        return least

    def _errors(self, view, b_idx, t_idx, o_idx, chunk: tuple[int, int] | None = None) -> torch.Tensor:
        """Exact mean absolute errors ``(K,)`` of ``view (B, ty, tx)`` of stream ``b_idx (K,)`` against
        template ``t_idx (K,)`` at offset number ``o_idx (K,)`` (see the module docstring), as tensor
        operations. Panoramic pairs of one ``chunk`` ``[t0, t1)`` are scored all at once by one batched
        ``cdist`` when at least ``1 / _DENSE_PAIRS`` of its pairs are candidates (far cheaper per pair
        than gathering each pair's columns); otherwise the pairs' compared cells are gathered, at most
        ``_GATHER_CELLS`` of them at a time."""
        K = b_idx.numel()
        if self.config.vt_panoramic and chunk is not None:
            t0, t1 = chunk
            if _DENSE_PAIRS * K >= self.num_streams * (t1 - t0) * self.offsets.numel():
                return self._dense_errors(view, t0, t1)[b_idx, o_idx, t_idx - t0]
        n = max(1, _GATHER_CELLS // (self.config.template_y_size * self.config.template_x_size))
        if K <= n:
            return self._gathered_errors(view, b_idx, t_idx, o_idx)
        # one output written batch by batch: small results kept between the large temporaries would
        # fragment the heap and keep resident memory growing within the call
        out = torch.empty(K, dtype=self.dtype, device=self.device)
        for i in range(0, K, n):
            out[i : i + n] = self._gathered_errors(view, b_idx[i : i + n], t_idx[i : i + n], o_idx[i : i + n])
        return out

    def _dense_errors(self, view: torch.Tensor, t0: int, t1: int) -> torch.Tensor:
        """Panoramic errors ``(B, n_off, t1 - t0)`` of every offset and template of the chunk by one
        batched ``cdist``."""
        ty, tx = self.config.template_y_size, self.config.template_x_size
        n_off = self.offsets.numel()
        ext = torch.cat([view, view], dim=2)  # (B, ty, 2 tx): compared columns [start, start + tx)
        q = ext.unfold(2, tx, 1)[:, :, self._start_sel]  # (B, ty, n_off, tx)
        q = q.permute(0, 2, 1, 3).reshape(self.num_streams, n_off, ty * tx)
        tm = self.templates[:, t0:t1].reshape(self.num_streams, t1 - t0, ty * tx)
        return torch.cdist(q, tm, p=1) / (ty * tx)

    def _gathered_errors(self, view, b_idx, t_idx, o_idx) -> torch.Tensor:
        """:meth:`_errors` of the given pairs by gathering their compared cells."""
        tx = self.config.template_x_size
        tmpl = self.templates[b_idx, t_idx]  # (K, ty, tx)
        if self.config.vt_panoramic:
            ext = torch.cat([view, view], dim=2)
            shifted = ext.unfold(2, tx, 1)[b_idx, :, self._starts[o_idx]]  # (K, ty, tx)
            return (shifted - tmpl).abs().mean(dim=(1, 2))
        o = self.offsets[o_idx]
        S = self.shift
        w = tx - 2 * S
        part = tmpl.unfold(2, w, 1)[torch.arange(o.numel(), device=self.device), :, o]  # (K, ty, w)
        return (view[b_idx, :, S : tx - S] - part).abs().mean(dim=(1, 2))

    # -------------------------------------------------------------------------------------- step
    def step(
        self,
        images: torch.Tensor,
        allow_create: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Match this frame (``images (B, H, W[, 3])``) and store a new template where nothing matched.

        ``allow_create (B,)`` False freezes a stream: no template is stored, ``template_id`` is -1
        where nothing matched. Returns (B,) tensors ``template_id``, ``new_template``, ``vt_rad``,
        ``vt_error``.
        """
        view = self.preprocess(images)
        return self.step_view(view, allow_create, active)

    def step_view(
        self,
        view: torch.Tensor,
        allow_create: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`step` on an already preprocessed ``view (B, ty, tx)``. Streams with ``active`` False
        are left untouched and report ``template_id`` -1. ``view`` as in :meth:`match`; ``allow_create``
        and ``active`` must be ``(B,)`` bool tensors (``TypeError`` / ``ValueError`` naming them; nothing
        changes then)."""
        where = "LocalViewCells.step_view"
        view = self._check_view(view, where)
        allow_create = self._check_mask(allow_create, "allow_create", where)
        active = self._check_mask(active, "active", where)
        best_id, err, rad = self._match_checked(view, active)
        create = best_id < 0
        if allow_create is not None:
            create = create & allow_create
        if active is not None:
            create = create & active
            best_id = torch.where(active, best_id, torch.full_like(best_id, -1))
        new_id = self.num_templates.clone()
        self._add(view, create)
        tid = torch.where(create, new_id, best_id)
        self.current_id = torch.where(tid >= 0, tid, self.current_id)
        return {"template_id": tid, "new_template": create, "vt_rad": rad, "vt_error": err}

    def _profiles(self, templates: torch.Tensor) -> torch.Tensor:
        """Lower-bound bank ``(n, T, R, w)`` of ``templates (n, T, ty, tx)``: column means (panoramic,
        ``R = 1``) or their ``R = n_offsets`` compared windows (``w = tx - 2S``), stored contiguous so
        matching never copies them."""
        prof = templates.mean(dim=2)
        if self.config.vt_panoramic:
            return prof[:, :, None]
        S = self.shift
        w = self.config.template_x_size - 2 * S
        return prof.unfold(2, w, 1)[:, :, self.offsets].contiguous()

    def _add(self, view: torch.Tensor, mask: torch.Tensor) -> None:
        """Store ``view (B, ty, tx)`` as the next template of each stream in ``mask (B,)``."""
        if not bool(mask.any()):
            return
        self.state.grow("T", int((self.num_templates + mask.long()).max()))
        b = mask.nonzero(as_tuple=True)[0]
        slot = self.num_templates[b]
        self.templates[b, slot] = view[b]
        self.means[b, slot] = view[b].mean(dim=(1, 2))
        self.profiles[b, slot] = self._profiles(view[b][:, None])[:, 0]
        self.num_templates = self.num_templates + mask.long()

    def clear(self, mask: torch.Tensor) -> None:
        """Forget every template of the masked streams (B,)."""
        self.state.reset_streams(mask, ("num_templates", "current_id"))

    # ------------------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Templates (trimmed to the largest count), counts and current ids."""
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict` (validated before anything changes); the means and the
        lower-bound bank are rebuilt from the templates."""
        self.state.load_state_dict(state, where="LocalViewCells.load_state_dict")
        self.means = self.templates.mean(dim=(2, 3))
        self.profiles = self._profiles(self.templates)


def _per_row(limit: float | torch.Tensor, ndim: int) -> float | torch.Tensor:
    """A limit (a float, or ``(B,)`` per stream) shaped to broadcast over a ``(B, ...)`` tensor of
    ``ndim`` dimensions."""
    return limit.reshape(-1, *([1] * (ndim - 1))) if isinstance(limit, torch.Tensor) else limit


def _block_size(tx: int) -> int:
    """Columns per block of the coarse panoramic bound: the largest divisor of ``tx`` in 2..8 that leaves
    at least two blocks, else 1 (no coarse bound)."""
    return next((k for k in range(8, 1, -1) if tx % k == 0 and tx // k >= 2), 1)


def _column_l1(q: torch.Tensor, prof: torch.Tensor) -> torch.Tensor:
    """Column bound ``(B, T, n_off)``: ``sum_c |q[o, c] - prof[t, c]| / tx`` for ``q (B, n_off, tx)`` and
    ``prof (B, T, tx)``."""
    return torch.cdist(q, prof, p=1).transpose(1, 2) / q.shape[-1]


def _block_l1(ext: torch.Tensor, prof: torch.Tensor, k: int, starts: slice | torch.Tensor) -> torch.Tensor:
    """Coarse bound ``(B, T, n_off)``: ``sum_j |sum_{c in block j} (q[o, c] - prof[t, c])| / tx`` over the
    ``tx / k`` blocks of ``k`` consecutive columns, where ``q[o, c] = ext[start_o + c]`` (``ext (B, 2 tx)``:
    the current column profile twice; ``starts`` selects the window starts ``0..tx``, one per offset) and
    ``prof (B, T, tx)``. By the triangle inequality it never exceeds the column bound, which never exceeds
    the exact error."""
    B, T, tx = prof.shape
    sums = ext.unfold(1, k, 1).sum(dim=2)  # (B, 2 tx - k + 1): sums[s] = ext[s] + ... + ext[s + k - 1]
    qb = sums.unfold(1, tx - k + 1, 1)[:, starts, ::k]  # (B, n_off, tx / k): sums[start + j k]
    pb = prof.reshape(B, T, tx // k, k).sum(dim=3)
    return torch.cdist(qb, pb, p=1).transpose(1, 2) / tx


def _patch_normalise(view: torch.Tensor, p: int, min_std: float, numba: bool = False) -> torch.Tensor:
    """OpenRatSLAM's patch normalisation of ``view (B, ty, tx)``, per cell over the ``(2p+1)^2`` window
    whose indices are clamped to the template (edge cells repeat): ``mu`` and the population ``sigma``
    (two-pass, both sums divided by ``(2p+1)^2``), ``clip(((v - mu) / sigma + 3) / 6, 0, 1)``; 0.5 where
    ``sigma < min_std`` or all cells of the window are equal (a flat window).

    The sums run over the deviations ``y`` of the window's cells from the centre cell ``v``: ``mu = v +
    mean(y)``, ``sigma^2 = mean((y - mean(y))^2)`` and ``v - mu = -mean(y)``. That is OpenRatSLAM's formula
    up to rounding, and it makes ``sigma^2`` exactly 0 on flat windows and only there. Computed in
    float64 (the numba kernel :func:`cpu_kernels.local_view.patch_normalise` or tensor operations, same
    operations in the same order) and returned in ``view``'s dtype."""
    x = view.to(torch.float64)
    if numba:
        out = torch.empty_like(x)
        lv_kernels.patch_normalise(x.numpy(), int(p), float(min_std), out.numpy())
        return out.to(view.dtype)
    B, ty, tx = x.shape
    k = 2 * p + 1
    iy = torch.arange(-p, ty + p, device=x.device).clamp_(0, ty - 1)
    ix = torch.arange(-p, tx + p, device=x.device).clamp_(0, tx - 1)
    y = F.unfold(x[:, iy][:, :, ix][:, None], k)  # (B, k^2, ty tx): windows, edge cells repeated
    y = y.sub_(x.reshape(B, 1, ty * tx))  # deviations from the centre cell
    n = float(k * k)
    my = y.sum(dim=1) / n
    var = y.sub_(my[:, None]).square_().sum(dim=1) / n
    sigma = var.sqrt()
    neutral = (var == 0) | (sigma < min_std)
    z = -my / torch.where(neutral, torch.ones_like(sigma), sigma)
    out = torch.where(neutral, torch.full_like(z, 0.5), torch.clamp((z + 3.0) / 6.0, 0.0, 1.0))
    return out.reshape(B, ty, tx).to(view.dtype)
