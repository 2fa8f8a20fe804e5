# @package hydra.launcher
# Tuning trials as populations (python -m torchrl_ratslam.tune -m hydra/launcher=population): each batch of
# hydra.sweeper.n_jobs trials runs as one batched RatSLAM whose streams hold the trials' parameter sets
# (trials that differ in template size or vt_shift_match form separate groups). For the tuning app only.
_target_: hydra_plugins.torchrl_ratslam_launcher.population_launcher.PopulationLauncher
