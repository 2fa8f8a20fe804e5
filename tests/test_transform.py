"""RatSLAMTransform: node states on mazes (against ground truth), masks, batching, foreign envs, I/O."""

from __future__ import annotations

import collections

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, GymWrapper, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import ActionMask
from torchrl.envs.utils import check_env_specs

from torchrl_ratslam.envs import BatchedMazeEnv, MazeEnv
from torchrl_ratslam.ratslam import RatSLAMConfig
from torchrl_ratslam.transforms import MaxNodesExceeded, RatSLAMTransform, TopologyGraph, premap

torch.set_num_threads(1)


def _maze_env(layout="blodgett", batch=1, noise=None, **kw):
    base = BatchedMazeEnv(batch_size=batch, layout=layout, noise=noise or {}, seed=0)
    return TransformedEnv(base, RatSLAMTransform("maze", **kw))


def _random_walk(env, steps, seed, check=None):
    """Random actions; returns the per-step (node, true cell) pairs of stream 0 and the new-node count."""
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    pairs = []
    for _ in range(steps):
        a = torch.randint(0, 4, env.batch_size, generator=g)
        out = env.step(td.set("action", a))
        nxt = out["next"]
        if check is not None:
            check(td, a, nxt)
        pairs.append((nxt["node"].reshape(-1).clone(), nxt["ground_truth", "true_cell"].reshape(-1).clone()))
        td = env.reset() if bool(nxt["done"].any()) else nxt.clone()
    return pairs


def _correspondence(premap_log, pairs):
    node2cell = {}
    for n, c in zip(premap_log["node"][:, 0].tolist(), premap_log["true_cell"][:, 0].tolist(), strict=True):
        node2cell.setdefault(n, c)
    known = len(node2cell)
    correct = 0
    for n, c in pairs:
        n, c = int(n[0]), int(c[0])
        node2cell.setdefault(n, c)
        correct += node2cell[n] == c
    return correct / len(pairs), len(node2cell) - known


@pytest.mark.parametrize("noise", [None, dict(vtrans_std=0.05, vrot_std=0.05)])
def test_tolman_premap_one_node_per_cell_then_stable_localisation(noise):
    env = _maze_env("tolman", noise=noise)
    log = premap(env, progress=False)
    assert int(log["num_nodes"][-1, 0]) == env.base_env.num_free_cells == 43
    # during the tour every node stands for exactly one cell
    groups = collections.defaultdict(set)
    for n, c in zip(log["node"][:, 0].tolist(), log["true_cell"][:, 0].tolist(), strict=True):
        groups[n].add(c)
    assert all(len(v) == 1 for v in groups.values())
    pairs = _random_walk(env, 1500, seed=1)
    acc, new = _correspondence(log, pairs)
    assert acc >= 0.995 and new / len(pairs) < 0.005, (acc, new)


@pytest.mark.slow
@pytest.mark.parametrize("noise", [None, dict(vtrans_std=0.05, vrot_std=0.05)])
def test_tolman_10000_random_steps(noise):
    env = _maze_env("tolman", noise=noise)
    log = premap(env, progress=False)
    pairs = _random_walk(env, 10_000, seed=2)
    acc, new = _correspondence(log, pairs)
    print(f"noise={noise}: correct {acc:.4f}, new nodes {new}")
    assert acc >= 0.995 and new / len(pairs) < 0.005


