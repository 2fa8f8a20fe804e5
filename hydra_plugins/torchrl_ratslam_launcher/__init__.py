"""torchrl-ratslam's hydra plugins (hydra finds launchers only inside the ``hydra_plugins`` namespace)."""
