"""A hydra launcher that runs a batch of tuning trials as one population: one batched RatSLAM whose streams
hold the trials' parameter sets, instead of one RatSLAM per trial.

Select it with ``hydra/launcher=population`` (``conf/hydra/launcher/population.yaml``) for
``python -m torchrl_ratslam.tune -m``; the Optuna sweeper hands it ``hydra.sweeper.n_jobs`` trials at a
time. Each trial still gets its own job directory (``.hydra/`` configs, ``tune.log``, ``trial.json``),
exactly as with hydra's basic launcher, and its objective goes back to the sweeper; what changes is that the
trials' RatSLAM runs happen together (:func:`~torchrl_ratslam.tune.run_trials`, which groups the trials that
differ only in :data:`~torchrl_ratslam.ratslam.PER_STREAM_KEYS` into one RatSLAM each). It serves the tuning
app only: its task function is not called.

Example:
    >>> PopulationLauncher().config is None
    True
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, open_dict

__all__ = ["PopulationLauncher"]

log = logging.getLogger(__name__)


class PopulationLauncher(Launcher):
    """Hydra launcher: a batch of ``torchrl_ratslam.tune`` trials as one batched RatSLAM (see the module)."""

    def __init__(self) -> None:
        super().__init__()
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from torchrl_ratslam.tune import run_trials

        setup_globals()
        assert self.config is not None and self.hydra_context is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        Path(str(self.config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
        log.info(f"Launching {len(job_overrides)} jobs as one population")
        collected: list[tuple[DictConfig, str]] = []

        def collect(cfg: DictConfig) -> None:  # set up the job (its directory, .hydra/), run nothing yet
            collected.append((cfg, HydraConfig.get().runtime.output_dir))

        rets: list[JobReturn] = []
        for i, overrides in enumerate(job_overrides):
            idx = initial_job_idx + i
            log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
            sweep_config = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
            with open_dict(sweep_config):
                sweep_config.hydra.job.id = idx
                sweep_config.hydra.job.num = idx
            ret = run_job(
                hydra_context=self.hydra_context,
                task_function=collect,
                config=sweep_config,
                job_dir_key="hydra.sweep.dir",
                job_subdir_key="hydra.sweep.subdir",
            )
            rets.append(ret)
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        ok = [i for i, r in enumerate(rets) if r.status == JobStatus.COMPLETED]
        if ok:
            try:
                values = run_trials(
                    [collected[k][0] for k in range(len(ok))],
                    [collected[k][1] for k in range(len(ok))],
                    [list(job_overrides[i]) for i in ok],
                    multirun=True,
                )
                for i, v in zip(ok, values):
                    rets[i].return_value = v
            except Exception as e:  # the whole batch failed: each job reports the error to the sweeper
                for i in ok:
                    rets[i].status, rets[i].return_value = JobStatus.FAILED, e
        return rets

    def __repr__(self) -> str:
        return "PopulationLauncher()"