def test_masks_match_ranges_and_history():
    env = _maze_env("blodgett")
    taken = collections.defaultdict(set)  # node -> actions tried (independent bookkeeping)
    moved = {}  # (node, action) -> node reached
    t = env.transform

    def check(td, a, nxt):
        prev, act, node = int(td["node"]), int(a), int(nxt["node"])
        taken[prev].add(act)
        cell_before = int(td["ground_truth", "true_cell"])
        cell_after = int(nxt["ground_truth", "true_cell"])
        if cell_before != cell_after:
            moved[(prev, act)] = node
        ranges = nxt["ranges"].reshape(4)
        expect_possible = torch.tensor(
            [bool(ranges[i] > t.min_range) and i not in taken[node] for i in range(4)]
        )
        assert torch.equal(nxt["possible_action_mask"].reshape(4), expect_possible)
        expect_known = torch.tensor([(node, i) in moved for i in range(4)])
        assert torch.equal(nxt["known_action_mask"].reshape(4), expect_known)
        assert torch.equal(nxt["action_mask"].reshape(4), expect_known | expect_possible)
        for (s, i), d in moved.items():
            assert int(t.graph.neighbours[0, s, i]) == d

    td = env.reset()
    assert torch.equal(td["possible_action_mask"].reshape(4), td["ranges"].reshape(4) > t.min_range)
    _random_walk(env, 120, seed=3, check=check)
    nb = t.graph.neighbour_table(0)
    assert nb.shape == (int(t.num_nodes.reshape(-1)[0]), 4)
    assert t.graph.blocked[0].any()  # walls were bumped into and remembered
    g = t.graph.to_networkx(0, t.node_poses(0))
    assert g.number_of_edges() == int((nb >= 0).sum()) and "pos" in g.nodes[0]


def test_batched_env_equals_separate_envs():
    acts = torch.randint(0, 4, (40, 3), generator=torch.Generator().manual_seed(4))
    batched = _maze_env("blodgett", batch=3)
    singles = [_maze_env("blodgett", batch=1) for _ in range(3)]
    tb = batched.reset()
    ts = [e.reset() for e in singles]
    for step in range(40):
        tb = batched.step(tb.set("action", acts[step]))["next"]
        for i, e in enumerate(singles):
            ts[i] = e.step(ts[i].set("action", acts[step, i : i + 1]))["next"]
            for key in ("node", "num_nodes", "known_action_mask", "possible_action_mask", "action_mask"):
                assert torch.equal(tb[key][i], ts[i][key][0]), (step, i, key)
            assert torch.allclose(tb["node_pose"][i], ts[i]["node_pose"][0], atol=1e-5)
        if bool(tb["done"].any()):
            break


def test_specs_and_partial_reset_and_map_persists():
    env = _maze_env("blodgett", batch=2)
    check_env_specs(env, seed=0)
    premap(env, progress=False)
    n = env.transform.num_nodes.clone()
    td = env.reset()
    assert torch.equal(env.transform.num_nodes, n)  # the map survives the reset
    assert td["node"].tolist() == [0, 0]  # re-localised at the start cell's node
    links = env.transform.slam.experience_map.num_links.clone()
    td = env.step(td.set("action", torch.tensor([0, 0])))["next"]
    assert (env.transform.slam.experience_map.num_links - links).tolist() == [0, 0]  # known edge, no new link
    reset = td.clone()
    reset.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(reset)
    assert out["node"].tolist() == [0, int(td["node"][1])]


def test_clear_on_reset_and_frozen_options():
    env = _maze_env("blodgett", clear_on_reset=True)
    premap(env, progress=False)
    env.reset()
    assert int(env.transform.num_nodes.reshape(-1)[0]) == 1
    frozen = _maze_env("blodgett")
    premap(frozen, progress=False)
    frozen.transform.frozen = True
    n = int(frozen.transform.num_nodes.reshape(-1)[0])
    _random_walk(frozen, 30, seed=5)
    assert int(frozen.transform.num_nodes.reshape(-1)[0]) == n


def test_gym_env_unbatched_with_action_mask_transform():
    env = TransformedEnv(
        GymWrapper(MazeEnv(layout="blodgett", frames_per_step=4), categorical_action_encoding=True),
        Compose(RatSLAMTransform("maze"), ActionMask()),
    )
    check_env_specs(env, seed=0)
    roll = env.rollout(40)
    acts = roll["action"]
    masks = roll["action_mask"]
    assert bool(masks.gather(-1, acts[..., None]).all())  # random actions respect the mask
    assert roll["next", "node"].max() >= 1


