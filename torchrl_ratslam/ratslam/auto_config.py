"""The ``auto`` preset: a RatSLAM config derived from the frame size and the kind of odometry.

Every other preset is tuned to one camera (OpenRatSLAM's datasets, the thesis's tours, our panoramic
maze). ``auto`` is what :class:`~torchrl_ratslam.transforms.RatSLAMTransform` uses when it is given no
preset: it reads the env's frame size and builds a config for it. The derivation, value by value:

- **Crops**: the whole frame, for the templates and for visual odometry.
- **Templates**: the frame block-averaged by the smallest integer factor ``f`` that brings its longer
  side to at most 32 pixels (56x56 -> 28x28, 64x64 -> 32x32, 84x84 -> 28x28, 480x640 -> 24x32): enough
  to tell rendered places apart, cheap to compare.
- **Matching**: ``vt_match_threshold`` 0.003 (mean absolute difference, images in [0, 1]). Rendered
  worlds repeat a view exactly (difference 0), and two views that differ by one tile of a 7x7 egocentric
  grid view differ by about 0.006, so half of that separates them. With ``odometry="action"`` the turns
  are exact, so there is nothing for a column shift to correct: ``vt_shift_match`` 0. Otherwise 7 % of
  the template width, as OpenRatSLAM's iRat config (4 of 60 columns).
- **Pose cells**: OpenRatSLAM's 21 x 21 torus and 36 heading cells (a quarter turn is exactly 9 cells),
  one cell per ``step_length`` metres (one cell per step of an action-odometry table; 1 m otherwise).
- **Views against odometry**: ``pc_vt_inject_energy`` 0.3 (twice OpenRatSLAM's 0.15), so a seen view
  pulls the packet back within a step or two after a move that the odometry reports but that did not
  happen (a move into a wall), and ``exp_delta_pc_threshold`` 3 cells, so such a move does not split a
  place into two experiences. Measured on MiniGrid FourRooms (README, "Your own environment").
- **Which views inject**: OpenRatSLAM's defaults (the 10 newest templates do not inject, and a view
  seen again in a row decays). On a fully mapped world that leaves the last 10 places without view
  correction, so the ``maze`` preset turns both off. Here the defaults are kept on purpose. The
  newest views then follow the odometry, and odometry is what tells apart places that look the same. On
  FourRooms (2,000 / 5,000 random steps) the defaults give 95.0 / 96.4 % consistency at 0.74 / 0.77
  nodes per true state. ``pc_vt_recent_exclusion=0, vt_active_decay=0.1`` gives 99.9 / 99.9 %, but only
  0.59 / 0.60 nodes per state: one node per distinct view, with look-alike places merged. Pass those two
  as overrides when a stable node matters more than telling look-alike places apart.
- **Map frame**: ``exp_initial_em_deg`` 0, so the map's x axis is heading 0 of the odometry (and of an
  allocentric action table); OpenRatSLAM starts its maps facing 90 degrees.

These values suit rendered worlds whose views repeat exactly (grid worlds, simulators). For a real
camera, start from the dataset preset closest to it (``irat``, ``stlucia``, ``newcollege``) and tune.

Example:
    >>> cfg = auto_config(56, 56, odometry="action", step_length=1.0)
    >>> cfg.template_x_size, cfg.template_y_size, cfg.vt_shift_match, cfg.pc_cell_x_size
    (28, 28, 0, 1.0)
"""

from __future__ import annotations

import math
from typing import Any

from .config import RatSLAMConfig

__all__ = ["AUTO_ODOMETRY", "auto_config"]

#: Where the motion comes from: an action-to-motion table, the env's odometry, or visual odometry.
AUTO_ODOMETRY = ("action", "env", "visual")
_TEMPLATE_SIDE = 32  # the longer template side, at most


def auto_config(
    height: int, width: int, *, odometry: str = "env", step_length: float | None = None, **overrides: Any
) -> RatSLAMConfig:
    """The ``auto`` preset for ``height x width`` frames (see the module docstring for each value).

    Args:
        height, width: the frame size in pixels (integers >= 1).
        odometry: ``"action"`` (an action-to-motion table), ``"env"`` (the env's odometry) or
            ``"visual"`` (none: visual odometry).
        step_length: metres per pose cell (with ``"action"``: the longest move of the table); default 1.
        overrides: any :class:`RatSLAMConfig` field, applied last.

    Example:
        >>> auto_config(480, 640).template_x_size
        32
    """
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"auto_config: {name}={v!r}, expected an integer >= 1 (pixels)")
    if odometry not in AUTO_ODOMETRY:
        raise ValueError(f"auto_config: odometry={odometry!r}, expected one of {list(AUTO_ODOMETRY)}")
    if step_length is None:
        step_length = 1.0
    if isinstance(step_length, bool) or not isinstance(step_length, int | float) or not (
        math.isfinite(step_length) and step_length > 0
    ):
        raise ValueError(f"auto_config: step_length={step_length!r}, expected a finite number > 0 (metres)")
    f = max(1, math.ceil(max(height, width) / _TEMPLATE_SIDE))
    tx, ty = max(1, width // f), max(1, height // f)
    values: dict[str, Any] = dict(
        image_crop_x_min=0,
        image_crop_x_max=width,
        image_crop_y_min=0,
        image_crop_y_max=height,
        template_x_size=tx,
        template_y_size=ty,
        vt_match_threshold=0.003,
        vt_shift_match=0 if odometry == "action" else max(1, round(0.07 * tx)),
        vt_step_match=1,
        vtrans_image_x_min=0,
        vtrans_image_x_max=width,
        vtrans_image_y_min=0,
        vtrans_image_y_max=height,
        vrot_image_x_min=0,
        vrot_image_x_max=width,
        vrot_image_y_min=0,
        vrot_image_y_max=height,
        pc_dim_xy=21,
        pc_dim_th=36,
        pc_cell_x_size=float(step_length),
        pc_vt_inject_energy=0.3,
        exp_delta_pc_threshold=3.0,
        exp_initial_em_deg=0.0,
    )
    values.update(overrides)
    return RatSLAMConfig.from_dict(values)
