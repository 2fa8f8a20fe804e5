"""Tune RatSLAM's parameters on tours with hydra's Optuna sweeper (thesis 4.2.5, Eq. 4.11).

    python -m torchrl_ratslam.tune                   # score conf/ratslam's preset (virtual_tour) on the tours
    python -m torchrl_ratslam.tune -m                # tune: an Optuna TPE sweep over conf/tune.yaml's space
    python -m torchrl_ratslam.tune -m hydra/launcher=population   # populations as one batched RatSLAM
    python -m torchrl_ratslam.tune -m hydra/launcher=joblib       # trials in parallel processes
    python -m torchrl_ratslam.tune ratslam=lab_tour tune.tours=[lab_eight] tune.odometry=wheel

A run (one trial) drives every tour of ``tune.tours`` with the ``ratslam`` config, scores the maps
(:mod:`torchrl_ratslam.ratslam.tuning`), writes ``trial.json`` (the parameters, the full RatSLAM config,
each tour's score) into its output directory and returns the objective to the sweeper. The sweep's
search space is ``hydra.sweeper.params`` (typed ranges: ``interval``, ``tag(log, ...)``, ``int(...)``,
``choice``); ``hydra.sweeper.sampler.seed`` seeds it. At the end of a sweep the
:class:`TuneSummary` callback writes ``best_preset.yaml``, ``trials.csv``, ``generalisation.md`` /
``.json``, ``objective_history.png`` and ``maps.png`` into the sweep directory
(:func:`~torchrl_ratslam.experiments.tuning.write_summary`).

Example:
    >>> from torchrl_ratslam.tune import compose_tune_config
    >>> cfg = compose_tune_config(["tune.tours=[lab_eight]"])
    >>> list(cfg.tune.tours), cfg.hydra.sweeper.sampler.seed
    (['lab_eight'], 0)
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from torchrl_ratslam.experiments.tuning import TuneSettings, evaluate, write_summary
from torchrl_ratslam.ratslam import RatSLAMConfig

__all__ = ["TuneSummary", "compose_tune_config", "main", "run_trials"]

log = logging.getLogger(__name__)
CONF_DIR = str(Path(__file__).parent / "conf")
TRIAL = "trial.json"


def compose_tune_config(overrides: list[str] | None = None) -> DictConfig:
    """``conf/tune.yaml`` with ``overrides``, the hydra node included (for tests and notebooks)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="tune", overrides=list(overrides or []), return_hydra_config=True)


def settings_of(cfg: DictConfig) -> TuneSettings:
    """The validated ``tune:`` section of a composed config."""
    return TuneSettings.from_dict(OmegaConf.to_container(cfg.tune, resolve=True))


def _ratslam(cfg: DictConfig) -> RatSLAMConfig:
    return RatSLAMConfig.from_dict(OmegaConf.to_container(cfg.ratslam, resolve=True))


def _params(overrides: Sequence[str]) -> dict[str, Any]:
    """The ``ratslam.*`` overrides of a trial, ``{key: value}`` (values parsed as YAML scalars)."""
    out = {}
    for o in overrides:
        k, _, v = o.lstrip("+~").partition("=")
        if k.startswith("ratslam."):
            out[k.removeprefix("ratslam.")] = yaml.safe_load(v) if v else v
    return out


def run_trials(
    cfgs: Sequence[DictConfig],
    out_dirs: Sequence[str | Path],
    overrides: Sequence[Sequence[str]],
    multirun: bool = True,
) -> list[float]:
    """Score the trials ``cfgs`` (their ``ratslam`` configs) on their ``tune.tours`` as one batch; write
    each one's ``trial.json`` into its directory; return the objectives. The trials must share one
    ``tune`` section. A ``ratslam`` config that fails validation raises when ``multirun`` is False and
    is scored ``tune.failure_score`` (a failed trial) in a sweep."""
    settings = settings_of(cfgs[0])
    for c in cfgs[1:]:
        if settings_of(c) != settings:
            raise ValueError("run_trials: the trials of one batch must share the tune: section")
    configs: list[RatSLAMConfig | None] = []
    errors: dict[int, str] = {}
    for i, c in enumerate(cfgs):
        try:
            configs.append(_ratslam(c))
        except ValueError as e:
            if not multirun:
                raise
            configs.append(None)
            errors[i] = f"ValueError: {e}"
    t0 = time.perf_counter()
    good = [i for i, c in enumerate(configs) if c is not None]
    results = dict(zip(good, evaluate([configs[i] for i in good], settings))) if good else {}
    wall = time.perf_counter() - t0
    values = []
    for i, out in enumerate(out_dirs):
        rec: dict[str, Any] = {
            "params": _params(overrides[i]),
            "ratslam": None if configs[i] is None else configs[i].to_dict(),
            "batch_wall_s": round(wall, 3),
            "batch_size": len(cfgs),
        }
        if i in results:
            rec.update(results[i].to_dict())
        else:
            fail = settings.failure_score * len(settings.tours)
            rec.update({"objective": fail, "regularised": fail, "unregularised": None, "failed": True})
            rec["error"] = errors[i]
        path = Path(out) / TRIAL
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(TRIAL + ".tmp")
        tmp.write_text(json.dumps(rec, indent=2) + "\n")
        tmp.replace(path)
        values.append(float(rec["objective"]))
        _log_trial(rec, settings)
    return values


