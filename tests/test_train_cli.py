"""The hydra training entry point: config composition, a short run, outputs, resume, bad config."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
import torch

from torchrl_ratslam.experiments.checkpoint import read_checkpoint
from torchrl_ratslam.train import compose_config, run
from torchrl_ratslam.transforms import find_ratslam_transform

FAST = ["env=blodgett", "env.frames_per_step=2", "max_steps=40", "progress=false"]


def test_compose_swaps_groups_from_the_command_line():
    cfg = compose_config(["env=tolman", "agent=tabular_sr", "policy=inhibition_greedy", "policy.beta=10"])
    assert cfg.env.layout == "tolman" and cfg.agent.name == "tabular_sr"
    assert cfg.policy.name == "inhibition_greedy" and cfg.policy.beta == 10
    assert cfg.ratslam.pc_dim_xy == 16  # the maze preset, every key overridable
    assert cfg.policy.tau == 0.5 and cfg.simulations == 4  # main-job defaults (thesis rewarded task)
    cfg = compose_config(["ratslam=irat", "ratslam.vt_match_threshold=0.05"])
    assert cfg.ratslam.pc_dim_xy == 11 and cfg.ratslam.vt_match_threshold == 0.05


CALLS: list[dict] = []


def recording_env(**kwargs):
    """A user's own env factory for ``env._target_``: records its arguments, builds the maze."""
    from torchrl_ratslam.envs import make_maze_env

    CALLS.append(kwargs)
    return make_maze_env(**kwargs)


def test_env_target_is_instantiated():
    """``conf/env``'s ``_target_`` is honoured (hydra ``instantiate``), with the run's batch and seed."""
    from torchrl_ratslam.train import build_env

    CALLS.clear()
    cfg = compose_config([*FAST, "simulations=3", "seed=7", f"env._target_={__name__}.recording_env"])
    env = build_env(cfg)
    assert len(CALLS) == 1 and CALLS[0]["batch_size"] == 3 and CALLS[0]["seed"] == 7
    assert CALLS[0]["backend"] == "torchrl" and isinstance(CALLS[0]["noise"], dict)
    assert tuple(env.batch_size) == (3,)
    with pytest.raises(Exception, match="no_such_factory"):
        build_env(compose_config([*FAST, "env._target_=torchrl_ratslam.envs.no_such_factory"]))


def test_short_run_writes_logs_map_figures_and_resumes(tmp_path):
    cfg = compose_config([*FAST, "trials=2", "simulations=2", "plots=true"])
    result = run(cfg, tmp_path)
    assert result.escape_latency.shape == (2, 2)
    assert bool((result.escape_latency > 0).all()) and bool((result.escape_latency <= 40).all())
    for name in (
        "results.csv",
        "checkpoint.json",
        "map.safetensors",
        "learning_curve.png",
        "experience_map.png",
        "sr_matrix.png",
    ):
        assert (tmp_path / name).exists(), name
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 4 and {r["trial"] for r in rows} == {"0", "1"}
    assert any(p.suffix == ".csv" for p in (tmp_path / "train").rglob("*"))  # TorchRL CSV logger
    files = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    again = run(compose_config([*FAST, "trials=2", "simulations=2", "resume=true"]), tmp_path)
    assert torch.equal(again.escape_latency, result.escape_latency)  # a finished run: nothing to do
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == files  # nothing on disk changed
    more = run(compose_config([*FAST, "trials=3", "simulations=2", "resume=true", "plots=false"]), tmp_path)
    assert torch.equal(more.escape_latency[:2], result.escape_latency)  # earlier trials kept
    assert bool((more.escape_latency[2] > 0).all())


def test_bad_config_names_the_key(tmp_path):
    with pytest.raises(ValueError, match="policy.epsilon"):
        run(compose_config([*FAST, "trials=1", "policy.epsilon=1.5"]), tmp_path)
    with pytest.raises(ValueError, match="vt_match_threshold"):
        run(compose_config([*FAST, "trials=1", "ratslam.vt_match_threshold=-1"]), tmp_path)
    with pytest.raises(ValueError, match="simulations"):
        run(compose_config([*FAST, "simulations=0"]), tmp_path)
    with pytest.raises(ValueError, match="logger"):
        run(compose_config([*FAST, "trials=1", "logger=wandb"]), tmp_path)


