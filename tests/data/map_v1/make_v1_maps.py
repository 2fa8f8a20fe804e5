"""How the committed format-version-1 map files in this folder were written (run once, at commit
54a4b09, the last commit that wrote version 1; later code writes newer versions, so rerunning this
does not reproduce version-1 files).

    python tests/data/map_v1/make_v1_maps.py

* ``slam_b2_f32.safetensors``: a ``RatSLAM`` of 2 streams (float32, the tests' small config), saved after
  17 frames of a camera driving a loop (``tests/test_map_format.py`` rebuilds the frames).
* ``transform_blodgett.safetensors``: a ``RatSLAMTransform`` on the Blodgett maze after 30 random moves,
  with its topology graph, current nodes and masks; ``transform_blodgett_cells.json`` has the robot's cell,
  heading and step count at that point so that a test can put the robot back there.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parents[1]))  # tests/

from test_slam import CFG, _loop_frames  # noqa: E402
from test_transform import _maze_env  # noqa: E402

from torchrl_ratslam.ratslam import RatSLAM  # noqa: E402


def main() -> None:
    frames = _loop_frames(12, seed=7, laps=3)
    slam = RatSLAM(CFG, batch_size=(2,))
    for f in frames[:17]:
        slam.step(torch.stack([f, f.flip(1)]), vtrans=1.0, vrot=0.5, dt=0.1)
    slam.save(HERE / "slam_b2_f32.safetensors")

    acts = torch.randint(0, 4, (60,), generator=torch.Generator().manual_seed(6))
    env = _maze_env("blodgett")
    td = env.reset()
    for a in acts[:30]:
        td = env.step(td.set("action", a[None]))["next"]
    env.transform.save(HERE / "transform_blodgett.safetensors")
    core = env.base_env.core
    robot = {k: getattr(core, k).tolist() for k in ("cell", "heading", "steps")}
    (HERE / "transform_blodgett_cells.json").write_text(json.dumps(robot) + "\n")


if __name__ == "__main__":
    main()
