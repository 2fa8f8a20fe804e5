"""RatSLAM parameters: OpenRatSLAM names, presets, validation and a reader for OpenRatSLAM config files.

Every parameter of thesis Table 1 and of OpenRatSLAM's code is a typed field of :class:`RatSLAMConfig`
with OpenRatSLAM's code default. Presets:

* ``openratslam``: OpenRatSLAM's code defaults (pose cells 21x21x36).
* ``irat``, ``stlucia``, ``newcollege``: OpenRatSLAM's dataset configs (``config_irataus.txt.in``,
  ``config_stlucia.txt.in``, ``config_oxford_newcollege.txt.in``).
* ``virtual_tour``, ``lab_tour``: thesis Table 2.
* ``maze``: ours, tuned so that one cell of our rendered mazes becomes one experience.
* ``rat_room``: ours, tuned to a 1 m rat room (the Sargolini box of ``Tour.rat``; docs/tours.md).

Example:
    >>> cfg = RatSLAMConfig.from_preset("irat")
    >>> cfg.pc_dim_xy, cfg.pc_dim_th
    (11, 36)
    >>> cfg.replace(exp_loops=5).exp_loops
    5
"""

from __future__ import annotations

import configparser
import dataclasses
import math
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_ratslam.config_fields import check_fields, choice_field, config_field

__all__ = [
    "RatSLAMConfig",
    "PRESETS",
    "OPENRATSLAM_SEMANTICS",
    "PER_STREAM_KEYS",
    "check_stream_params",
    "stream_values",
]


_field = config_field  # the package's one declaration style (torchrl_ratslam.config_fields)
_choice = choice_field


