"""``python -m torchrl_ratslam``: the main job, a Dyna-DSR agent learning the Tolman maze through RatSLAM.

Same as ``python -m torchrl_ratslam.train`` (all hydra overrides work, e.g. ``env=blodgett trials=5``).
"""

from torchrl_ratslam.train import main

if __name__ == "__main__":
    main()