class _PixelObservation(gym.ObservationWrapper):
    """Puts a downscaled render frame into the observation, like a camera-only robot."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Dict(
            {"pixels": gym.spaces.Box(0, 255, (64, 64, 3), dtype=np.uint8)}
        )

    def observation(self, observation):
        return {"pixels": cv2.resize(self.env.render(), (64, 64), interpolation=cv2.INTER_AREA)}


def test_foreign_image_only_env_with_collector_and_replay_buffer():
    cfg = RatSLAMConfig(
        template_x_size=32,
        template_y_size=32,
        vt_shift_match=2,
        vt_step_match=1,
        vt_match_threshold=0.001,
        pc_dim_xy=11,
        exp_loops=5,
    )

    def make():  # a grid world seen only through its rendered frames: no odometry, no range sensors
        base = _PixelObservation(gym.make("FrozenLake-v1", render_mode="rgb_array", is_slippery=False))
        return TransformedEnv(GymWrapper(base), RatSLAMTransform(cfg, max_nodes=256))

    env = make()
    check_env_specs(env, seed=0)
    collector = Collector(env, policy=None, frames_per_batch=20, total_frames=60)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
    n_batches = 0
    for batch in collector:
        rb.extend(batch.exclude("pixels", ("next", "pixels")).reshape(-1))
        n_batches += 1
    collector.shutdown()
    assert n_batches == 3 and len(rb) == 60
    assert int(rb.sample(8)["next", "num_nodes"].max()) >= 2  # nodes were created from images alone


def test_parallel_env_outer_transform():
    base = ParallelEnv(2, lambda: BatchedMazeEnv(batch_size=1, layout="blodgett", frames_per_step=2))
    env = TransformedEnv(base, RatSLAMTransform("maze"))
    try:
        td = env.reset()
        assert td["node"].shape == (2, 1)
        td = env.step(td.set("action", torch.tensor([[0], [0]])))["next"]
        assert td["num_nodes"].reshape(-1).tolist() == [2, 2]
    finally:
        env.close()


def test_bad_input_errors():
    with pytest.raises(ValueError, match="grow=True cannot be combined"):
        RatSLAMTransform("maze", grow=True, one_hot=True)
    with pytest.raises(ValueError, match="view_frames"):
        RatSLAMTransform("maze", view_frames="some")
    env = _maze_env("tolman", max_nodes=5)
    with pytest.raises(MaxNodesExceeded, match="max_nodes=5"):
        premap(env, progress=False)
    grown = _maze_env("blodgett", max_nodes=4, grow=True)
    log = premap(grown, progress=False)
    assert int(log["num_nodes"][-1, 0]) == 20
    t = RatSLAMTransform("maze")
    bad = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett"), t)
    td = bad.base_env.reset()
    t._ensure(td.batch_size)
    with pytest.raises(ValueError, match="pixels: dtype"):
        t._update(td.clone().set("pixels", td["pixels"].int()), torch.ones(1, dtype=torch.bool), None)
    with pytest.raises(KeyError, match="pixels_key"):
        t._update(td.exclude("pixels"), torch.ones(1, dtype=torch.bool), None)
    with pytest.raises(ValueError, match="odometry: shape"):
        t._update(td.clone().set("odometry", torch.zeros(1, 3, 2)), torch.ones(1, dtype=torch.bool), None)


def _walk(env, td, acts):
    """Step ``env`` (one stream) through ``acts`` from ``td``; returns the last tensordict and the nodes."""
    nodes = []
    for a in acts:
        td = env.step(td.set("action", a[None]))["next"]
        nodes.append(int(td["node"]))
    return td, nodes


def test_save_load_and_state_dict_resume(tmp_path):
    acts = torch.randint(0, 4, (60,), generator=torch.Generator().manual_seed(6))
    ref = _maze_env("blodgett")
    _, ref_nodes = _walk(ref, ref.reset(), acts)
    first = _maze_env("blodgett")
    td = first.reset()
    for a in acts[:30]:
        td = first.step(td.set("action", a[None]))["next"]
    path = first.transform.save(tmp_path / "maze_map.safetensors")
    sd = first.transform.state_dict()
    for how in ("file", "state_dict"):
        env = _maze_env("blodgett")
        if how == "file":
            env.transform.load(path)
        else:
            env.transform.load_state_dict(sd)
        t2 = td.clone()
        for name in ("cell", "heading", "steps"):  # put the robot where the first run left it
            setattr(env.base_env.core, name, getattr(first.base_env.core, name).copy())
        nodes = []
        for a in acts[30:]:
            t2 = env.step(t2.set("action", a[None]))["next"]
            nodes.append(int(t2["node"]))
        assert nodes == ref_nodes[30:], how


def test_checkpoint_restore_has_the_file_checks():
    """``load_state_dict`` (``set_extra_state``) runs the checks ``load`` runs: a checkpoint of another
    batch size or without the transform's marker is refused and the transform keeps its state."""
    two = _maze_env("blodgett", batch=2)
    two.rollout(3, break_when_any_done=False)
    sd = two.transform.state_dict()
    one = _maze_env("blodgett", batch=1)
    one.rollout(2, break_when_any_done=False)
    nodes_before = one.transform._node.clone()
    with pytest.raises(ValueError, match=r"checkpoint has batch size \(2,\), the env has \(1,\)"):
        one.transform.load_state_dict(sd)
    assert torch.equal(one.transform._node, nodes_before)
    key = next(k for k in sd if k.endswith("_extra_state"))
    bad = dict(sd)
    bad[key] = {**sd[key], "meta": {**sd[key]["meta"], "transform": "other"}}
    with pytest.raises(ValueError, match="holds no RatSLAMTransform graph"):
        _maze_env("blodgett", batch=2).transform.load_state_dict(bad)