def _log_trial(rec: dict[str, Any], settings: TuneSettings) -> None:
    tours = rec.get("tours", {})
    parts = []
    for name, s in tours.items():
        if s["failed"]:
            parts.append(f"{name}: failed ({s['failed']})")
        else:
            parts.append(
                f"{name}: ICP {s['icp_error']:.4f} m, {s['experiences']} exps, R {s['ratio']:.2f}, "
                f"Eq.4.11 {s['objective']:.4f}"
            )
    unreg = rec.get("unregularised")
    log.info(
        "objective %.6g (%s; Eq. 4.10 sum %s) | %s",
        rec["objective"],
        settings.objective,
        "n/a" if unreg is None or not math.isfinite(unreg) else f"{unreg:.4f} m",
        " | ".join(parts) or rec.get("error", ""),
    )


class TuneSummary(Callback):
    """Hydra callback: at the end of a tuning sweep, :func:`~torchrl_ratslam.experiments.tuning.write_summary`
    of ``hydra.sweep.dir`` (the default parameters are the sweep's ``ratslam`` config, before the trials'
    overrides). Never fails the sweep: an error is logged.

    Example:
        >>> TuneSummary(plots=False).plots
        False
    """

    def __init__(self, plots: bool = True) -> None:
        self.plots = bool(plots)
        self.last: dict[str, Any] | None = None

    def on_multirun_start(self, config: Any, **kwargs: Any) -> None:
        """Validate the ``tune:`` section and the default ``ratslam`` config before any trial runs."""
        settings_of(config)
        _ratslam(config)

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        try:
            sweep = Path(str(config.hydra.sweep.dir))
            self.last = write_summary(sweep, _ratslam(config), settings_of(config), plots=self.plots)
            b = self.last
            log.info(
                "tuning: best trial %d of %d (objective %.6g, %d failed trials): %s; written %s",
                b["best_trial"],
                b["trials"],
                b["best_objective"],
                b["failed_trials"],
                b["best_params"],
                sweep / "best_preset.yaml",
            )
            for name, row in b["tours"].items():
                d, t = row["default"], row["tuned"]
                log.info(
                    "  %-14s %-5s Eq. 4.11 default %s -> tuned %s | ICP default %s -> tuned %s m",
                    name,
                    row["split"],
                    _fmt(d["objective"]),
                    _fmt(t["objective"]),
                    _fmt(d["icp_error"]),
                    _fmt(t["icp_error"]),
                )
        except Exception:  # a summary must never fail the sweep
            log.exception("tuning summary failed")


def _fmt(v: Any) -> str:
    return "failed" if v is None else f"{v:.4f}"


def require_optuna() -> None:
    """Exit with the install command when hydra's Optuna sweeper (the ``[tune]`` extra) is missing: hydra
    would otherwise fail composing ``conf/tune.yaml`` with "Could not find 'hydra/sweeper/optuna'"."""
    import importlib.util

    if importlib.util.find_spec("hydra_plugins.hydra_optuna_sweeper") is None:
        raise SystemExit(
            "python -m torchrl_ratslam.tune needs hydra's Optuna sweeper: pip install -e \".[tune]\" "
            "(or pip install hydra-optuna-sweeper)"
        )


@hydra.main(version_base=None, config_path="conf", config_name="tune")
def _main(cfg: DictConfig) -> float:
    """CLI entry point (hydra): ``python -m torchrl_ratslam.tune [-m] [overrides]``; returns the objective."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    settings_of(cfg)  # a bad tune: section fails before any work, in a sweep too
    multirun = hc.mode == RunMode.MULTIRUN
    value = run_trials([cfg], [hc.runtime.output_dir], [list(hc.overrides.task)], multirun=multirun)[0]
    if not multirun:
        print(f"objective: {value:.6g}   outputs: {hc.runtime.output_dir}")
    return value


def main() -> None:
    """CLI entry point: :func:`require_optuna`, then the hydra app (``python -m torchrl_ratslam.tune``)."""
    require_optuna()
    _main()


if __name__ == "__main__":
    main()
