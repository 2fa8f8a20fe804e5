"""Multisession RatSLAM: merge saved maps into the live map (thesis ch. 4, Algorithm 1, Eq. 4.1-4.9).

A saved map (a file from :meth:`RatSLAM.save`) is a *loaded map*. A new session maps in its own frame
(the *partial map*: the live :class:`RatSLAM`) and compares each template it creates with the templates
of every loaded map it has not merged yet. When one matches (the same local-view comparison and
``vt_match_threshold`` as RatSLAM's own), the two maps become one, in the loaded map's frame, by four
operations on the modules' state containers (:class:`~torchrl_ratslam.state.StreamState`):

(i) **templates** (Eq. 4.1): the loaded templates, then the partial ones except the newest (it is the
    matched loaded template ``u``);
(ii) **pose-cell activity**: the live packet moves onto the cell stored with ``u`` (its theta turned by
    the view's relative angle, as a re-localisation does): the activity is rolled by the offset
    ``delta = P_u - P_z`` rounded to whole cells (Eq. 4.2 with the sign corrected: ``loaded - partial``);
(iii) **template -> pose-cell associations** (Eq. 4.3-4.4): the partial templates' cells, and the partial
    experiences' cells, moved with the packet: theta shifted by ``delta_th``, the (x, y) offsets from
    ``P_z`` turned by the angle of ``delta_th`` (the two grids are turned against each other by it; Eq. 4.3
    as printed only translates) and put at ``P_u``, modulo the grid (wrap-around);
(iv) **experiences and links** (Eq. 4.5-4.9): partial poses moved by the rigid transform that puts the
    newest partial experience ``e_z`` on the loaded experience ``e_u`` of ``u``:
    ``p' = R(dth) (p - p_z) + p_u``, ``th' = th + dth``, ``dth = th_u + vt_rad - th_z`` (Eq. 4.6 as
    printed is not rigid); the partial experiences except ``e_z`` and every partial link are appended
    after the loaded ones (ids offset by the loaded counts), and references to ``e_z`` (the link from
    the penultimate partial experience ``e_k``) go to ``e_u`` (Eq. 4.9); with ``exp_view_angle="frame"``
    the re-pointed link's facing takes off ``vt_rad`` (``e_u`` keeps its heading ``th_u``).

Mapping then goes on in the merged map; a later match with another loaded map merges the whole live map
into that map's frame the same way. A session whose *first* view matches (thesis type (i): it starts at a
known place) merges an empty partial map, i.e. it simply localises on the loaded map.

Merging is per stream (B sessions at once): each stream merges when its own template matches, and
loaded maps are matched stream by stream (a map saved from one stream serves every stream). Loaded maps
are read once and never written. Maps of a RatSLAM with per-stream parameters (``stream_params``), live
or loaded, are refused with a ``ValueError``: merging maps made with different parameters per stream is
undefined.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAM
    >>> first = RatSLAM("openratslam")
    >>> img = (torch.arange(60 * 80).reshape(60, 80) % 251).to(torch.uint8)
    >>> _ = first.step(img, vtrans=0.0, vrot=0.0, dt=1.0)
    >>> session = Multisession(RatSLAM("openratslam"), [first])
    >>> out = session.step(img, vtrans=0.0, vrot=0.0, dt=1.0)   # starts at the known place: type (i)
    >>> session.merged.tolist(), int(session.slam.num_exps), int(out["exp_id"])
    ([[True]], 1, 0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from ..angles import wrap_angle
from .slam import RatSLAM

__all__ = ["MergeEvent", "Multisession", "check_compatible", "check_no_stream_params", "merge_into"]

#: config keys two maps must share to be merged (the pose-cell grid and the template geometry)
COMPATIBLE_KEYS = (
    "pc_dim_xy",
    "pc_dim_th",
    "pc_cell_x_size",
    "template_x_size",
    "template_y_size",
    "image_crop_x_min",
    "image_crop_x_max",
    "image_crop_y_min",
    "image_crop_y_max",
    "vt_normalisation",
    "vt_patch_normalise",
    "vt_min_patch_normalisation_std",
    "vt_panoramic",
    "vt_shift_match",
    "vt_step_match",
)


@dataclass(frozen=True)
class MergeEvent:
    """One merge of a loaded map into one stream's live map.

    ``frame``: the stream's frame count when it merged; ``map_index``: which loaded map; ``template``
    (``u``) and ``experience`` (``e_u``): the matched loaded template and its experience; ``vt_error``,
    ``vt_rad``: the match; ``loaded_templates``, ``loaded_experiences`` (``n_vl``, ``n_el``) and
    ``partial_templates``, ``partial_experiences`` (``n_vp``, ``n_ep``, before the merge, the newest
    included); ``cell_offset``: the whole-cell packet shift (x, y, th cells); ``transform``: ``(dx, dy,
    dth)`` with ``p_u - p_z`` and the rotation angle of Eq. 4.5-4.7."""

    stream: int
    frame: int
    map_index: int
    template: int
    experience: int
    vt_error: float
    vt_rad: float
    loaded_templates: int
    loaded_experiences: int
    partial_templates: int
    partial_experiences: int
    cell_offset: tuple[float, float, float]
    transform: tuple[float, float, float]


def check_no_stream_params(live: RatSLAM, loaded: RatSLAM, where: str) -> None:
    """``ValueError`` (naming ``where``) if ``live`` (the session) or ``loaded`` has per-stream parameters
    (``RatSLAM(..., stream_params=...)``): merging maps with different per-stream parameters is undefined.

    Example:
        >>> a = RatSLAM("openratslam", batch_size=2, stream_params={"vtrans_max": [1.0, 2.0]})
        >>> check_no_stream_params(a, RatSLAM("openratslam"), "demo")
        Traceback (most recent call last):
        ...
        ValueError: demo: this session has per-stream parameters (stream_params: ['vtrans_max']); maps ...
    """
    for what, slam in (("this session", live), ("the loaded map", loaded)):
        if slam.stream_params:
            raise ValueError(
                f"{where}: {what} has per-stream parameters (stream_params: {sorted(slam.stream_params)}); "
                "maps with per-stream parameters cannot be merged (merging maps with different per-stream "
                "parameters is undefined): make them with one config for all streams"
            )


def check_compatible(live: RatSLAM, loaded: RatSLAM, where: str) -> None:
    """``ValueError`` (naming ``where`` and the key) unless ``loaded`` can merge into ``live``: the same
    pose-cell grid and template geometry (:data:`COMPATIBLE_KEYS`), a stream count of 1 or ``B``, and no
    per-stream parameters in either (:func:`check_no_stream_params`)."""
    check_no_stream_params(live, loaded, where)
    for key in COMPATIBLE_KEYS:
        a, b = getattr(live.config, key), getattr(loaded.config, key)
        if a != b:
            raise ValueError(
                f"{where}: {key} = {b!r} in the loaded map but {a!r} in this session: maps with different "
                "pose-cell grids or template geometry cannot be merged"
            )
    if loaded.num_streams not in (1, live.num_streams):
        raise ValueError(
            f"{where}: the loaded map has {loaded.num_streams} streams, expected 1 (one map for every "
            f"stream) or {live.num_streams} (one per stream)"
        )


def _as_session_map(live: RatSLAM, loaded: RatSLAM) -> RatSLAM:
    """``loaded`` as a RatSLAM with ``live``'s config, batch, device and dtype (its one stream repeated
    for every stream when it has one), built through :meth:`RatSLAM.load_state_dict` (so validated);
    ``loaded`` itself is not changed."""
    specs = {prefix: st.spec for prefix, st in live._states().items()}
    state = {}
    for k, v in loaded.state_dict().items():
        prefix, name = k.split(".", 1)
        v = v.to(live.device)
        if specs[prefix].fields[name].dtype == "float":  # the module's float dtype (fixed ones stay)
            v = v.to(live.dtype)
        if loaded.num_streams == 1 and live.num_streams > 1:
            v = v.expand(live.num_streams, *v.shape[1:]).clone()
        state[k] = v
    out = RatSLAM(live.config, live.batch_size, live.device, live.dtype, live.pose_cell_method, live.backend)
    out.load_state_dict(state)
    return out


def merge_into(
    live: RatSLAM,
    loaded: RatSLAM,
    mask: torch.Tensor,
    template: torch.Tensor,
    vt_rad: torch.Tensor,
    *,
    shift_associations: bool = True,
) -> dict[str, torch.Tensor]:
    """Merge ``live`` (the partial map) into ``loaded``'s frame for the streams in ``mask (B,)``, in place
    on ``live`` (Algorithm 1); ``loaded`` (a RatSLAM of the same config and batch) is not changed.

    ``template (B,)``: the matched loaded template ``u`` of each merging stream; ``vt_rad (B,)``: the
    relative angle of the match (rad). Each merging stream's newest template must be the one that matched
    and its newest experience ``e_z`` the current one (true right after the frame that created the
    template). ``shift_associations=False`` leaves operation (iii) out (the thesis's ablation, Fig. 20):
    the partial templates' and experiences' pose-cell coordinates stay in the partial grid's frame.

    Returns per-stream tensors: ``experience`` (``e_u``), ``cell_offset (B, 3)``, ``transform (B, 3)``
    and the counts before the merge (``loaded_templates``, ``loaded_experiences``, ``partial_templates``,
    ``partial_experiences``)."""
    check_no_stream_params(live, loaded, "merge_into")
    m = mask.to(live.device, torch.bool).reshape(live.num_streams)
    B, dev = live.num_streams, live.device
    ar = torch.arange(B, device=dev)
    lv, pc, em = live.local_view, live.pose_cells, live.experience_map
    Llv, Lpc, Lem = loaded.local_view, loaded.pose_cells, loaded.experience_map
    n_vl, n_el = Llv.num_templates.clone(), Lem.num_exps.clone()
    n_vp, n_ep = lv.num_templates.clone(), em.num_exps.clone()
    u = torch.where(m, template.to(dev).long(), torch.zeros_like(n_vl))
    z = (n_ep - 1).clamp(min=0)
    newest = (n_vp - 1).clamp(min=0)
    bad = m & ((n_vp < 1) | (n_ep < 1) | (em.current != n_ep - 1) | (em.exp_vt[ar, z] != n_vp - 1))
    bad = bad | (m & ((u < 0) | (u >= n_vl)))
    if bool(bad.any()):
        b = int(bad.nonzero()[0, 0])
        raise RuntimeError(
            f"merge_into: stream {b} is not right after the frame that created its newest template "
            f"(templates {int(n_vp[b])}, experiences {int(n_ep[b])}, current {int(em.current[b])}) or the "
            f"matched template {int(u[b])} is not a loaded one ({int(n_vl[b])})"
        )
    # the loaded experience of u: the first one made with it (its cell is the template's stored cell)
    of_u = (Lem.exp_vt == u[:, None]) & (
        torch.arange(Lem.exp_vt.shape[1], device=dev)[None, :] < n_el[:, None]
    )
    has = of_u.any(1)
    if bool((m & ~has).any()):
        b = int((m & ~has).nonzero()[0, 0])
        raise RuntimeError(f"merge_into: loaded template {int(u[b])} of stream {b} has no experience")
    e_u = torch.where(has, of_u.float().argmax(1), torch.zeros_like(u))

    # ---- (ii) + (iii): the pose-cell offset, target = u's stored cell turned by the view's angle
    grid = torch.tensor(pc.shape, dtype=pc.vt_cell.dtype, device=dev)
    target = Lpc.vt_cell[ar, u].clone()
    target[:, 2] = target[:, 2] + vt_rad.to(dev, target.dtype) / (2 * math.pi) * grid[2]
    delta = torch.remainder(target - pc.vt_cell[ar, newest], grid)  # (B, 3) cells, in [0, n)
    shift = torch.round(delta).long() % grid.long()
    # the partial grid's frame is turned against the loaded one by the theta offset: cell displacements
    # from P_z turn with it (a rigid motion of the packet's neighbourhood, minimal image on the torus)
    half = grid / 2
    dth_cells = torch.remainder(delta[:, 2] + half[2], grid[2]) - half[2]
    phi = dth_cells * (2 * math.pi / grid[2])
    cphi, sphi = torch.cos(phi), torch.sin(phi)
    p_z_cell = pc.vt_cell[ar, newest]

    def cells_onto(cells: torch.Tensor) -> torch.Tensor:  # (B, N, 3) partial cells -> loaded grid
        d = torch.remainder(cells - p_z_cell[:, None, :] + half, grid) - half  # in [-n/2, n/2)
        x = cphi[:, None] * d[..., 0] - sphi[:, None] * d[..., 1]
        y = sphi[:, None] * d[..., 0] + cphi[:, None] * d[..., 1]
        return torch.remainder(target[:, None, :] + torch.stack([x, y, d[..., 2]], -1), grid)

    # ---- (iv): the rigid transform of the partial map's poses onto the loaded frame
    p_u, p_z = Lem.exp_pose[ar, e_u], em.exp_pose[ar, z]
    dth = wrap_angle(p_u[:, 2] + vt_rad.to(dev, p_u.dtype) - p_z[:, 2])
    c, s = torch.cos(dth), torch.sin(dth)

    def rigid(p: torch.Tensor) -> torch.Tensor:  # p (B, N, 3)
        dx, dy = p[..., 0] - p_z[:, None, 0], p[..., 1] - p_z[:, None, 1]
        x = c[:, None] * dx - s[:, None] * dy + p_u[:, None, 0]
        y = s[:, None] * dx + c[:, None] * dy + p_u[:, None, 1]
        return torch.stack([x, y, wrap_angle(p[..., 2] + dth[:, None])], dim=-1)

    # ---- local view (i): loaded templates, then the partial ones but the newest
    part = lv.state.clone()
    part["num_templates"] = torch.where(m, n_vp - 1, n_vp)
    merged = Llv.state.clone()
    merged.append_slots(part, "T")
    merged["current_id"] = u
    lv.state.take_streams(merged, m)

    # ---- pose cells: associations (shifted unless ablated), decays; the live packet moved by `shift`
    part = pc.state.clone()
    part["num_vt"] = torch.where(m, n_vp - 1, n_vp)
    if shift_associations:
        part["vt_cell"] = cells_onto(part["vt_cell"])
    merged = Lpc.state.clone()
    merged.append_slots(part, "T")
    X, Y, TH = pc.shape
    ix = (torch.arange(X, device=dev)[None, :] - shift[:, 0:1]) % X  # new[x] = old[x - shift]
    iy = (torch.arange(Y, device=dev)[None, :] - shift[:, 1:2]) % Y
    it = (torch.arange(TH, device=dev)[None, :] - shift[:, 2:3]) % TH
    act = pc.activity
    rolled = act[ar[:, None, None, None], ix[:, :, None, None], iy[:, None, :, None], it[:, None, None, :]]
    merged["activity"] = rolled
    merged["centre"] = torch.remainder(pc.centre + shift.to(pc.centre.dtype), grid.to(pc.centre.dtype))
    merged["current_vt"] = u
    merged["vt_delta_rad"] = pc.vt_delta_rad.clone()
    merged["injected"] = pc.injected.clone()
    pc.state.take_streams(merged, m)

    # ---- experience map (iv): transformed partial experiences but e_z, every partial link re-pointed
    part = em.state.clone()
    part["num_exps"] = torch.where(m, n_ep - 1, n_ep)
    part["exp_pose"] = rigid(part["exp_pose"])
    if shift_associations:
        part["exp_pc"] = cells_onto(part["exp_pc"])
    part["exp_vt"] = torch.where(
        part["exp_vt"] == newest[:, None], u[:, None], part["exp_vt"] + n_vl[:, None]
    )

    def exp_id(e: torch.Tensor) -> torch.Tensor:  # partial experience ids -> merged ids (e_z -> e_u)
        shape = (-1,) + (1,) * (e.dim() - 1)
        mapped = torch.where(e == z.reshape(shape), e_u.reshape(shape), e + n_el.reshape(shape))
        return torch.where(e >= 0, mapped, e)

    if live.config.exp_view_angle == "frame":  # e_u's th is th_u; the robot faced th_u + vt_rad at e_z
        vr = vt_rad.to(dev, part["link_facing"].dtype)[:, None]
        into_z, out_of_z = part["link_dst"] == z[:, None], part["link_src"] == z[:, None]
        zero = torch.zeros_like(part["link_facing"])
        part["link_facing"] = wrap_angle(
            part["link_facing"] - torch.where(into_z, vr, zero) + torch.where(out_of_z, vr, zero)
        )
        part["link_heading"] = wrap_angle(part["link_heading"] + torch.where(out_of_z, vr, zero))
    part["link_src"], part["link_dst"] = exp_id(part["link_src"]), exp_id(part["link_dst"])
    merged = Lem.state.clone()
    merged.append_slots(part, "N")
    merged.append_slots(part, "L")
    merged["current"] = e_u
    merged["prev_vt"] = u
    merged["last_current"] = exp_id(em.last_current)
    ax, ay = em.accum_x, em.accum_y  # odometry since the last map event, turned into the loaded frame
    merged["accum_x"], merged["accum_y"] = c * ax - s * ay, s * ax + c * ay
    merged["accum_facing"] = wrap_angle(em.accum_facing + dth.to(em.accum_facing.dtype))
    merged["accum_time"] = em.accum_time.clone()
    merged["last_action"] = em.last_action.clone()
    em.state.take_streams(merged, m)
    live.relocalise = live.relocalise & ~m
    return {
        "experience": e_u,
        "cell_offset": shift.to(torch.float64),
        "transform": torch.stack([p_u[:, 0] - p_z[:, 0], p_u[:, 1] - p_z[:, 1], dth], 1),
        "loaded_templates": n_vl,
        "loaded_experiences": n_el,
        "partial_templates": n_vp,
        "partial_experiences": n_ep,
    }


class Multisession:
    """A RatSLAM session that starts with loaded maps and merges them into its map as it meets them.

    Args:
        slam: the live :class:`RatSLAM` (usually fresh: the partial map).
        maps: loaded maps, each a :class:`RatSLAM` or a map file path (:meth:`RatSLAM.load`); with one
            stream (serving every stream) or ``B``. Checked by :func:`check_compatible`; never changed.
        shift_associations: operation (iii) of the merge (``False``: the thesis's ablation).

    :meth:`step` is :meth:`RatSLAM.step`, then the match of every template created in that frame against
    the loaded maps the stream has not merged yet (the first that matches, in the order given, merges);
    its output's ids, counts and pose are the merged map's. :attr:`merged` ``(B, K)`` says which maps
    each stream has merged, :attr:`events` lists every :class:`MergeEvent`.

    Example:
        >>> import torch
        >>> from torchrl_ratslam.ratslam import RatSLAM
        >>> img = (torch.arange(60 * 80).reshape(60, 80) % 251).to(torch.uint8)
        >>> old = RatSLAM("openratslam"); _ = old.step(img, vtrans=0.0, vrot=0.0, dt=1.0)
        >>> ms = Multisession(RatSLAM("openratslam"), [old])
        >>> _ = ms.step(torch.zeros(60, 80, dtype=torch.uint8), vtrans=0.5, vrot=0.0, dt=1.0)  # new place
        >>> ms.merged.tolist()
        [[False]]
        >>> _ = ms.step(img, vtrans=0.5, vrot=0.0, dt=1.0)                 # the loaded map's place
        >>> ms.merged.tolist(), [e.template for e in ms.events], int(ms.slam.num_exps)
        ([[True]], [0], 2)
    """

    def __init__(
        self, slam: RatSLAM, maps: Sequence[RatSLAM | str | Path], *, shift_associations: bool = True
    ) -> None:
        if not isinstance(slam, RatSLAM):
            raise ValueError(f"Multisession: slam must be a RatSLAM, got {type(slam).__name__}")
        if isinstance(maps, (str, Path, RatSLAM)):
            maps = [maps]
        loaded = []
        for i, m in enumerate(maps):
            where = f"Multisession: maps[{i}]"
            if isinstance(m, (str, Path)):
                where = f"Multisession: map file {str(m)!r}"
                m = RatSLAM.load(m, device=slam.device)
            if not isinstance(m, RatSLAM):
                raise ValueError(f"{where}: expected a RatSLAM or a map file path, got {type(m).__name__}")
            check_compatible(slam, m, where)
            if not bool((m.local_view.num_templates > 0).all()):
                raise ValueError(f"{where}: a loaded map needs at least one template in every stream")
            loaded.append(_as_session_map(slam, m))
        self.slam = slam
        self.maps = loaded
        self.shift_associations = bool(shift_associations)
        self.merged = torch.zeros(slam.num_streams, len(loaded), dtype=torch.bool, device=slam.device)
        self.events: list[MergeEvent] = []

    def step(self, image: Any, vtrans: Any = None, vrot: Any = None, dt: Any = None, **kwargs):
        """One frame (:meth:`RatSLAM.step` arguments), then the merges it triggers; the output as
        :meth:`RatSLAM.step`'s, with ``merged`` ``(*batch,)`` bool (this frame merged) added."""
        out = self.slam.step_flat(image, vtrans, vrot, dt, **kwargs)
        out = self._merge_new(out)
        bs = tuple(self.slam.batch_size)
        return TensorDict(
            {k: v.reshape(bs + tuple(v.shape[1:])) for k, v in out.items()},
            batch_size=bs,
            device=self.slam.device,
        )

    def _merge_new(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        slam = self.slam
        new = out["new_template"].reshape(slam.num_streams)
        merged_now = torch.zeros_like(new)
        if bool(new.any()) and self.maps:
            lv = slam.local_view
            ar = torch.arange(slam.num_streams, device=slam.device)
            view = lv.templates[ar, (lv.num_templates - 1).clamp(min=0)]  # the template made this frame
            for k, loaded in enumerate(self.maps):
                ask = new & ~merged_now & ~self.merged[:, k]
                if not bool(ask.any()):
                    continue
                tid, err, rad = loaded.local_view.match(view)
                hit = ask & (tid >= 0)
                if not bool(hit.any()):
                    continue
                info = merge_into(slam, loaded, hit, tid, rad, shift_associations=self.shift_associations)
                self.merged[:, k] |= hit
                merged_now |= hit
                self._record(k, hit, tid, err, rad, info)
        out = dict(out)
        if bool(merged_now.any()):
            self._rewrite(out, merged_now)
        out["merged"] = merged_now
        return out

    def _record(self, k, hit, tid, err, rad, info) -> None:
        for b in hit.nonzero()[:, 0].tolist():
            self.events.append(
                MergeEvent(
                    stream=b,
                    frame=int(self.slam.frame[b]),
                    map_index=k,
                    template=int(tid[b]),
                    experience=int(info["experience"][b]),
                    vt_error=float(err[b]),
                    vt_rad=float(rad[b]),
                    loaded_templates=int(info["loaded_templates"][b]),
                    loaded_experiences=int(info["loaded_experiences"][b]),
                    partial_templates=int(info["partial_templates"][b]),
                    partial_experiences=int(info["partial_experiences"][b]),
                    cell_offset=tuple(float(v) for v in info["cell_offset"][b]),
                    transform=tuple(float(v) for v in info["transform"][b]),
                )
            )

    def _rewrite(self, out: dict[str, torch.Tensor], m: torch.Tensor) -> None:
        """The merged streams' outputs in the merged map's ids and frame."""
        slam = self.slam
        em, lv = slam.experience_map, slam.local_view
        ar = torch.arange(slam.num_streams, device=slam.device)
        cur = em.current
        out["template_id"] = torch.where(m, lv.current_id, out["template_id"])
        out["new_template"] = out["new_template"] & ~m
        out["exp_id"] = torch.where(m, cur, out["exp_id"])
        out["new_exp"] = out["new_exp"] & ~m
        pose = em.exp_pose[ar, cur.clamp(min=0)].to(out["pose"].dtype)
        out["pose"] = torch.where(m[:, None], pose, out["pose"])
        out["pc_centre"] = torch.where(
            m[:, None], slam.pose_cells.centre.to(out["pc_centre"].dtype), out["pc_centre"]
        )
        out["num_templates"] = lv.num_templates.clone()
        out["num_exps"] = em.num_exps.clone()