@dataclass(frozen=True)
class RatSLAMConfig:
    """All RatSLAM parameters (OpenRatSLAM names; thesis Table 1).

    Crop bounds of ``-1`` mean "to the image edge". Use :meth:`from_preset`,
    :meth:`from_openratslam_file`, :meth:`from_dict` or the constructor; every constructor validates
    and raises ``ValueError`` naming the offending key.

    Example:
        >>> RatSLAMConfig(vt_match_threshold=0.05).vt_match_threshold
        0.05
        >>> RatSLAMConfig(pc_dim_xy=0)
        Traceback (most recent call last):
        ...
        ValueError: RatSLAMConfig.pc_dim_xy = 0: expected an integer >= 1 ...
    """

    # --- local view cells -------------------------------------------------------------------------
    image_crop_x_min: int = _field(0, "first image column used for templates", lo=0)
    image_crop_x_max: int = _field(-1, "one past the last column (-1: image width)", lo=-1)
    image_crop_y_min: int = _field(0, "first image row used for templates", lo=0)
    image_crop_y_max: int = _field(-1, "one past the last row (-1: image height)", lo=-1)
    template_x_size: int = _field(1, "template width after block-mean resize", lo=1)
    template_y_size: int = _field(1, "template height after block-mean resize", lo=1)
    vt_shift_match: int = _field(25, "max column shift S (non-panoramic)", lo=0)
    vt_step_match: int = _field(5, "column step between compared shifts", lo=1)
    vt_match_threshold: float = _field(0.03, "mean abs difference under which a template matches", lo=0.0)
    vt_active_decay: float = _field(1.0, "decay added when a template repeats; floor of all decays", lo=0.0)
    vt_normalisation: float = _field(0.0, "scale template so its mean equals this (0: off)", lo=0.0, hi=1.0)
    vt_patch_normalise: int = _field(0, "patch normalisation half width p (0: off)", lo=0)
    vt_min_patch_normalisation_std: float = _field(0.0, "std under which a patch maps to 0.5", lo=0.0)
    vt_panoramic: bool = _field(False, "compare with circular column shifts (360 degree images)")
    vt_panoramic_column_order: str = _choice(
        "ccw",
        "panoramic only: which way the column index of a 360-degree image turns, seen from above. 'ccw' "
        "(OpenRatSLAM's comparison, current[c] with template[(c + o) mod X]) or 'cw' (camera order, left "
        "to right, as this project's renderer draws: current[(c + o) mod X] with template[c]); vt_rad is "
        "then the heading change since the template was stored",
        ("ccw", "cw"),
    )
    # --- pose cell network ------------------------------------------------------------------------
    pc_dim_xy: int = _field(21, "pose cells along x and y", lo=1)
    pc_dim_th: int = _field(36, "pose cells along theta", lo=1)
    pc_w_e_dim: int = _field(7, "excitation kernel width (odd)", lo=1)
    pc_w_i_dim: int = _field(5, "inhibition kernel width (odd)", lo=1)
    pc_w_e_var: float = _field(1.0, "excitation kernel standard deviation (cells)", lo=0.0, lo_open=True)
    pc_w_i_var: float = _field(2.0, "inhibition kernel standard deviation (cells)", lo=0.0, lo_open=True)
    pc_global_inhib: float = _field(0.00002, "global inhibition subtracted from every cell", lo=0.0)
    pc_vt_inject_energy: float = _field(0.15, "view-cell injection energy (thesis delta)", lo=0.0)
    pc_cell_x_size: float = _field(1.0, "metres per pose cell", lo=0.0, lo_open=True)
    pc_vt_restore: float = _field(0.05, "decay restored per template event", lo=0.0)
    pc_cells_to_avg: int = _field(3, "half width of the window used to find the packet centre", lo=0)
    pc_vt_recent_exclusion: int = _field(
        10, "the most recent N templates do not inject (OpenRatSLAM hard-codes 10)", lo=0
    )
    pc_path_integration_order: str = _choice(
        "rotate_translate",
        "order of the two path-integration moves within a frame: 'rotate_translate' (the order the "
        "experience map integrates odometry in) or 'translate_rotate' (OpenRatSLAM's pose cells)",
        ("rotate_translate", "translate_rotate"),
    )
    pc_max_cells_per_frame: float | None = _field(
        None,
        "most cells path integration translates the packet in one frame (null: pc_dim_xy); a faster "
        "frame (a sensor glitch) is clipped to it, with a one-time warning",
        lo=0.0,
        lo_open=True,
    )
    exp_delta_pc_threshold: float = _field(2.0, "pose-cell distance that makes a new experience", lo=0.0)
    # --- experience map ---------------------------------------------------------------------------
    exp_view_angle: str = _choice(
        "frame",
        "which view angle the experience map uses: 'frame' (this frame's template angle corrects the "
        "packet's theta, faces new experiences and links, and sets the facing after a jump; right also "
        "for the 10 most recent templates, which do not inject) or 'injection' (OpenRatSLAM: the angle "
        "of the last view injection corrects the theta and enters loop-closure links and jumps)",
        ("frame", "injection"),
    )
    exp_relaxation: str = _choice(
        "jacobi",
        "relaxation scheme: 'jacobi' (all links at once, degree-normalised, every frame) or "
        "'gauss_seidel' (OpenRatSLAM: links one at a time in place, by source experience then creation "
        "order, on frames that create an experience or close a loop)",
        ("jacobi", "gauss_seidel"),
    )
    exp_first_experience: str = _choice(
        "origin",
        "where the first experience goes: 'origin' ((0, 0, exp_initial_em_deg), accumulators reset) or "
        "'odometry' (OpenRatSLAM: at the first frame's odometry, accumulators kept, so the first link "
        "also counts the first frame's travel)",
        ("origin", "odometry"),
    )
    exp_correction: float = _field(0.5, "relaxation correction rate alpha (Eq. 2.13)", lo=0.0, hi=1.0)
    exp_loops: int = _field(10, "relaxation passes per frame", lo=0)
    exp_initial_em_deg: float = _field(90.0, "heading of the first experience (degrees)")
    # --- visual odometry --------------------------------------------------------------------------
    vtrans_image_x_min: int = _field(0, "translation crop first column", lo=0)
    vtrans_image_x_max: int = _field(-1, "translation crop end column (-1: width)", lo=-1)
    vtrans_image_y_min: int = _field(0, "translation crop first row", lo=0)
    vtrans_image_y_max: int = _field(-1, "translation crop end row (-1: height)", lo=-1)
    vrot_image_x_min: int = _field(0, "rotation crop first column", lo=0)
    vrot_image_x_max: int = _field(-1, "rotation crop end column (-1: width)", lo=-1)
    vrot_image_y_min: int = _field(0, "rotation crop first row", lo=0)
    vrot_image_y_max: int = _field(-1, "rotation crop end row (-1: height)", lo=-1)
    camera_fov_deg: float = _field(50.0, "horizontal field of view (degrees)", lo=0.0, hi=360.0, lo_open=True)
    camera_hz: float = _field(10.0, "frame rate used to turn pixel shifts into rates", lo=0.0, lo_open=True)
    vtrans_scaling: float = _field(100.0, "translation per unit profile difference", lo=0.0)
    vtrans_max: float = _field(20.0, "cap on estimated translation speed", lo=0.0)
    vo_max_shift: int = _field(40, "largest profile shift searched (pixels)", lo=1)

    def __post_init__(self) -> None:
        check_fields(self, "RatSLAMConfig", coerce=False)
        for name in ("pc_w_e_dim", "pc_w_i_dim"):
            if getattr(self, name) % 2 != 1:
                raise ValueError(f"RatSLAMConfig.{name} = {getattr(self, name)}: expected an odd integer")
        for a, b in (
            ("image_crop_x_min", "image_crop_x_max"),
            ("image_crop_y_min", "image_crop_y_max"),
            ("vtrans_image_x_min", "vtrans_image_x_max"),
            ("vtrans_image_y_min", "vtrans_image_y_max"),
            ("vrot_image_x_min", "vrot_image_x_max"),
            ("vrot_image_y_min", "vrot_image_y_max"),
        ):
            hi_v = getattr(self, b)
            if hi_v != -1 and hi_v <= getattr(self, a):
                raise ValueError(
                    f"RatSLAMConfig.{b} = {hi_v}: expected -1 or a value > {a} = {getattr(self, a)}"
                )
        if (
            not self.vt_panoramic
            and 2 * self.vt_shift_match >= self.template_x_size
            and self.template_x_size > 1
        ):
            raise ValueError(
                f"RatSLAMConfig.vt_shift_match = {self.vt_shift_match}: expected 2*vt_shift_match < "
                f"template_x_size = {self.template_x_size} (non-panoramic matching needs an overlap)"
            )

    # ------------------------------------------------------------------------------------------------
    def replace(self, **changes: Any) -> RatSLAMConfig:
        """A copy with some fields changed (validated)."""
        return RatSLAMConfig.from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{name: value}`` of every field (JSON serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, strict: bool = True) -> RatSLAMConfig:
        """Build from a mapping; unknown keys raise (``strict``) or warn.

        Accepts the thesis spelling ``vt_patch_normalization`` / ``vt_normalization`` as aliases.
        Integral floats (``4.0``) are accepted for integer fields; numeric strings are parsed.
        """
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in dict(d).items():
            name = _ALIASES.get(key, key)
            if name not in known:
                if strict:
                    raise ValueError(f"RatSLAMConfig: unknown key {key!r}; known keys: {sorted(known)}")
                warnings.warn(f"RatSLAMConfig: ignoring unknown key {key!r}", stacklevel=2)
                continue
            kwargs[name] = _coerce(name, known[name].type, value)
        return cls(**kwargs)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> RatSLAMConfig:
        """One of :data:`PRESETS` (``openratslam``, ``irat``, ``stlucia``, ``newcollege``,
        ``virtual_tour``, ``lab_tour``, ``maze``, ``rat_room``), optionally with overrides."""
        if name not in PRESETS:
            raise ValueError(
                f"RatSLAMConfig.from_preset: unknown preset {name!r}; expected one of {sorted(PRESETS)}"
            )
        return cls.from_dict({**PRESETS[name], **overrides})

    @classmethod
    def from_openratslam_file(cls, path: str | Path, **overrides: Any) -> RatSLAMConfig:
        """Read an OpenRatSLAM ``key=value`` config file (e.g. ``config_irataus.txt.in``).

        Sections ``[ratslam]`` and ``[visual_odometry]`` are read; ``[general]`` and ``[draw]``
        (ROS topics, drawing windows) are ignored; unknown keys in the read sections warn.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"RatSLAMConfig.from_openratslam_file: no such file {str(path)!r}")
        parser = configparser.ConfigParser(
            interpolation=None, strict=False, inline_comment_prefixes=("#", ";")
        )
        text = path.read_text()
        if not text.lstrip().startswith("["):
            text = "[ratslam]\n" + text
        try:
            parser.read_string(text, source=str(path))
        except configparser.Error as e:
            raise ValueError(f"RatSLAMConfig.from_openratslam_file: cannot parse {str(path)!r}: {e}") from e
        values: dict[str, Any] = {}
        known = {f.name for f in fields(cls)} | set(_ALIASES)
        for section in parser.sections():
            if section in _ROS_ONLY_SECTIONS:
                continue
            for key, value in parser.items(section):
                if key in _ROS_ONLY_KEYS:
                    continue
                if key not in known:
                    warnings.warn(
                        f"{path.name}: [{section}] {key}={value} is not a RatSLAM parameter; ignored",
                        stacklevel=2,
                    )
                    continue
                values[key] = value
        values.update(overrides)
        return cls.from_dict(values)

    @property
    def pc_c_size_th(self) -> float:
        """Radians per theta cell."""
        return 2.0 * math.pi / self.pc_dim_th


_ALIASES = {"vt_patch_normalization": "vt_patch_normalise", "vt_normalization": "vt_normalisation"}
_ROS_ONLY_SECTIONS = {"general", "draw"}
_ROS_ONLY_KEYS = {"topic_root", "media_path", "image_file", "enable"}


def _coerce(name: str, typ: Any, value: Any) -> Any:
    typ = typ if isinstance(typ, str) else getattr(typ, "__name__", str(typ))
    if typ == "str":
        return value.strip() if isinstance(value, str) else value  # checked against its choices later
    if isinstance(value, str):
        s = value.strip()
        try:
            value = float(s) if any(c in s for c in ".eE") or typ == "float" else int(s)
        except ValueError:
            raise ValueError(f"RatSLAMConfig.{name} = {value!r}: expected a number") from None
    if typ == "bool":
        if isinstance(value, bool):
            return value
        if isinstance(value, int | float) and value in (0, 1):
            return bool(value)
        raise ValueError(f"RatSLAMConfig.{name} = {value!r}: expected 0/1 or a bool")
    if typ == "int" and isinstance(value, float) and value.is_integer():
        return int(value)
    if typ == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


PRESETS: dict[str, dict[str, Any]] = {
    "openratslam": {},
    # OpenRatSLAM config_irataus.txt.in
    "irat": dict(
        image_crop_y_max=150,
        template_x_size=60,
        template_y_size=20,
        vt_shift_match=4,
        vt_step_match=1,
        vt_match_threshold=0.03,
        vt_active_decay=1.0,
        pc_dim_xy=11,
        pc_vt_inject_energy=0.1,
        pc_cell_x_size=0.015,
        exp_delta_pc_threshold=2.0,
        exp_loops=20,
        exp_initial_em_deg=140.0,
    ),
    # OpenRatSLAM config_stlucia.txt.in
    "stlucia": dict(
        image_crop_x_min=40,
        image_crop_x_max=600,
        image_crop_y_min=150,
        image_crop_y_max=300,
        vt_match_threshold=0.085,
        template_x_size=60,
        template_y_size=10,
        vt_shift_match=5,
        vt_step_match=1,
        vt_normalisation=0.4,
        pc_vt_restore=0.04,
        pc_cell_x_size=2.0,
        pc_dim_xy=30,
        exp_delta_pc_threshold=1.0,
        pc_vt_inject_energy=0.15,
        vt_active_decay=1.0,
        exp_loops=20,
        vtrans_image_x_min=195,
        vtrans_image_x_max=475,
        vtrans_image_y_min=270,
        vtrans_image_y_max=430,
        vrot_image_x_min=195,
        vrot_image_x_max=475,
        vrot_image_y_min=75,
        vrot_image_y_max=240,
        camera_fov_deg=53.0,
        camera_hz=10.0,
        vtrans_scaling=1000.0,
        vtrans_max=20.0,
    ),
    # OpenRatSLAM config_oxford_newcollege.txt.in
    "newcollege": dict(
        vt_match_threshold=0.054,
        template_x_size=60,
        template_y_size=10,
        vt_panoramic=True,
        vt_patch_normalise=2,
        pc_cell_x_size=1.0,
        pc_dim_xy=30,
        exp_delta_pc_threshold=2.0,
        pc_vt_inject_energy=0.2,
        vt_active_decay=1.0,
        exp_loops=100,
    ),
    # thesis Table 2, Virtual Tour (256x64 panoramic virtual robot)
    "virtual_tour": dict(
        vtrans_image_x_min=0,
        vtrans_image_x_max=256,
        vtrans_image_y_min=0,
        vtrans_image_y_max=64,
        vtrans_scaling=10.0,
        vtrans_max=0.1,
        vrot_image_x_min=0,
        vrot_image_x_max=256,
        vrot_image_y_min=0,
        vrot_image_y_max=64,
        camera_fov_deg=360.0,
        camera_hz=1.0,
        vt_panoramic=False,
        vt_match_threshold=0.05,
        vt_shift_match=5,
        vt_step_match=2,
        vt_normalisation=0.5,
        vt_active_decay=1.5,
        template_x_size=128,
        template_y_size=32,
        pc_vt_restore=0.05,
        pc_dim_xy=80,
        pc_vt_inject_energy=0.06,
        pc_dim_th=35,
        exp_delta_pc_threshold=4.0,
        pc_cell_x_size=1.0,
        exp_loops=250,
        exp_initial_em_deg=140.0,
    ),
    # thesis Table 2, Lab Tour (640x480 monocular RoboDeck camera)
    "lab_tour": dict(
        vtrans_image_x_min=80,
        vtrans_image_x_max=560,
        vtrans_image_y_min=240,
        vtrans_image_y_max=360,
        vtrans_scaling=10.0,
        vtrans_max=0.1,
        vrot_image_x_min=80,
        vrot_image_x_max=560,
        vrot_image_y_min=240,
        vrot_image_y_max=360,
        camera_fov_deg=50.0,
        camera_hz=1.0,
        vt_panoramic=False,
        vt_match_threshold=0.04,
        vt_shift_match=4,
        vt_step_match=1,
        vt_normalisation=0.5,
        vt_active_decay=1.0,
        template_x_size=80,
        template_y_size=60,
        pc_vt_restore=0.05,
        pc_dim_xy=80,
        pc_vt_inject_energy=0.5,
        pc_dim_th=36,
        exp_delta_pc_threshold=1.0,
        pc_cell_x_size=1.0,
        exp_loops=250,
        exp_initial_em_deg=90.0,
    ),
    # ours: rendered 64x256 panoramic maze frames, one maze cell = one experience; why each value:
    # docs/maze_preset.md. The maze's views are unique (smallest distinct-cell distance after normalisation
    # 0.131 Tolman, 0.083 open field), so the pose cells only carry the packet between views: a 16 x 16 x 24
    # torus at 1 m/cell is enough and ~5x cheaper than 24 x 24 x 36. Every known view injects (each step is
    # another place, so the newest templates are not the frames just seen), a view seen again after a
    # blocked move keeps injecting (small decay), and a revisit counts as a new place only past 4 cells.
    "maze": dict(
        vt_panoramic=True,
        vt_panoramic_column_order="cw",  # our renderer's columns run clockwise (docs/local_view.md)
        template_x_size=64,
        template_y_size=16,
        vt_step_match=1,
        vt_shift_match=0,
        vt_match_threshold=0.06,
        vt_normalisation=0.5,
        vt_active_decay=0.1,
        pc_dim_xy=16,
        pc_dim_th=24,
        pc_cell_x_size=1.0,
        pc_vt_inject_energy=0.3,
        pc_vt_restore=0.05,
        pc_vt_recent_exclusion=0,
        exp_delta_pc_threshold=4.0,
        exp_loops=20,
        exp_initial_em_deg=0.0,
        vtrans_scaling=10.0,
        vtrans_max=1.0,
        camera_fov_deg=360.0,
        camera_hz=1.0,
    ),
    # ours: a 1 m rat room (Sargolini box, Tour.rat) seen through 64x256 panoramas, odometry given; why each
    # value: docs/tours.md. 2 cm cells (the rat moves ~1 cm a frame at 10 fps, at most ~3.5 cm) on a 64-cell
    # torus (1.28 m > the room: no wrap inside it); experiences every 2 cells (4 cm); 64x16 rotation-
    # invariant templates matching under 0.01 (measured: such views lie 1.4 cm apart, at most ~9 cm).
    "rat_room": dict(
        vt_panoramic=True,
        vt_panoramic_column_order="cw",  # our renderer's columns run clockwise (docs/local_view.md)
        template_x_size=64,
        template_y_size=16,
        vt_step_match=1,
        vt_shift_match=0,
        vt_match_threshold=0.01,
        vt_normalisation=0.5,
        vt_active_decay=1.0,
        pc_dim_xy=64,
        pc_dim_th=36,
        pc_cell_x_size=0.02,
        pc_vt_inject_energy=0.1,
        pc_vt_restore=0.05,
        exp_delta_pc_threshold=2.0,
        exp_loops=20,
        exp_initial_em_deg=0.0,
        camera_fov_deg=360.0,
        camera_hz=10.0,
        vtrans_max=1.0,
    ),
}

#: The settings that make torchrl-ratslam compute what OpenRatSLAM's C++ classes compute (docs/fidelity.md):
#: ``RatSLAMConfig.from_openratslam_file(path, **OPENRATSLAM_SEMANTICS)``.
OPENRATSLAM_SEMANTICS: dict[str, str] = {
    "pc_path_integration_order": "translate_rotate",
    "exp_view_angle": "injection",
    "exp_relaxation": "gauss_seidel",
    "exp_first_experience": "odometry",
}


#: The parameters that may take one value per stream in one batched RatSLAM (``RatSLAM(config,
#: batch_size=B, stream_params={key: B values})`` or ``RatSLAM.from_configs``): a population of
#: parameter sets runs as the B streams of one RatSLAM. Every other parameter shapes the state (grid and
#: template sizes) or the code path, so it is one value for all streams.
PER_STREAM_KEYS: tuple[str, ...] = (
    "vt_match_threshold",
    "pc_vt_inject_energy",
    "exp_delta_pc_threshold",
    "pc_cell_x_size",
    "vtrans_scaling",
    "vtrans_max",
)


def check_stream_params(
    config: RatSLAMConfig,
    stream_params: Any,
    num_streams: int,
    where: str = "RatSLAM",
    batch_shape: tuple[int, ...] | None = None,
) -> dict[str, np.ndarray]:
    """Validated per-stream parameters: ``{key: (num_streams,) float64 array}`` (fresh copies), keys in
    :data:`PER_STREAM_KEYS` order; ``{}`` for ``None``.

    ``stream_params`` maps a key of :data:`PER_STREAM_KEYS` to ``num_streams`` values (a list, numpy
    array or tensor of the flattened batch, or of ``batch_shape``) or to one scalar (the same value for
    every stream). Each value must pass the :class:`RatSLAMConfig` check of its field (it is tried as
    ``config.replace(key=value)``); NaN is refused. Errors are ``ValueError`` naming ``where`` and the key.

    Example:
        >>> cfg = RatSLAMConfig()
        >>> check_stream_params(cfg, {"vt_match_threshold": [0.02, 0.05]}, 2)["vt_match_threshold"].tolist()
        [0.02, 0.05]
        >>> check_stream_params(cfg, {"exp_loops": [1, 2]}, 2)
        Traceback (most recent call last):
        ...
        ValueError: RatSLAM: stream_params key 'exp_loops' cannot vary per stream; allowed keys: ...
    """
    if stream_params is None:
        return {}
    if not hasattr(stream_params, "keys") or not hasattr(stream_params, "__getitem__"):
        raise ValueError(
            f"{where}: stream_params must be a mapping from keys of PER_STREAM_KEYS to values, got "
            f"{type(stream_params).__name__}"
        )
    for key in stream_params.keys():
        if key not in PER_STREAM_KEYS:
            raise ValueError(
                f"{where}: stream_params key {key!r} cannot vary per stream; allowed keys: "
                f"{list(PER_STREAM_KEYS)}"
            )
    out: dict[str, np.ndarray] = {}
    for key in PER_STREAM_KEYS:
        if key in stream_params:
            out[key] = _stream_array(config, key, stream_params[key], num_streams, where, batch_shape)
    return out


def _stream_array(
    config: RatSLAMConfig, key: str, value: Any, n: int, where: str, batch_shape: tuple[int, ...] | None
) -> np.ndarray:
    """One key's ``(n,)`` float64 values, checked (see :func:`check_stream_params`)."""
    name = f"stream_params[{key!r}]"
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor, without importing torch here
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {name} = {value!r}: expected numbers ({e})") from None
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{where}: {name} has dtype {arr.dtype}: expected real numbers")
    arr = arr.astype(np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.shape != (n,) and not (batch_shape is not None and arr.shape == tuple(batch_shape)):
        raise ValueError(
            f"{where}: {name} has shape {arr.shape}: expected {n} values (one per stream) or a scalar"
        )
    arr = np.ascontiguousarray(arr.reshape(n))
    for b in range(n):
        if math.isnan(arr[b]):
            raise ValueError(f"{where}: {name}[{b}] is NaN: expected a number")
    for v in np.unique(arr):
        try:
            config.replace(**{key: float(v)})
        except ValueError as e:
            b = int(np.flatnonzero(arr == v)[0])
            raise ValueError(f"{where}: {name}[{b}]: {e}") from None
    return arr


def stream_values(
    config: RatSLAMConfig, stream_params: dict[str, np.ndarray], key: str, n: int
) -> np.ndarray:
    """``(n,)`` float64 values of ``key`` per stream: ``stream_params[key]`` (validated by
    :func:`check_stream_params`) or ``config``'s value for every stream.

    Example:
        >>> stream_values(RatSLAMConfig(), {}, "vtrans_max", 3).tolist()
        [20.0, 20.0, 20.0]
    """
    if key in stream_params:
        return stream_params[key]
    return np.full(n, float(getattr(config, key)))
