"""Record reference Dyna-DSR replays with CoBeL-RL 3.0.1 itself (float64), for tests/test_cobel_reference.py.

CoBeL-RL is not a dependency of this project; run this script in a separate virtual environment::

    python3 -m venv cobel-venv
    cobel-venv/bin/pip install "cobel[torch]==3.0.1" safetensors
    cobel-venv/bin/python benchmarks/record_cobel_replay.py            # writes tests/data/cobel_dsr_*

What is recorded, per case (``tests/data/<name>.safetensors`` + ``<name>.json``):

1. CoBeL's 7x7 open field (``make_open_field(7, 7, goal_state=0, reward=1)``, ``Gridworld``), its
   ``DynaDSR`` agent with torch networks in float64: SR MLP ``n -> H -> H -> n`` and reward MLP
   ``n -> H -> H -> 1`` (tanh hidden units, Glorot-uniform weights from a seeded generator, zero biases),
   default Adam (torch: lr 1e-3, betas (0.9, 0.999), eps 1e-8) and MSE, ``gamma = 0.9``;
2. the memory is filled by ``fill_trials`` random-walk trials without replay (networks untouched);
3. the initial weights (``init.sr.*``, ``init.reward.*``, torch ``nn.Linear`` layout: weight
   ``(out, in)``); the script checks that all 4 online and 4 target SR networks equal ``init.sr``
   (``clone()`` is a deep copy);
4. ``replays`` env steps of ``agent.train`` with one replay of 32 each; the replay batches CoBeL drew
   (``batch.state``, ``batch.action``, ``batch.reward``, ``batch.next_state`` and CoBeL's stored flag
   ``batch.cobel_terminal = 1 - end_trial``: 0 at terminal transitions *and* at unvisited pairs), each
   ``(replays, 32)``;
5. the weights after the last replay: ``final.online.<a>.*``, ``final.target.<a>.*``, ``final.reward.*``,
   and CoBeL's Q-values of all states ``final.q (n, 4)``.

Case ``cobel_dsr_replay``: H = 64, ``ignore_terminality=True`` (CoBeL's default).
Case ``cobel_dsr_replay_terminal``: H = 16 (keeps the file small), ``ignore_terminality=False``.
"""

from __future__ import annotations

import json
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

try:
    from cobel.agent import DynaDSR
    from cobel.interface import Gridworld
    from cobel.memory import DynaQMemory
    from cobel.misc.gridworld_tools import make_open_field
    from cobel.network import TorchNetwork
    from cobel.policy import RandomDiscrete
except ImportError:  # pragma: no cover - the script is meant for a CoBeL-RL environment
    sys.exit('record_cobel_replay.py needs CoBeL-RL: pip install "cobel[torch]==3.0.1" safetensors')

OUT = Path(__file__).resolve().parents[1] / "tests" / "data"
CASES = [
    {"name": "cobel_dsr_replay", "hidden": 64, "ignore_terminality": True, "seed": 0},
    {"name": "cobel_dsr_replay_terminal", "hidden": 16, "ignore_terminality": False, "seed": 1},
]
HEIGHT, WIDTH, GOAL, GAMMA, BATCH, REPLAYS, FILL_TRIALS, FILL_STEPS = 7, 7, 0, 0.9, 32, 8, 10, 100


def mlp(n_in: int, hidden: int, n_out: int, gen: torch.Generator) -> nn.Sequential:
    """n_in -> hidden -> hidden -> n_out, tanh hidden units, Glorot-uniform weights, zero biases (Keras)."""
    net = nn.Sequential(
        nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, n_out)
    ).double()
    with torch.no_grad():
        for layer in net:
            if isinstance(layer, nn.Linear):
                nn.init.xavier_uniform_(layer.weight, generator=gen)
                layer.bias.zero_()
    return net


def weights(prefix: str, net: TorchNetwork) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().clone().contiguous() for k, v in net.model.state_dict().items()}