def test_topology_graph_coarsening_and_plot():
    g = TopologyGraph(batch_size=1, capacity=8)
    g.ensure_nodes(torch.tensor([4]))
    g.record(torch.tensor([0]), torch.tensor([0]), torch.tensor([1]), torch.tensor([True]))
    g.record(torch.tensor([1]), torch.tensor([0]), torch.tensor([2]), torch.tensor([True]))
    g.record(torch.tensor([2]), torch.tensor([1]), torch.tensor([3]), torch.tensor([True]))
    g.record(torch.tensor([3]), torch.tensor([2]), torch.tensor([3]), torch.tensor([False]))
    poses = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [2.0, 0, 0], [2.0, 1.0, 0]])
    assign, coarse = g.coarsened(poses, radius=0.5)
    assert assign.tolist() == [0, 0, 1, 2]
    assert coarse.neighbour_table(0).tolist() == [[1, -1, -1, -1], [-1, 2, -1, -1], [-1, -1, -1, -1]]
    assert g.blocked[0, 3].tolist() == [False, False, True, False]
    fig, ax = g.plot(0, poses, current=3, masks={"known": g.neighbours[0, :4] >= 0})
    assert fig is ax.figure and len(ax.patches) + len(ax.texts) > 0


def test_motion_frames_fast_path_equals_frame_by_frame_ratslam():
    """view_frames="last": the transform's one-call path integration of the motion frames leaves RatSLAM
    exactly where feeding every frame through RatSLAM.step (odometry-only, then the last frame) does."""
    from torchrl_ratslam.ratslam import RatSLAM

    env = _maze_env("blodgett", batch=2)
    ref = RatSLAM("maze", batch_size=(2,))
    g = torch.Generator().manual_seed(11)
    td = env.reset()

    def feed(obs, teleported):
        px, odo, dt = obs["pixels"], obs["odometry"].double(), obs["dt"].double()
        if teleported:
            odo = torch.zeros_like(odo)
        F = px.shape[1]
        for f in range(F - 1):
            ref.step(None, vtrans=odo[:, f, 0], vrot=odo[:, f, 1], dt=dt[:, f])
        return ref.step(px[:, -1], vtrans=odo[:, -1, 0], vrot=odo[:, -1, 1], dt=dt[:, -1])

    ref.teleport(True)
    out = feed(td, teleported=True)
    assert torch.equal(td["node"], out["exp_id"])
    for _ in range(25):
        td = env.step(td.set("action", torch.randint(0, 4, (2,), generator=g)))["next"]
        out = feed(td, teleported=False)
        assert torch.equal(td["node"], out["exp_id"])
        assert torch.equal(td["node_pose"], out["pose"].float())
    slam = env.transform.slam
    for k, v in ref.state_dict().items():
        assert torch.equal(v, slam.state_dict()[k]), k
