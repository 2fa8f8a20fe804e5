"""One node per place on the open field under odometry noise (``maze`` preset; docs/maze_preset.md), and
the theta a second experience of a known view stores (hand-worked)."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
from torchrl_ratslam.transforms import RatSLAMTransform

torch.set_num_threads(1)

FREE_CELLS = 49  # the 7 x 7 open field


def _walk(noise: float, steps: int, batch: int, seed: int):
    """Uniformly random actions on the open field; per step and stream the node and the true cell."""
    nz = {"vtrans_std": noise, "vrot_std": noise}
    env = TransformedEnv(
        BatchedMazeEnv(batch_size=batch, layout="open_field", noise=nz, seed=seed),
        RatSLAMTransform("maze", max_nodes=4096, grow=True),
    )
    assert env.base_env.num_free_cells == FREE_CELLS
    g = torch.Generator().manual_seed(seed + 1)
    td = env.reset()
    nodes, cells = [], []
    for _ in range(steps):
        nxt = env.step(td.set("action", torch.randint(0, 4, (batch,), generator=g)))["next"]
        nodes.append(nxt["node"].reshape(-1).clone())
        cells.append(nxt["ground_truth", "true_cell"].reshape(-1).clone())
        td = env.reset() if bool(nxt["done"].any()) else nxt.clone()
    return (
        env.transform.num_nodes.reshape(-1).tolist(),
        torch.stack(nodes).numpy(),
        torch.stack(cells).numpy(),
    )


def _modal_share_after_coverage(nodes: np.ndarray, cells: np.ndarray) -> float:
    """Share of the steps after every cell has been visited whose node is its cell's most frequent node."""
    seen, t0 = set(), None
    for t, c in enumerate(cells.tolist()):
        seen.add(c)
        if len(seen) == FREE_CELLS:
            t0 = t
            break
    assert t0 is not None, "the walk never covered the open field"
    counts = collections.Counter(zip(cells[t0:].tolist(), nodes[t0:].tolist(), strict=True))
    modal = collections.defaultdict(int)
    for (c, _), k in counts.items():
        modal[c] = max(modal[c], k)
    return sum(modal.values()) / (len(cells) - t0)


def test_open_field_strong_noise_keeps_one_node_per_place():
    # ten times the odometry noise of the issue (0.5 m/s and 0.5 rad/s: ~0.5 theta cells per step). The
    # code before the fix (preset: recent exclusion 10, decay 1.0, threshold 3; raw theta stored by a second
    # experience of a view) made 61 and 97 nodes here, with the node the modal node of its cell on 97.3 %
    # and 93.4 % of the steps after coverage (steps 617 and 1437); now 49 and 49, 100 %. One node per place
    # is 49; within 10 % is <= 53.
    num_nodes, nodes, cells = _walk(0.5, 2000, batch=2, seed=0)
    assert max(num_nodes) <= math.floor(1.1 * FREE_CELLS), num_nodes
    for b in range(2):
        assert _modal_share_after_coverage(nodes[:, b], cells[:, b]) >= 0.99


@pytest.mark.slow
def test_open_field_noise_005_50000_steps():
    num_nodes, nodes, cells = _walk(0.05, 50_000, batch=2, seed=0)
    assert max(num_nodes) <= math.floor(1.1 * FREE_CELLS), num_nodes
    for b in range(2):
        assert _modal_share_after_coverage(nodes[:, b], cells[:, b]) >= 0.99


