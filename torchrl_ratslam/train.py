"""Train an SR agent on a RatSLAM-transformed maze (hydra entry point).

    python -m torchrl_ratslam.train env=tolman agent=dyna_dsr policy=epsilon_greedy seed=0
    python -m torchrl_ratslam.train env=blodgett policy=inhibition_greedy policy.beta=5 simulations=8
    python -m torchrl_ratslam.train -m seed=0,1,2          # a sweep, one run directory per seed

The env (``conf/env``) is wrapped in a :class:`~torchrl_ratslam.transforms.RatSLAMTransform` built from
``conf/ratslam`` (a full RatSLAMConfig), the agent (``conf/agent``) and policy (``conf/policy``) come
from :mod:`torchrl_ratslam.agents`, and :class:`~torchrl_ratslam.experiments.training.TrainingLoop` runs the
trials through ``torchrl.collectors.Collector`` and the replay memory (``agent.memory``: table or fifo).
The run directory receives ``run.json`` (the run's config and overrides, written first), ``train/``
(TorchRL CSV logs of escape latency, reward and known states per trial), ``results.csv`` (one row per
simulation and trial), ``checkpoint.json`` + ``checkpoints/<n>/`` (one consistent snapshot of the run,
safetensors + JSON, see :mod:`~torchrl_ratslam.experiments.checkpoint`), ``map.safetensors`` (the
RatSLAM map and topology graph) and figures: ``learning_curve.png``, ``experience_map.png``,
``sr_matrix.png``. ``resume=true hydra.run.dir=<that directory>`` continues a run exactly, with its own
recorded overrides (:mod:`~torchrl_ratslam.experiments.run_record`).

Example:
    >>> from torchrl_ratslam.train import compose_config, run
    >>> cfg = compose_config(["env=blodgett", "trials=2", "progress=false", "plots=false"])
    >>> cfg.env.layout, cfg.agent.name
    ('blodgett', 'dyna_dsr')
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import Compose, ExcludeTransform, TransformedEnv

from torchrl_ratslam.agents import build_agent, build_policy
from torchrl_ratslam.agents.factory import build_memory, policy_config
from torchrl_ratslam.experiments.checkpoint import has_checkpoint, read_checkpoint
from torchrl_ratslam.experiments.csv_logs import HeaderCSVLogger
from torchrl_ratslam.experiments.protocol import experiment_spec
from torchrl_ratslam.experiments.run_record import (
    RESUMABLE_CHANGES,
    RUN_RECORD,
    config_differences,
    merged_overrides,
    read_run_record,
    results_csv,
    write_if_changed,
    write_run_record,
)
from torchrl_ratslam.experiments.training import TrainingLoop, TrainResult, agent_config
from torchrl_ratslam.ratslam import RatSLAMConfig
from torchrl_ratslam.transforms import RatSLAMTransform, find_ratslam_transform, premap

__all__ = ["build_env", "compose_config", "main", "run"]

CONF_DIR = str(Path(__file__).parent / "conf")
MAP_NAME = "map.safetensors"


def compose_config(overrides: list[str] | None = None, config_name: str = "train") -> DictConfig:
    """The hydra config with ``overrides`` (for notebooks and tests; the CLI uses :func:`main`)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name=config_name, overrides=list(overrides or []))


