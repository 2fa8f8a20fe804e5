"""Local view cells: image -> template, matching against every stored template, template store.

Batched over B streams; templates live in padded, growable storage ``templates (B, T, ty, tx)`` with
per-stream counts. Matching is one set of tensor operations over all templates of all streams:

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
   (triangle inequality per column), for every template and offset at once. Only (template, offset)
   pairs whose bound is within the threshold can match; the full mean absolute difference is computed
   for those pairs only. The matched template is therefore the same as an exhaustive search's
   (ties: lowest template id, then lowest offset).
4. Panoramic only, before step 3: a coarser bound on blocks of up to 8 columns (``|sum of differences|``
   per block, again a lower bound) for every pair; the exact error ``e1`` of each stream's pair of least
   coarse bound bounds that stream's best error from above, so only pairs whose bound is within
   ``min(e1, threshold)`` are scored. Streams with ``e1`` above the threshold (they may end unmatched
   and then report the least column bound) or with too many coarse survivors get the column bound of
   step 3. Results equal steps 1-3 alone.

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

import torch
import torch.nn.functional as F

from torchrl_ratslam.ratslam import cpu_kernels
from torchrl_ratslam.ratslam.config import RatSLAMConfig
from torchrl_ratslam.ratslam.cpu_kernels import local_view as lv_kernels
from torchrl_ratslam.state import Field, StateSpec, state_fields

__all__ = ["STATE_SPEC", "LocalViewCells", "image_to_grey"]

_LB_SLACK = 1e-5  # float rounding allowance between the lower bound and the exact error
_DENSE_PAIRS = 4  # tensor path, panoramic: all pairs by cdist once 1 / _DENSE_PAIRS are candidates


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


class _Bounds(NamedTuple):
    """The lower bounds of one match and what refining them needs."""

    lb: torch.Tensor  # (B, T, n_off): lower bound of each pair's error, inf where pre-filtered out
    ok: torch.Tensor  # (B, T) bool: templates that pass the mean pre-filter
    q: torch.Tensor  # compared current columns: (B, n_off, tx) panoramic, (B, 1, tx - 2S) otherwise
    prof: torch.Tensor  # column means (B, T, tx) (panoramic) or compared windows (B, T, n_off, tx - 2S)
    coarse: bool  # lb is the coarse block bound (panoramic with _block_size(tx) > 1)


STATE_SPEC = StateSpec(
    "LocalViewCells",
    {
        "templates": Field(
            ("B", "T", "ty", "tx"), cast=False, doc="stored view templates, slots [0, num_templates) in use"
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
    ) -> None:
        if int(batch_size) < 1:
            raise ValueError(f"LocalViewCells: batch_size={batch_size}, expected >= 1")
        self.config = config
        self.num_streams = int(batch_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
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
        # per-stream bounds of the numba exact-error kernel (float64, CPU): the threshold, or none
        self._thr_bound = torch.full(
            (self.num_streams,), config.vt_match_threshold + _LB_SLACK, dtype=torch.float64
        )
        self._no_bound = torch.full((self.num_streams,), math.inf, dtype=torch.float64)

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

        Stages (module docstring, steps 2-4): :meth:`_prefilter` (the mean pre-filter),
        :meth:`_lower_bounds` (column or coarse block bounds of every pair), :meth:`_candidates` (the
        pairs whose bound can still match or win) and :meth:`_exact_best` (their exact errors and the
        best pair of each stream).
        """
        T = int(self.num_templates.max())
        ok = self._prefilter(view, T) if T else None
        if ok is None:
            return self._no_match()
        bounds = self._lower_bounds(view, ok)
        pairs, err_bound = self._candidates(view, bounds)
        return self._exact_best(view, bounds.lb, pairs, err_bound)

    def _no_match(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The result of a match without any candidate: id -1, error ``inf``, angle 0."""
        B, dev = self.num_streams, self.device
        none = torch.full((B,), -1, dtype=torch.long, device=dev)
        inf = torch.full((B,), math.inf, dtype=self.dtype, device=dev)
        return none, inf, torch.zeros(B, dtype=self.dtype, device=dev)

    def _prefilter(self, view: torch.Tensor, T: int) -> torch.Tensor | None:
        """Templates ``(B, T)`` whose mean is within ``vt_match_threshold + 0.005`` of the view's
        (OpenRatSLAM's pre-filter); ``None`` when no stream has one."""
        valid = torch.arange(T, device=self.device)[None, :] < self.num_templates[:, None]  # (B, T)
        cur_mean = view.mean(dim=(1, 2))
        ok = valid & ((self.means[:, :T] - cur_mean[:, None]).abs() <= self.config.vt_match_threshold + 0.005)
        return ok if bool(ok.any()) else None

    def _lower_bounds(self, view: torch.Tensor, ok: torch.Tensor) -> _Bounds:
        """Lower bounds ``(B, T, n_off)`` of every pair's error from the column profiles, ``inf`` where
        ``ok`` is False: the coarse block bound (panoramic, :func:`_block_size` > 1), else the column
        bound (by the numba kernel :func:`cpu_kernels.l1_bounds` or ``cdist``)."""
        c = self.config
        B, T = ok.shape
        tx = c.template_x_size
        n_off = self.offsets.numel()
        prof = self.profiles[:, :T]  # (B, T, R, w)
        cur_prof = view.mean(dim=1)  # (B, tx)
        numba = self.backend == "numba"
        coarse = False
        if c.vt_panoramic:
            # the compared current columns at each offset: windows of the column profile repeated twice
            ext = torch.cat([cur_prof, cur_prof], dim=1)  # (B, 2 tx)
            q = ext.unfold(1, tx, 1)[:, self._start_sel]  # (B, n_off, tx)
            k = _block_size(tx)
            coarse = k > 1
            if coarse:
                lb = _block_l1(ext, prof[:, :, 0], k, self._start_sel)
            elif numba:
                lb = self._column_l1_numba(q, prof, ok, n_off)
            else:
                lb = _column_l1(q, prof[:, :, 0])
            prof = prof[:, :, 0]
        else:
            S = self.shift
            w = tx - 2 * S
            q = cur_prof[:, None, S : tx - S]  # (B, 1, w)
            if numba:
                lb = self._column_l1_numba(q, prof, ok, n_off)
            else:
                lb = torch.cdist(q, prof.reshape(B, T * n_off, w), p=1).reshape(B, T, n_off) / w
        if coarse or not numba:  # the numba kernel writes the inf itself
            lb = lb.masked_fill_(~ok[:, :, None], math.inf)
        return _Bounds(lb, ok, q, prof, coarse)

    def _candidates(self, view: torch.Tensor, bounds: _Bounds):
        """The pairs ``(b_idx, t_idx, o_idx)`` (lexicographic: stream, template, offset; ``None`` for
        none) whose lower bound is within the threshold, and the per-stream bound ``(B,)`` above which
        an exact error may stop early (:meth:`_errors`)."""
        if bounds.coarse:
            return self._coarse_candidates(view, bounds)
        cand = bounds.lb <= self.config.vt_match_threshold + _LB_SLACK  # (B, T, n_off)
        pairs = cand.nonzero(as_tuple=True) if bool(cand.any()) else None
        return pairs, self._thr_bound

    def _coarse_candidates(self, view: torch.Tensor, bounds: _Bounds):
        """:meth:`_candidates` from the coarse bound. The pair of least bound of each stream gives an
        exact error e1, an upper bound of that stream's best error; a pair whose lower bound exceeds it
        (plus slack) can neither win nor tie. Streams whose best error may exceed the threshold (they
        then report the column bound), or whose coarse bound leaves more exact errors to compute than a
        column bound costs, get the column bound (written into ``bounds.lb``)."""
        thr = self.config.vt_match_threshold
        lb, ok = bounds.lb, bounds.ok
        _, T, n_off = lb.shape
        e1 = self._least_bound_error(view, lb)
        bnd = (e1 + _LB_SLACK).clamp(max=thr + _LB_SLACK)[:, None, None]  # (B, 1, 1)
        cand = lb <= bnd  # (B, T, n_off)
        pairs = cand.nonzero(as_tuple=True)  # lexicographic: stream, template, offset
        n_c = torch.bincount(pairs[0], minlength=self.num_streams)
        hard = ok.any(dim=1) & ((e1 > thr) | (n_c * self.config.template_y_size > T * n_off))
        hard = hard.nonzero(as_tuple=True)[0]
        if hard.numel():
            lbf = _column_l1(bounds.q[hard], bounds.prof[hard]).masked_fill_(~ok[hard][:, :, None], math.inf)
            lb[hard] = lbf
            cand[hard] = lbf <= bnd[hard]
            pairs = cand.nonzero(as_tuple=True)
        return pairs, bnd[:, 0, 0]

    def _exact_best(self, view: torch.Tensor, lb: torch.Tensor, pairs, err_bound: torch.Tensor):
        """The exact errors of the candidate ``pairs`` and each stream's best one (ties: the first pair,
        i.e. lowest template id, then lowest offset) as ``(best_id, best_error, vt_rad)``; streams with
        no pair within the threshold report id -1, angle 0 and their least lower bound in ``lb``."""
        thr = self.config.vt_match_threshold
        if pairs is not None and pairs[0].numel():
            b_idx, t_idx, o_idx = pairs
            err = self._errors(view, b_idx, t_idx, o_idx, err_bound)
            best = torch.full((self.num_streams,), math.inf, dtype=err.dtype, device=self.device)
            best = best.scatter_reduce(0, b_idx, err, reduce="amin")
            K = err.numel()
            pos = torch.arange(K, device=self.device)
            first = torch.full((self.num_streams,), K, dtype=torch.long, device=self.device)
            first = first.scatter_reduce(0, b_idx, torch.where(err == best[b_idx], pos, K), reduce="amin")
            matched = (best <= thr) & (first < K)
            sel = first.clamp(max=K - 1)
            best_id = torch.where(matched, t_idx[sel], -1)
            if self.config.vt_panoramic:
                rad = self._relative_rad(o_idx[sel], matched)
            else:
                rad = torch.zeros(self.num_streams, dtype=self.dtype, device=self.device)
        else:
            best_id, best, rad = self._no_match()
            matched = torch.zeros(self.num_streams, dtype=torch.bool, device=self.device)
        # unmatched streams report the least column bound (coarse-only streams matched their e1 pair)
        lb_best = lb.flatten(1).amin(dim=1)
        return best_id, torch.where(matched, best, lb_best), rad

    def _relative_rad(self, o_idx: torch.Tensor, matched: torch.Tensor) -> torch.Tensor:
        """``vt_relative_rad (B,)`` of panoramic offset numbers ``o_idx (B,)`` (0 where not ``matched``):
        float64 in OpenRatSLAM's order of operations (bit-equal), then the storage dtype."""
        rad = self.offsets[o_idx].to(torch.float64) / self.config.template_x_size * 2.0 * math.pi
        rad = torch.where(rad > math.pi, rad - 2.0 * math.pi, rad)
        return torch.where(matched, rad.to(self.dtype), torch.zeros_like(rad, dtype=self.dtype))

    def _column_l1_numba(self, q: torch.Tensor, prof: torch.Tensor, ok: torch.Tensor, n_off: int):
        """The column bound (``inf`` where ``ok`` is False) by :func:`cpu_kernels.l1_bounds`; ``q (B, Q, w)``,
        ``prof (B, T, R, w)``."""
        out = torch.empty(self.num_streams, prof.shape[1], n_off, dtype=self.dtype)
        cpu_kernels.l1_bounds(q.numpy(), prof.numpy(), ok.contiguous().numpy(), out.numpy())
        return out

    def _least_bound_error(self, view: torch.Tensor, lb: torch.Tensor) -> torch.Tensor:
        """Exact error ``(B,)`` of a pair of least bound ``lb (B, T, n_off)`` of each stream."""
        ar = torch.arange(self.num_streams, device=self.device)
        t = lb.amin(dim=2).argmin(dim=1)  # (B,) (cheaper than one argmin over T * n_off)
        return self._errors(view, ar, t, lb[ar, t].argmin(dim=1))

    def _errors(
        self,
        view: torch.Tensor,
        b_idx: torch.Tensor,
        t_idx: torch.Tensor,
        o_idx: torch.Tensor,
        bound: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Exact mean absolute errors ``(K,)`` of ``view (B, ty, tx)`` of stream ``b_idx (K,)`` against
        template ``t_idx (K,)`` at offset number ``o_idx (K,)`` (see the module docstring).

        ``bound (B,)`` float64: the numba kernel may stop a pair once its partial error exceeds its stream's
        bound (OpenRatSLAM's fast break) and report that partial error: still above the bound, so such a
        pair can neither win nor tie a pair within it. The tensor path gives every error in full."""
        if self.backend == "numba":
            return self._errors_numba(view, b_idx, t_idx, o_idx, bound)
        if self.config.vt_panoramic:
            return self._panoramic_errors(view, b_idx, t_idx, o_idx)
        tx = self.config.template_x_size
        tmpl = self.templates[b_idx, t_idx]  # (K, ty, tx)
        o = self.offsets[o_idx]
        S = self.shift
        w = tx - 2 * S
        part = tmpl.unfold(2, w, 1)[torch.arange(o.numel(), device=self.device), :, o]  # (K, ty, w)
        return (view[b_idx, :, S : tx - S] - part).abs().mean(dim=(1, 2))

    def _errors_numba(self, view, b_idx, t_idx, o_idx, bound) -> torch.Tensor:
        """:meth:`_errors` by the kernel :func:`cpu_kernels.local_view.exact_errors`."""
        tx = self.config.template_x_size
        if self.config.vt_panoramic:
            cur_start, tmpl_start, w = self._starts[o_idx], torch.zeros_like(o_idx), tx
        else:
            cur_start, tmpl_start = torch.full_like(o_idx, self.shift), self.offsets[o_idx]
            w = tx - 2 * self.shift
        pairs = (b_idx.numpy(), t_idx.numpy(), cur_start.numpy(), tmpl_start.numpy())  # MatchPairs
        bound = self._no_bound if bound is None else bound.to(torch.float64)
        out = torch.empty(b_idx.shape[0], dtype=self.dtype)
        lv_kernels.exact_errors(view.numpy(), self.templates.numpy(), pairs, w, bound.numpy(), out.numpy())
        return out

    def _panoramic_errors(self, view, b_idx, t_idx, o_idx) -> torch.Tensor:
        """:meth:`_errors` of a panoramic match as tensor operations: all pairs by one batched ``cdist``
        when at least ``1 / _DENSE_PAIRS`` of them are candidates, else the gathered pairs."""
        ty, tx = self.config.template_y_size, self.config.template_x_size
        T = int(self.num_templates.max())
        n_off = self.offsets.numel()
        ext = torch.cat([view, view], dim=2)  # (B, ty, 2 tx): compared columns [start, start + tx)
        if _DENSE_PAIRS * b_idx.numel() >= self.num_streams * T * n_off:
            # many candidates: every (offset, template) error of every stream by one batched cdist
            # (far cheaper per pair than gathering each pair's columns)
            q = ext.unfold(2, tx, 1)[:, :, self._start_sel]  # (B, ty, n_off, tx)
            q = q.permute(0, 2, 1, 3).reshape(self.num_streams, n_off, ty * tx)
            tm = self.templates[:, :T].reshape(self.num_streams, T, ty * tx)
            return torch.cdist(q, tm, p=1)[b_idx, o_idx, t_idx] / (ty * tx)
        shifted = ext.unfold(2, tx, 1)[b_idx, :, self._starts[o_idx]]  # (K, ty, tx)
        return (shifted - self.templates[b_idx, t_idx]).abs().mean(dim=(1, 2))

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
        are left untouched and report ``template_id`` -1."""
        best_id, err, rad = self.match(view)
        create = best_id < 0
        if allow_create is not None:
            create = create & allow_create.to(self.device)
        if active is not None:
            active = active.to(self.device)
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
