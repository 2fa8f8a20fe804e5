"""Example files shipped with the package: OpenRatSLAM-format config files.

Example:
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig, example_config_path
    >>> path = example_config_path("irat")
    >>> path.name
    'config_irataus.txt.in'
    >>> RatSLAMConfig.from_openratslam_file(path) == RatSLAMConfig.from_preset("irat")
    True
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["EXAMPLE_CONFIGS", "example_config_path"]

_DATA = Path(__file__).resolve().parent / "data"

#: preset name -> the OpenRatSLAM config file shipped in ``torchrl_ratslam/ratslam/data``
EXAMPLE_CONFIGS: dict[str, str] = {"irat": "config_irataus.txt.in"}


def example_config_path(name: str = "irat") -> Path:
    """The path of the shipped OpenRatSLAM ``key=value`` config file of preset ``name`` (``irat``: the
    iRat's ``config_irataus.txt.in``, equal to ``RatSLAMConfig.from_preset("irat")``).

    Example:
        >>> from torchrl_ratslam.ratslam import example_config_path
        >>> example_config_path("irat").is_file()
        True
    """
    if name not in EXAMPLE_CONFIGS:
        raise ValueError(f"example_config_path: name = {name!r}; expected one of {sorted(EXAMPLE_CONFIGS)}")
    path = _DATA / EXAMPLE_CONFIGS[name]
    if not path.is_file():
        raise ValueError(
            f"example_config_path: {str(path)!r} is missing; the package data was not installed "
            "(pyproject's [tool.setuptools.package-data] must list ratslam/data/*.txt.in)"
        )
    return path