@pytest.mark.parametrize(
    "override,message",
    [
        ("trials=abc", "trials='abc': expected an integer"),
        ("trials=2.5", "trials=2.5: expected an integer"),
        ("seed=1.5", "seed=1.5: expected an integer"),
        ("seed=-1", "seed=-1: expected an integer >= 0"),
        ("simulations=2.5", "simulations=2.5: expected an integer"),
        ("simulations=true", "simulations=True: expected an integer"),
        ("resume=maybe", "resume='maybe': expected true, false or auto"),
        ("env.rewarded=nope", "MazeConfig.rewarded = 'nope': expected a bool"),
        ("env.step_reward=nan", "MazeConfig.step_reward = nan: expected a finite number"),
        ("transform.max_nodes=abc", "transform.max_nodes='abc': expected an integer >= 1"),
        ("transform.view_frames=first", "transform.view_frames='first': expected one of ('last', 'all')"),
        ("agent.seed=1.5", "agent.seed = 1.5: expected"),
        ("plots=1", "plots=1: expected true or false"),
        ("threads=0", "threads=0: expected null (torch's default) or an integer >= 1"),
    ],
)
def test_top_level_values_are_parsed_strictly_before_any_work(tmp_path, override, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        run(compose_config([*FAST, override]), tmp_path / "run")
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_resume_without_a_checkpoint_says_so_and_starts_nothing(tmp_path):
    with pytest.raises(ValueError, match="nothing to resume: .*empty' holds no run.json"):
        run(compose_config([*FAST, "resume=true"]), tmp_path / "empty")
    assert not (tmp_path / "empty").exists()
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "map.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match=r"nothing to resume: .*lone' holds no run.json"):
        run(compose_config([*FAST, "resume=true"]), lone)
    assert [p.name for p in lone.iterdir()] == ["map.safetensors"]


def test_group_seeds_and_the_fifo_memory_take_effect(tmp_path):
    """agent.seed / policy.seed (null: the run's seed) and agent.memory=fifo reach the run: the saved
    agent and memory show them."""

    def saved(name, *overrides):
        run(compose_config([*FAST, "trials=1", "max_steps=5", "plots=false", *overrides]), tmp_path / name)
        return read_checkpoint(tmp_path / name)[0]

    default, seed0, seed7 = saved("a"), saved("b", "agent.seed=0"), saved("c", "agent.seed=7")
    w = "networks.sr_flat"
    assert torch.equal(default["agent"][w], seed0["agent"][w])  # null = the run's seed, 0
    assert not torch.equal(default["agent"][w], seed7["agent"][w])
    seeds = [k for k in default["agent"] if k.startswith("policy.") and k.endswith("rng.seeds")]
    assert seeds and all(default["agent"][k].tolist() == [0, 1, 2, 3] for k in seeds)  # policy + tau wrapper
    pol = saved("d", "policy.seed=9")["agent"]
    assert all(pol[k].tolist() == [9, 10, 11, 12] for k in seeds)  # row b: seed + b, 4 simulations
    assert "num_states" in default["memory"]["_storage"]  # the (state, action) table
    fifo = saved("e", "agent.memory=fifo", "agent.memory_capacity=50")["memory"]
    assert "num_states" not in fifo["_storage"] and fifo["_storage"]["_len"] == 5  # 5 steps of 4 transitions


def test_resume_refuses_a_different_config_and_a_fresh_run_refuses_a_used_directory(tmp_path):
    run(compose_config([*FAST, "trials=1", "plots=false"]), tmp_path)
    files = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    bad = compose_config([*FAST, "trials=1", "seed=1", "env.goal_reward=2.0", "resume=true"])
    with pytest.raises(ValueError, match=r"env.goal_reward: run has 5.0, now 2.0; seed: run has 0, now 1"):
        run(bad, tmp_path)
    with pytest.raises(ValueError, match="already holds a run with a checkpoint: resume=true continues it"):
        run(compose_config([*FAST, "trials=1"]), tmp_path)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == files  # nothing changed


@pytest.mark.parametrize("module", ["torchrl_ratslam.train", "torchrl_ratslam"])  # the README main job
def test_cli_module_runs(tmp_path, module):
    # python -m torchrl_ratslam is the latent_vs_direct experiment: here a tiny one (1 pre-exposure trial)
    small = ["simulations=1", "experiment.arms=[{name:latent,pre_trials:1},{name:direct}]"]
    cmd = [
        sys.executable,
        "-m",
        module,
        *FAST,
        "trials=1",
        *(small if module == "torchrl_ratslam" else []),
        "plots=false",
        f"hydra.run.dir={tmp_path}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "results.csv").exists()
    if module == "torchrl_ratslam":
        assert (tmp_path / "summary.json").exists()
        assert (
            "latent vs direct (mean escape latency over the rewarded trials)"
            in (tmp_path / "train.log").read_text()
        )
    else:
        assert "escape latency per trial" in proc.stdout


@pytest.fixture(scope="module")
def mapped_env():
    """The main job's env (blodgett, 1 simulation) after 12 random steps: a map with nodes and links."""
    from torchrl_ratslam.train import build_env

    env = build_env(compose_config([*FAST, "simulations=1"]))
    torch.manual_seed(0)
    env.rollout(12, break_when_any_done=False)
    return env


def _collections(ax, kind):
    return [c for c in ax.collections if type(c) is kind]


def test_experiment_plots_return_fig_and_ax_and_draw_every_node_and_link(mapped_env):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PathCollection

    from torchrl_ratslam.experiments.plots import plot_experience_map, plot_learning_curve, plot_sr_matrix

    em = find_ratslam_transform(mapped_env).slam.experience_map
    n, m = int(em.poses(0).shape[0]), int(em.links(0).shape[0])
    assert n >= 2 and m >= 1
    maze = mapped_env.base_env
    x, y, _ = maze.start_pose()
    for world in (None, maze.world):
        t = find_ratslam_transform(mapped_env)
        fig, ax = plot_experience_map(t, 0, world=world, origin=(float(x), float(y)))
        assert fig is ax.figure and f"{n} experiences, {m} links" in ax.get_title()
        (links,) = _collections(ax, LineCollection)
        assert len(links.get_segments()) == m
        (nodes,) = _collections(ax, PathCollection)
        assert len(nodes.get_offsets()) == n
        plt.close(fig)
    lat = torch.tensor([[30, 20], [10, 12], [8, 9]])
    fig, ax = plot_learning_curve(lat, label="dsr")
    assert fig is ax.figure and len(ax.lines[0].get_xdata()) == 3 and ax.get_legend() is not None
    assert plot_learning_curve(lat, ax=ax) == (fig, ax) and len(ax.lines) == 2  # draws into a given ax
    plt.close(fig)
    fig, ax = plot_sr_matrix(torch.eye(6), n_nodes=4)
    assert fig is ax.figure and ax.images[0].get_array().shape == (4, 4) and len(fig.axes) == 2  # + colorbar
    plt.close(fig)


def test_topology_graph_plot_returns_fig_and_ax_with_nodes_arrows_and_ticks(mapped_env):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PathCollection
    from matplotlib.text import Annotation

    transform = find_ratslam_transform(mapped_env)
    graph = transform.graph
    n = int(graph.num_nodes[0])
    known = int((graph.neighbour_table(0) >= 0).sum())
    blocked = int(graph.blocked[0, :n].sum())
    assert n >= 2 and known >= 1
    fig, ax = graph.plot(0, transform.node_poses(0), current=1, masks={"known": graph.neighbours[0, :n] >= 0})
    assert fig is ax.figure
    nodes, ring = _collections(ax, PathCollection)
    assert len(nodes.get_offsets()) == n and len(ring.get_offsets()) == 1
    assert sum(isinstance(t, Annotation) for t in ax.texts) == known  # one arrow per known action
    assert sum(t.get_text().isdigit() for t in ax.texts) == n  # node labels
    assert len(ax.lines) == blocked  # one red tick per blocked action
    assert any(t.get_text().startswith("node 1\nknown:") for t in ax.texts)
    plt.close(fig)
    fig, ax = graph.plot(0)  # no poses: nodes on a circle
    assert len(_collections(ax, PathCollection)[0].get_offsets()) == n
    plt.close(fig)


def test_draw_experience_map_is_the_one_node_and_link_drawer():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_ratslam.plotting import FigAx, draw_experience_map, figure_and_axes

    fig, ax = figure_and_axes()
    poses = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [1.0, 1.0, 2.0], [0.0, 1.0, 3.0]])
    art = draw_experience_map(ax, poses, torch.tensor([[0, 1], [1, 2], [2, 3]]), current=3, labels=True)
    assert len(art.nodes.get_offsets()) == 4 and len(art.links.get_segments()) == 3
    assert art.current.get_offsets().tolist() == [[0.0, 1.0]] and len(art.labels) == 4
    empty = draw_experience_map(ax, torch.zeros(0, 3), None, current=0)
    assert empty.nodes is None and empty.links is None and empty.current is None
    assert figure_and_axes(ax) == FigAx(fig, ax)
    plt.close(fig)


