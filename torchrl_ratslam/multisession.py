"""The thesis's multisession studies as hydra runs (:mod:`torchrl_ratslam.experiments.multisession_studies`).

    python -m torchrl_ratslam.multisession                         # the Lab Tour study
    python -m torchrl_ratslam.multisession study=virtual_tour      # or rat_sessions
    python -m torchrl_ratslam.multisession -m study=virtual_tour,lab_tour,rat_sessions
    python -m torchrl_ratslam +experiment=multisession study=virtual_tour   # the same, from the main entry

Each run writes ``results.json``, ``results.md``, ``maps.png`` and (two-session studies) ``stages.png``
into its output directory (``outputs/multisession/<study>``) and prints the table and whether the
acceptance bounds hold. A study's keys (``conf/study/*.yaml``) are checked before any work.

Example:
    >>> from torchrl_ratslam.multisession import study_arguments
    >>> study_arguments({"name": "rats", "tour": "rat", "fps": 5.0, "sessions": 5, "preset": "rat_room"})
    ('rat', {'fps': 5.0, 'preset': 'rat_room', 'n': 5})
"""

from __future__ import annotations

import math
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

__all__ = ["main", "study_arguments"]

_KEYS = {
    "virtual": {"laps", "fps", "preset"},
    "lab": {"laps", "fps", "preset", "start"},
    "rat": {"fps", "seconds", "sessions", "preset"},
}


def study_arguments(study: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """``(kind, kwargs)`` for :func:`~torchrl_ratslam.experiments.multisession_studies.run` from a
    ``study:`` config; ``ValueError`` naming ``study.<key>`` for an unknown tour or key or a bad value."""
    kind = study.get("tour")
    if kind not in _KEYS:
        raise ValueError(f"study.tour = {kind!r}: expected one of {sorted(_KEYS)}")
    kwargs = {k: v for k, v in study.items() if k not in ("name", "tour")}
    extra = sorted(set(kwargs) - _KEYS[kind])
    if extra:
        raise ValueError(f"study: unknown key(s) {extra} for tour {kind!r}; expected {sorted(_KEYS[kind])}")
    for key in ("laps", "fps", "seconds"):
        v = kwargs.get(key, 1.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"study.{key} = {v!r}: expected a number > 0")
    if "sessions" in kwargs:
        n = kwargs.pop("sessions")
        if isinstance(n, bool) or not isinstance(n, int) or n < 2:
            raise ValueError(f"study.sessions = {n!r}: expected a whole number >= 2")
        kwargs["n"] = n
    if "start" in kwargs and not (isinstance(kwargs["start"], (int, float)) and 0 <= kwargs["start"] < 1):
        raise ValueError(f"study.start = {kwargs['start']!r}: expected a fraction of a lap in [0, 1)")
    return kind, kwargs


@hydra.main(version_base=None, config_path="conf", config_name="multisession")
def main(cfg: DictConfig) -> None:
    """CLI entry point (hydra): ``python -m torchrl_ratslam.multisession [study=NAME] [overrides]``."""
    from hydra.core.hydra_config import HydraConfig

    from torchrl_ratslam.experiments.multisession_studies import run, study_table

    kind, kwargs = study_arguments(OmegaConf.to_container(cfg.study, resolve=True))
    out = HydraConfig.get().runtime.output_dir
    res = run(kind, out, **kwargs)
    print(study_table(res))
    checks = {
        k: v
        for k, v in res.items()
        if k in ("within_1_percent", "count_within_2_percent", "ablation_10_percent_more")
    }
    print(f"acceptance: {checks}  ({res['wall_s']} s)\noutputs: {out}")


if __name__ == "__main__":
    main()