def _place(seed: int) -> np.ndarray:
    """A 64 x 256 panorama with structure at a coarse scale (one distinct place per seed)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, 4, 16, generator=g)
    img = torch.nn.functional.interpolate(coarse, size=(64, 256), mode="bilinear", align_corners=False)
    return (img[0, 0] * 255).to(torch.uint8).numpy()


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_second_experience_of_a_view_stores_theta_in_the_views_frame(backend):
    """Hand-worked: no view injection (energy 0), so the packet moves by odometry only.

    1. place A at heading 0 -> template 0, experience 0 at the packet (8, 8, 12);
    2. 5 m along the packet's heading (theta layer 12: -x) to place B -> template 1, experience 1 at x ~ 3;
    3. place A again, seen turned a quarter (the panorama rolled by 64 columns: vt_rad = +-pi/2), without
       moving: the packet (~3, 8, 12), corrected to theta 12 -+ 6, is ~sqrt(5^2 + 6^2) > 4 cells from
       experience 0 -> experience 2 of template 0, which must store theta 12 -+ 6 (the view's frame);
    4. B again -> back to experience 1; 5. A turned the same way again: the packet is exactly where
       experience 2 was made, so the map must go back to it. With the raw theta (12) stored it would lie
       6 theta cells away, over the threshold, and a fourth experience would be made.
    """
    pytest.importorskip("numba") if backend == "numba" else None
    cfg = RatSLAMConfig.from_preset("maze", pc_vt_inject_energy=0.0)
    slam = RatSLAM(cfg, dtype=torch.float64, backend=backend)
    a, b = _place(1), _place(2)
    a_turned = np.roll(a, 64, axis=1)
    out = slam.step(a, vtrans=0.0, vrot=0.0, dt=1.0)
    assert int(out["exp_id"]) == 0 and out["pc_centre"].tolist() == pytest.approx([8.0, 8.0, 12.0], abs=1e-6)
    out = slam.step(b, vtrans=5.0, vrot=0.0, dt=1.0)
    assert int(out["exp_id"]) == 1 and int(out["template_id"]) == 1
    assert out["pc_centre"].tolist() == pytest.approx([3.0, 8.0, 12.0], abs=0.2)  # the packet's spread
    out = slam.step(a_turned, vtrans=0.0, vrot=0.0, dt=1.0)
    assert int(out["template_id"]) == 0 and bool(out["new_exp"]) and int(out["exp_id"]) == 2
    turn = float(out["vt_rad"])
    assert abs(turn) == pytest.approx(math.pi / 2)
    x, y, th = out["pc_centre"].tolist()
    assert th == pytest.approx(12.0, abs=1e-6)
    expected = [x, y, (12.0 - math.copysign(6.0, turn)) % 24]  # the raw theta would be 12
    assert slam.experience_map.exp_pc[0, 2].tolist() == pytest.approx(expected, abs=1e-6)
    out = slam.step(b, vtrans=0.0, vrot=0.0, dt=1.0)
    assert int(out["exp_id"]) == 1 and not bool(out["new_exp"])
    out = slam.step(a_turned, vtrans=0.0, vrot=0.0, dt=1.0)
    assert int(out["exp_id"]) == 2 and not bool(out["new_exp"]) and bool(out["closed_loop"])
    assert int(out["num_exps"]) == 3


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_repeat_decay_is_added_in_the_networks_dtype(backend):
    """Hand-worked: a template seen twice in a row adds ``vt_active_decay`` (0.1) to its decay 0.1, then
    injects ``0.3 * (30 - exp(1.2 * 0.2)) / 30``. The tensor path used to add the 0.1 as float32
    (0.10000000149), which put its float64 energy 2.3e-11 off the numba kernel's."""
    pytest.importorskip("numba") if backend == "numba" else None
    from torchrl_ratslam.ratslam import PoseCellNetwork

    cfg = RatSLAMConfig.from_preset("maze")
    assert cfg.vt_active_decay == 0.1 and cfg.pc_vt_inject_energy == 0.3
    net = PoseCellNetwork(cfg, batch_size=1, dtype=torch.float64, backend=backend)
    zero = torch.zeros(1, dtype=torch.float64)
    net.on_view_template(torch.tensor([0]), zero)  # new: stores the cell, decay 0.1
    net.on_view_template(torch.tensor([0]), zero)  # the same again: decay 0.1 + 0.1, then inject
    assert float(net.injected[0]) == pytest.approx(
        0.3 * (30.0 - math.exp(1.2 * (0.1 + 0.1))) / 30.0, abs=1e-15
    )
    assert float(net.vt_decay[0, 0]) == pytest.approx(0.1 + 0.1 - 0.05, abs=1e-15)
