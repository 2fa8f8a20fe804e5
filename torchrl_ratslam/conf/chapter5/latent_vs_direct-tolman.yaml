# @package _global_
# Thesis 5.3 (Figs. 32-35): latent against direct agents, tolman maze.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=latent_vs_direct-tolman
defaults:
  - /experiment: latent_vs_direct
  - /suite_dirs
  - override /env: tolman
  - _self_
