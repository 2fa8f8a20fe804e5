"""What :class:`~torchrl_ratslam.transforms.RatSLAMTransform` reads from the env it is added to.

Three things: the number of discrete actions (from the action spec; continuous actions are refused with
the way out), the layout of the image (``HW``, ``HWC``, ``CHW``, ``FHW``, ``FHWC`` or ``FCHW``: grey or
colour, channels first or last, one frame or a stack of ``F``) and, from both, the frames RatSLAM eats:
``(B, F, H, W)`` grey or ``(B, F, H, W, 3)`` colour.

A layout is read from the shape of one stream's image when the shape says it unambiguously. A leading
axis of 3 or 4 (``(3, H, W)``) may be RGB channels first (torchrl's ``ToTensorImage``) or a stack of 3
grey frames; such shapes need the layout from somewhere else: the ``pixel_layout`` argument, a
``ToTensorImage`` on the pixels earlier in the env's transforms (channels first), or the env itself
(an env may declare ``pixel_layouts = {key: layout}``, as the maze envs of this package do).

Example:
    >>> import torch
    >>> infer_layout((64, 64, 3), "pixels")
    'HWC'
    >>> infer_layout((8, 64, 256), "pixels")
    'FHW'
    >>> to_frames(torch.zeros(2, 3, 56, 56), 1, "CHW").shape  # channels first -> (B, F, H, W, 3)
    torch.Size([2, 1, 56, 56, 3])
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torchrl.data import Categorical, OneHot

__all__ = ["LAYOUTS", "action_count", "declared_layout", "infer_layout", "to_frames"]

#: The image layouts, letters for the axes after the batch: F frames, C channels (1 grey, 3 RGB, 4 RGBA:
#: alpha is dropped), H rows, W columns.
LAYOUTS = ("HW", "HWC", "CHW", "FHW", "FHWC", "FCHW")
_CHANNELS = (1, 3, 4)


def check_layout(layout: Any) -> str | None:
    """``None`` (read it from the env) or one of :data:`LAYOUTS`; ``ValueError`` otherwise."""
    if layout is None:
        return None
    if layout not in LAYOUTS:
        raise ValueError(
            f"RatSLAMTransform: pixel_layout={layout!r}, expected None or one of {list(LAYOUTS)}"
        )
    return layout


def infer_layout(shape: tuple[int, ...], key: Any, declared: str | None = None) -> str:
    """The layout of one stream's image of ``shape`` (the axes after the batch).

    ``declared`` (an explicit ``pixel_layout``, or what the env or its transforms say) wins when its rank
    fits; otherwise the shape decides and an ambiguous one raises ``ValueError`` naming the choices.

    Example:
        >>> infer_layout((3, 84, 84), "pixels", declared="CHW")
        'CHW'
    """
    shape = tuple(int(s) for s in shape)
    if declared is not None:
        if len(declared) != len(shape):
            raise ValueError(
                f"{key}: pixel_layout={declared!r} has {len(declared)} axes, the image has shape {shape} "
                f"after the batch (pixel_layout)"
            )
        _check_channels(shape, declared, key)
        return declared
    ch = [s in _CHANNELS for s in shape]
    layout = None
    if len(shape) == 2:
        layout = "HW"
    elif len(shape) == 3:
        first, last = ch[0], ch[2]
        if last and not first:
            layout = "HWC"
        elif shape[0] == 1 and not last:
            layout = "CHW"  # one grey channel first: the same frame as FHW with F = 1
        elif not first and not last:
            layout = "FHW"
        elif first and not last:
            raise ValueError(
                f"{key}: an image of shape {shape} after the batch is ambiguous: {shape[0]} channels first "
                f"(CHW, e.g. after torchrl's ToTensorImage) or {shape[0]} stacked grey frames (FHW); pass "
                "pixel_layout='CHW' or pixel_layout='FHW' (pixel_layout)"
            )
    elif len(shape) == 4:
        if ch[3] and not ch[1]:
            layout = "FHWC"
        elif ch[1] and not ch[3]:
            layout = "FCHW"
    if layout is None:
        raise ValueError(
            f"{key}: cannot tell the layout of an image of shape {shape} after the batch; pass pixel_layout, "
            f"one of {list(LAYOUTS)} (F frames, C = 1, 3 or 4 channels, H rows, W columns; pixel_layout)"
        )
    return layout


def _check_channels(shape: tuple[int, ...], layout: str, key: Any) -> None:
    if "C" in layout and shape[layout.index("C")] not in _CHANNELS:
        raise ValueError(
            f"{key}: pixel_layout={layout!r} puts {shape[layout.index('C')]} channels on axis "
            f"{layout.index('C')} of shape {shape}, expected 1 (grey), 3 (RGB) or 4 (RGBA) (pixel_layout)"
        )


def to_frames(px: torch.Tensor, nb: int, layout: str) -> torch.Tensor:
    """``px`` (``nb`` batch axes, then ``layout``) as RatSLAM frames ``(B, F, H, W)`` (grey) or
    ``(B, F, H, W, 3)`` (RGB; RGBA loses its alpha). Raises ``ValueError`` if the rank does not fit."""
    if px.dim() != nb + len(layout):
        raise ValueError(f"rank {px.dim() - nb} after the batch, the layout {layout!r} has {len(layout)}")
    x = px.reshape(math.prod(px.shape[:nb]), *px.shape[nb:])
    if "F" not in layout:
        x = x.unsqueeze(1)
        layout = "F" + layout
    if layout == "FCHW":
        x = x.permute(0, 1, 3, 4, 2)
    if "C" in layout:
        c = x.shape[-1]
        x = x[..., 0] if c == 1 else (x[..., :3] if c == 4 else x)
    return x


def action_count(spec: Any, key: Any) -> int | None:
    """The number of discrete actions of ``spec`` (``Categorical`` or ``OneHot``), ``None`` when there is
    no spec; ``ValueError`` naming the spec for anything RatSLAM's action masks cannot index.

    Example:
        >>> action_count(Categorical(3), "action")
        3
    """
    if spec is None:
        return None
    boxes = getattr(getattr(spec, "space", None), "boxes", None)  # MultiCategorical / MultiOneHot
    if boxes is not None:
        if len(boxes) == 1 and hasattr(boxes[0], "n"):  # one choice, e.g. torchrl's ActionDiscretizer
            return int(boxes[0].n)
        raise ValueError(
            f"{key}: the env's action spec is a {type(spec).__name__} with {len(boxes)} discrete choices per "
            "step; RatSLAMTransform needs one (a Categorical or OneHot spec; action_key)"
        )
    if isinstance(spec, OneHot):
        return int(spec.shape[-1])
    if isinstance(spec, Categorical):
        return int(spec.space.n)
    dtype = getattr(spec, "dtype", None)
    if dtype is not None and dtype.is_floating_point:
        raise ValueError(
            f"{key}: the env's action spec is continuous ({type(spec).__name__}, shape {tuple(spec.shape)}, "
            f"{dtype}); RatSLAMTransform's nodes and action masks need discrete actions. Discretise it "
            "first: put torchrl's ActionDiscretizer(num_intervals=N) before RatSLAMTransform in the env's "
            "transforms, so the agent picks one of N actions (action_key)"
        )
    raise ValueError(
        f"{key}: the env's action spec is a {type(spec).__name__} (shape {tuple(spec.shape)}); expected one "
        "discrete choice per step, a Categorical or a OneHot spec (action_key)"
    )


def declared_layout(parent: Any, key: Any, rank: int) -> str | None:
    """The layout the env declares for ``key``: a ``ToTensorImage`` on it among the parent's transforms
    means channels first; otherwise an env attribute ``pixel_layouts = {key: layout}`` (on the base env or,
    for a gymnasium env wrapped by torchrl, on its unwrapped env). ``None`` if nothing says."""
    if parent is None:
        return None
    from torchrl.envs.transforms import ToTensorImage

    transform = getattr(parent, "transform", None)
    for t in list(transform) if transform is not None else []:
        if isinstance(t, ToTensorImage) and key in [*t.out_keys, *t.in_keys]:
            return {3: "CHW", 4: "FCHW"}.get(rank)
    base = getattr(parent, "base_env", parent)
    for env in (base, getattr(getattr(base, "_env", None), "unwrapped", None)):
        layouts = getattr(env, "pixel_layouts", None)
        if isinstance(layouts, dict) and key in layouts and len(layouts[key]) == rank:
            return layouts[key]
    return None


def env_preset(parent: Any) -> str | None:
    """A RatSLAM preset the env recommends for its own images (attribute ``ratslam_preset``), or ``None``."""
    if parent is None:
        return None
    base = getattr(parent, "base_env", parent)
    for env in (base, getattr(getattr(base, "_env", None), "unwrapped", None)):
        preset = getattr(env, "ratslam_preset", None)
        if isinstance(preset, str):
            return preset
    return None