def build_env(cfg: DictConfig, simulations: int | None = None) -> TransformedEnv:
    """``conf/env`` as a natively batched TorchRL env (``simulations`` streams) + RatSLAMTransform, then
    ``ExcludeTransform`` of the pixels (the agents learn from nodes; find the transform with
    :func:`~torchrl_ratslam.transforms.find_ratslam_transform`).

    The env is ``hydra.utils.instantiate`` of ``conf/env`` (``_target_``, default
    :func:`~torchrl_ratslam.envs.make_maze_env`) with ``backend="torchrl"``, ``batch_size=simulations``,
    the run's seed when the env's is null, ``max_steps`` when the run sets it and, for the maze,
    ``render_frames`` from ``transform.view_frames`` unless the env config sets it; a ``_target_`` of your
    own receives the same keyword arguments and must return a TorchRL env of batch size
    ``(simulations,)``. ``simulations`` overrides ``cfg.simulations`` (an experiment runs its arms side by
    side: arms x simulations streams)."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    env_kw: dict[str, Any] = OmegaConf.to_container(cfg.env, resolve=True)
    target = env_kw.pop("_target_", None) or "torchrl_ratslam.envs.make_maze_env"
    env_kw["backend"] = "torchrl"
    env_kw["batch_size"] = int(cfg.simulations if simulations is None else simulations)
    if env_kw.get("seed") is None:
        env_kw["seed"] = int(cfg.seed)
    if cfg.max_steps is not None:  # the maze truncates trials itself (keeps the transform un-cloned)
        env_kw["max_steps"] = int(cfg.max_steps)
    if target == "torchrl_ratslam.envs.make_maze_env" and "render_frames" not in env_kw:
        # the transform matches only the last frame of a move: render only it (same results, tested)
        env_kw["render_frames"] = "last" if cfg.transform.view_frames == "last" else "all"
    try:
        base = instantiate({"_target_": target, **env_kw}, _convert_="all")
    except InstantiationException as e:  # a bad env value: say which, without hydra's wrapping
        cause = e.__cause__
        if isinstance(cause, (ValueError, TypeError)):
            raise ValueError(f"env ({target}): {cause}") from cause
        raise
    ratslam_cfg = RatSLAMConfig.from_dict(OmegaConf.to_container(cfg.ratslam, resolve=True))
    t = cfg.transform
    transform = RatSLAMTransform(
        ratslam_cfg,
        max_nodes=int(t.max_nodes),
        grow=True,
        min_range=float(t.min_range),
        min_move=float(t.min_move),
        view_frames=str(t.view_frames),
        clear_on_reset=bool(t.clear_on_reset),
        initial_map=t.get("initial_map"),
    )
    # the agent learns from nodes: the panoramas end at the transform, so the collector does not stack and
    # clone 8 frames per stream twice per step (11 % of a step at B = 30, benchmarks/profile_training.py)
    return TransformedEnv(base, Compose(transform, ExcludeTransform(transform.pixels_key)))


#: the run's top-level keys: (type, smallest value); checked strictly before any work
_TOP_LEVEL = {
    "seed": (int, 0),
    "simulations": (int, 1),
    "trials": (int, 1),
    "checkpoint_every": (int, 1),
    "premap": (bool, None),
    "progress": (bool, None),
    "plots": (bool, None),
}


#: ``transform.*`` keys: (type, smallest value, choices)
_TRANSFORM = {
    "max_nodes": (int, 1, None),
    "min_range": (float, 0.0, None),
    "min_move": (float, 0.0, None),
    "view_frames": (str, None, ("last", "all")),
    "clear_on_reset": (bool, None, None),
    "initial_map": (str, None, None),  # null or a map file (checked in check_config)
}


def check_config(cfg: DictConfig) -> None:
    """Validate the whole run config before any work, each error naming its key: the top-level values,
    ``transform.*``, and the ``agent``, ``policy`` and ``ratslam`` groups (the env group is checked by its
    own factory when the env is built, before training starts)."""
    check_top_level(cfg)
    t = cfg.get("transform")
    unknown = sorted(set(t or {}) - set(_TRANSFORM))
    if unknown:
        raise ValueError(f"transform: unknown key(s) {unknown}; expected some of {sorted(_TRANSFORM)}")
    initial = t.get("initial_map")
    if initial is not None and not (isinstance(initial, str) and Path(initial).is_file()):
        raise ValueError(f"transform.initial_map={initial!r}: expected null or an existing map file")
    for key, (kind, lo, choices) in _TRANSFORM.items():
        if key == "initial_map":
            continue
        v = t.get(key)
        ok = isinstance(v, kind) and not (kind is not bool and isinstance(v, bool))
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            ok = True
        if not ok or (lo is not None and not v >= lo) or (choices is not None and v not in choices):
            what = {int: f"an integer >= {lo}", float: f"a number >= {lo}", bool: "true or false"}.get(
                kind, f"one of {choices}"
            )
            raise ValueError(f"transform.{key}={v!r}: expected {what}")
    agent_config(cfg.agent)
    policy_config(cfg.policy)
    RatSLAMConfig.from_dict(OmegaConf.to_container(cfg.ratslam, resolve=True))


def check_top_level(cfg: DictConfig) -> None:
    """Refuse top-level values of the wrong type or range before any work, naming the key (``trials=abc``,
    ``seed=1.5`` or ``resume=maybe`` would otherwise be truncated, coerced or fail mid-run)."""
    if cfg.get("resume") not in (True, False, "auto"):
        raise ValueError(f"resume={cfg.get('resume')!r}: expected true, false or auto")
    for key, (kind, lo) in _TOP_LEVEL.items():
        v = cfg.get(key)
        name = "an integer" if kind is int else "true or false"
        if isinstance(v, bool) != (kind is bool) or not isinstance(v, kind):
            raise ValueError(f"{key}={v!r}: expected {name}")
        if lo is not None and v < lo:
            raise ValueError(f"{key}={v!r}: expected an integer >= {lo}")


def _finished_result(out: Path, trials: int, simulations: int) -> TrainResult | None:
    """The result stored in ``out``'s checkpoint when every simulation completed all ``trials`` there,
    else None (also without a checkpoint yet)."""
    if not has_checkpoint(out):
        return None
    state, files = read_checkpoint(out)
    stats = state.get("stats", {})
    done, lat = stats.get("done"), stats.get("lat")
    if not isinstance(done, torch.Tensor) or not isinstance(lat, torch.Tensor):
        raise ValueError(f"resume=true: the checkpoint in {str(out)!r} holds no trial tables")
    if lat.shape[:2] != (trials, simulations) or int(done.min()) < trials:
        return None
    shape = (trials, simulations)
    return TrainResult(
        lat.reshape(shape), stats["rew"].reshape(shape), stats["known"].reshape(shape), done.clone()
    )


def resume_config(
    out: Path, overrides: list[str], config_name: str = "train"
) -> tuple[DictConfig, list[str]]:
    """The config of the run in ``out`` (its recorded overrides, updated by ``overrides``, on the primary
    config ``config_name`` it was started from: ``train``, or ``suite`` for a point of the chapter-5
    suite) and the merged overrides; for ``resume=true`` from the command line."""
    from hydra import compose
    from hydra.core.global_hydra import GlobalHydra

    merged = merged_overrides(read_run_record(out), overrides)
    if GlobalHydra.instance().is_initialized():  # inside the hydra app (the CLI)
        return compose(config_name=config_name, overrides=[*merged, "resume=true"]), merged
    return compose_config([*merged, "resume=true"], config_name=config_name), merged


def _group_seed(group_seed: Any, run_seed: int) -> int:
    """A group's own seed (``agent.seed``, ``policy.seed``) when set, else the run's."""
    return int(run_seed) if group_seed is None else int(group_seed)


def run(
    cfg: DictConfig, out_dir: str | Path | None = None, overrides: list[str] | None = None
) -> TrainResult | dict:
    """Build env, transform, agent and policy from ``cfg``, train, and write logs, map and figures.
    ``overrides`` (the command line, recorded in the checkpoint for ``resume=true``) defaults to none.
    With an ``experiment`` group (``+experiment=NAME``) the run is that experiment's point
    (:mod:`torchrl_ratslam.experiments.runner`) and returns its summary dict; otherwise a
    :class:`TrainResult`. ``resume=auto`` (the experiments' setting) continues the run in ``out`` when
    there is one and starts afresh otherwise; ``resume=true`` insists on a run to continue."""
    check_config(cfg)
    spec = experiment_spec(cfg) if cfg.get("experiment") is not None else None
    threads = cfg.get("threads")
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads={threads!r}: expected null (torch's default) or an integer >= 1")
        torch.set_num_threads(int(threads))
    out = Path(out_dir) if out_dir is not None else Path.cwd()
    config = OmegaConf.to_container(cfg, resolve=True)
    resume = cfg.resume is True or (cfg.resume == "auto" and (out / RUN_RECORD).exists())
    if resume:
        diff = config_differences(read_run_record(out)["config"], config)
        if diff:
            raise ValueError(
                f"resume=true: the config differs from the one {str(out)!r} was started with (only "
                f"{', '.join(RESUMABLE_CHANGES)} may change): " + "; ".join(diff)
            )
        finished = None if spec is not None else _finished_result(out, int(cfg.trials), int(cfg.simulations))
        if finished is not None:  # nothing left to run: files are left as they are (or repaired)
            write_if_changed(out / "results.csv", results_csv(finished.rows()))
            return finished
    elif has_checkpoint(out):
        raise ValueError(
            f"{str(out)!r} already holds a run with a checkpoint: resume=true continues it; pass another "
            "hydra.run.dir to start afresh"
        )
    torch.manual_seed(int(cfg.seed))
    streams = spec.num_streams if spec is not None else int(cfg.simulations)
    env = build_env(cfg, simulations=streams)  # checks the env group too, before anything is written
    write_run_record(out, config, list(overrides or []))
    transform = find_ratslam_transform(env)
    premap_log = None
    if bool(cfg.premap) and not has_checkpoint(out):  # a resumed run's map comes from its checkpoint
        premap_log = premap(env, progress=bool(cfg.progress))
    if spec is not None:
        from torchrl_ratslam.experiments.runner import run_experiment

        loop_kwargs = loop_arguments(cfg, streams, out, resume)
        with _run_log(out):
            summary = run_experiment(cfg, env, out, loop_kwargs, premap_log)
        transform.save(out / MAP_NAME)
        env.close()
        return summary
    loop = build_loop(cfg, env, out, resume=resume)
    agent = loop.agent
    result = loop.run()
    transform.save(out / MAP_NAME)
    write_if_changed(out / "results.csv", results_csv(result.rows()))
    if bool(cfg.plots):
        _figures(cfg, env, agent, result, out)
    env.close()
    return result


def build_loop(cfg: DictConfig, env: TransformedEnv, out: Path, resume: bool | None = None) -> TrainingLoop:
    """The agent, policy, replay memory and :class:`TrainingLoop` of a run of ``cfg`` on ``env`` (from
    :func:`build_env`), logging and checkpointing into ``out``: what :func:`run` trains (benchmarks build
    the same loop through this)."""
    streams = int(env.batch_size[0]) if len(env.batch_size) else 1
    kwargs = loop_arguments(cfg, streams, out, cfg.resume is True if resume is None else resume)
    return TrainingLoop(env, trials=int(cfg.trials), **kwargs)


def loop_arguments(cfg: DictConfig, streams: int, out: Path, resume: bool) -> dict[str, Any]:
    """The keyword arguments of the :class:`TrainingLoop` of a run over ``streams`` env streams: the agents
    (one per stream), policy, replay memory, logger and checkpointing into ``out``."""
    B = int(streams)
    a_cfg = agent_config(cfg.agent)
    agent = build_agent(
        cfg.agent, n_states=a_cfg.max_nodes, batch_size=(B,), seed=_group_seed(cfg.agent.seed, cfg.seed)
    )
    policy = build_policy(cfg.policy, seed=_group_seed(cfg.policy.seed, cfg.seed))
    memory = build_memory(cfg.agent, n_states=a_cfg.max_nodes, batch_size=(B,), seed=0)
    return {
        "agent": agent,
        "policy": policy,
        "max_steps": None,
        "memory": memory,
        "replays_per_step": a_cfg.replays_per_step,
        "logger": _logger(str(cfg.get("logger", "csv")), out),
        "checkpoint_dir": out,
        "checkpoint_every": int(cfg.checkpoint_every),
        "resume": bool(resume),
        "progress": bool(cfg.progress),
        "seed": int(cfg.seed),
    }


@contextmanager
def _run_log(out: Path):
    """``out/train.log`` receives the package's log records (hydra's CLI already writes that file; a run
    from Python gets its own handler for the run's duration)."""
    path = (out / "train.log").resolve()
    root = logging.getLogger()
    if any(getattr(h, "baseFilename", None) == str(path) for h in root.handlers):
        yield
        return
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    pkg = logging.getLogger("torchrl_ratslam")
    level = pkg.level
    pkg.addHandler(handler)
    if pkg.getEffectiveLevel() > logging.INFO:
        pkg.setLevel(logging.INFO)
    try:
        yield
    finally:
        pkg.removeHandler(handler)
        pkg.setLevel(level)
        handler.close()


def _logger(kind: str, out: Path):
    """TorchRL logger for per-trial scalars: ``csv`` (default) or ``tensorboard`` (needs the package)."""
    if kind == "csv":  # TorchRL's CSV logger, with a header line in each file
        return HeaderCSVLogger(exp_name="train", log_dir=str(out))
    if kind == "tensorboard":
        try:
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            return TensorboardLogger(exp_name="train", log_dir=str(out))
        except (ImportError, ModuleNotFoundError) as e:
            raise ValueError(f"logger=tensorboard needs the tensorboard package ({e})") from None
    raise ValueError(f"logger: expected 'csv' or 'tensorboard', got {kind!r}")


def _figures(cfg: DictConfig, env: TransformedEnv, agent, result: TrainResult, out: Path) -> None:
    """``learning_curve.png``, ``experience_map.png`` (over the maze, map (0, 0) at the start pose) and,
    for agents with an SR, ``sr_matrix.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_ratslam.experiments.plots import plot_experience_map, plot_learning_curve, plot_sr_matrix

    def save(fig, name: str) -> None:
        fig.savefig(out / name, dpi=120)
        plt.close(fig)

    name = f"{cfg.agent.name} / {cfg.policy.name} on {cfg.env.layout}"
    fig, _ = plot_learning_curve(result.escape_latency, title=name)
    save(fig, "learning_curve.png")
    maze = env.base_env
    x, y, _ = maze.start_pose()
    transform = find_ratslam_transform(env)
    fig, _ = plot_experience_map(transform, 0, world=maze.world, origin=(float(x), float(y)))
    save(fig, "experience_map.png")
    sr = _first_sr_matrix(agent)
    if sr is not None:
        n = int(transform.num_nodes.reshape(-1)[0])
        fig, _ = plot_sr_matrix(sr, n_nodes=n, title=f"SR along the greedy action ({cfg.agent.name})")
        save(fig, "sr_matrix.png")


def _first_sr_matrix(agent) -> torch.Tensor | None:
    """The first simulation's SR matrix along the greedy action (or the agent's only one); None without."""
    sr = None
    if hasattr(agent, "greedy_sr_matrix"):
        sr = agent.greedy_sr_matrix()
    elif hasattr(agent, "sr_matrix"):
        sr = agent.sr_matrix()
    return None if sr is None else sr.reshape(-1, *sr.shape[-2:])[0]


@hydra.main(version_base=None, config_path="conf", config_name="train")
def main(cfg: DictConfig) -> None:
    """CLI entry point (hydra): ``python -m torchrl_ratslam.train [overrides]``."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    overrides = [o for o in hc.overrides.task if o.split("=", 1)[0].lstrip("+~") != "resume"]
    resuming = cfg.get("resume") is True or (cfg.get("resume") == "auto" and (out / RUN_RECORD).exists())
    if resuming:  # the run's own overrides first, then today's
        cfg, overrides = resume_config(out, overrides, hc.job.config_name or "train")
    result = run(cfg, out, overrides=overrides)
    if isinstance(result, dict):  # an experiment: its summary was logged (console and train.log)
        print(f"outputs: {out}")
        return
    lat = result.escape_latency.double()
    lat[lat < 0] = float("nan")
    per_trial = lat.reshape(lat.shape[0], -1).nanmean(1)
    print(
        f"escape latency per trial (mean over {cfg.simulations} simulation(s)): "
        f"{[round(float(v), 1) for v in per_trial]}"
    )
    print(f"outputs: {out}")


if __name__ == "__main__":
    main()