def test_a_run_can_start_from_the_map_of_an_earlier_run(tmp_path):
    from torchrl_ratslam.ratslam import RatSLAM

    run(compose_config([*FAST, "trials=1", "simulations=1", "premap=true", "plots=false"]), tmp_path / "a")
    saved = tmp_path / "a" / "map.safetensors"
    first = RatSLAM.load(saved)
    assert int(first.num_exps) >= 20  # pre-mapped: every Blodgett cell
    cfg = compose_config(
        [*FAST, "trials=1", "simulations=2", "plots=false", f"transform.initial_map={saved}"]
    )
    run(cfg, tmp_path / "b")
    second = RatSLAM.load(tmp_path / "b" / "map.safetensors")
    # both simulations started from the one saved map: it is in each stream's map, node for node
    n = int(first.num_exps)
    for b in range(2):
        assert int(second.experience_map.num_exps[b]) >= n
        torch.testing.assert_close(
            second.local_view.templates[b, : first.local_view.templates.shape[1]],
            first.local_view.templates[0],
            rtol=0,
            atol=0,
        )
    with pytest.raises(ValueError, match=r"transform\.initial_map='/no/such/map\.safetensors'"):
        run(compose_config([*FAST, "transform.initial_map=/no/such/map.safetensors"]), tmp_path / "c")