def record(case: dict) -> None:
    rng = np.random.default_rng(case["seed"])
    gen = torch.Generator().manual_seed(case["seed"])
    world = make_open_field(HEIGHT, WIDTH, GOAL, 1.0)
    env = Gridworld(world, rng=rng)
    n, h = int(world["states"]), case["hidden"]
    model_sr = TorchNetwork(mlp(n, h, n, gen))
    model_reward = TorchNetwork(mlp(n, h, 1, gen))
    agent = DynaDSR(
        env.observation_space,
        env.action_space,
        RandomDiscrete(4, rng=rng),
        model_sr,
        model_reward,
        gamma=GAMMA,
        memory=DynaQMemory(n, 4, rng=rng),
    )
    agent.ignore_terminality = case["ignore_terminality"]
    agent.train(env, FILL_TRIALS, FILL_STEPS, batch_size=BATCH, no_replay=True)  # memory only
    init = weights("init.sr", model_sr) | weights("init.reward", model_reward)
    for a in range(4):
        for kind, models in (("online", agent.models_online), ("target", agent.models_target)):
            for k, v in weights("x", models[a]).items():
                assert torch.equal(v, init["init.sr" + k[1:]]), f"{kind} network {a} differs from model_sr"
    opt = agent.models_online[0].optimizer.param_groups[0]
    batches: list[list] = []
    retrieve = agent.M.retrieve_batch

    def recording_retrieve(batch_size: int = 32):
        batch = retrieve(batch_size)
        batches.append(
            [(e["state"], e["action"], e["reward"], e["next_state"], e["terminal"]) for e in batch]
        )
        return batch

    agent.M.retrieve_batch = recording_retrieve
    while len(batches) < REPLAYS:  # one replay per env step; a trial that reaches the goal ends early
        agent.train(env, 1, REPLAYS - len(batches), batch_size=BATCH)
    arr = np.array(batches, dtype=np.float64)  # (R, K, 5)
    tensors = dict(init)
    tensors["batch.state"] = torch.from_numpy(arr[..., 0].astype(np.int64))
    tensors["batch.action"] = torch.from_numpy(arr[..., 1].astype(np.int64))
    tensors["batch.reward"] = torch.from_numpy(arr[..., 2].copy())
    tensors["batch.next_state"] = torch.from_numpy(arr[..., 3].astype(np.int64))
    tensors["batch.cobel_terminal"] = torch.from_numpy(arr[..., 4].astype(np.int64))
    for a in range(4):
        tensors |= weights(f"final.online.{a}", agent.models_online[a])
        tensors |= weights(f"final.target.{a}", agent.models_target[a])
    tensors |= weights("final.reward", model_reward)
    tensors["final.q"] = torch.from_numpy(agent.predict_on_batch(np.arange(n)).astype(np.float64))
    meta = {
        "cobel": version("cobel"),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "env": f"cobel.misc.gridworld_tools.make_open_field({HEIGHT}, {WIDTH}, goal_state={GOAL}, reward=1)",
        "states": n,
        "hidden": h,
        "dtype": "float64",
        "gamma": GAMMA,
        "lr": opt["lr"],
        "betas": list(opt["betas"]),
        "eps": opt["eps"],
        "tau": agent.target_update,
        "batch_size": BATCH,
        "replays": REPLAYS,
        "ignore_terminality": case["ignore_terminality"],
        "use_follow_up_state": agent.use_follow_up_state,
        "seed": case["seed"],
        "init": "Glorot-uniform weights (torch.nn.init.xavier_uniform_, seeded generator), zero biases",
        "fill": f"{FILL_TRIALS} random-walk trials of <= {FILL_STEPS} steps without replay",
        "terminal_flag": "batch.cobel_terminal is CoBeL's stored 1 - end_trial (0 also for unvisited pairs)",
        "actions": "CoBeL's gridworld: 0 left, 1 up, 2 right, 3 down (network a = action a)",
        "recorded_by": "benchmarks/record_cobel_replay.py",
    }
    OUT.mkdir(parents=True, exist_ok=True)
    save_file(tensors, OUT / f"{case['name']}.safetensors", metadata={"json": json.dumps(meta)})
    (OUT / f"{case['name']}.json").write_text(json.dumps(meta, indent=2) + "\n")
    size = (OUT / f"{case['name']}.safetensors").stat().st_size
    print(f"{case['name']}: {len(tensors)} tensors, {size / 1024:.0f} KiB")


if __name__ == "__main__":
    torch.set_num_threads(1)
    for c in CASES:
        record(c)
