"""Run the main job and SIGKILL itself at a chosen point (a helper of tests/test_resume_kill.py, not a test).

    python tests/kill_driver.py MODE N [overrides ...]

MODE ``step``: killed at the N-th env step of the training loop (before it is learnt from);
``commit``: inside the N-th checkpoint save, after its snapshot folder is complete, before
``checkpoint.json`` is replaced; ``write``: inside the N-th checkpoint save, half-way through writing its
state file; ``none``: not killed.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _arm(mode: str, n: int) -> None:
    from torchrl_ratslam.experiments import checkpoint, training

    count = [0]

    def hit() -> bool:
        count[0] += 1
        return count[0] == n

    if mode == "step":
        step = training.TrainingLoop.step

        def killing_step(self, data):
            if hit():
                _die()
            return step(self, data)

        training.TrainingLoop.step = killing_step
    elif mode == "commit":
        write = checkpoint.atomic_write_text

        def killing_write(path, text):
            if Path(path).name == checkpoint.POINTER_NAME and hit():
                _die()
            return write(path, text)

        checkpoint.atomic_write_text = killing_write
    elif mode == "write":
        save = checkpoint.atomic_save_tensors

        def killing_save(tensors, path, metadata):
            if Path(path).name == checkpoint.STATE_FILE and hit():
                Path(path).write_bytes(b"\0" * 4096)  # a torn file where the state was going
                _die()
            return save(tensors, path, metadata)

        checkpoint.atomic_save_tensors = killing_save
    elif mode != "none":
        raise SystemExit(f"unknown mode {mode!r}")


if __name__ == "__main__":
    _arm(sys.argv[1], int(sys.argv[2]))
    sys.argv = ["torchrl_ratslam.train", *sys.argv[3:]]
    from torchrl_ratslam.train import main

    main()
