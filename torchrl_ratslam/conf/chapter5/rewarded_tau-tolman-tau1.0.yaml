# @package _global_
# Thesis 5.2 (Figs. 30-31): the rewarded task, tolman maze, true exploration tau = 1.0.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=rewarded_tau-tolman-tau1.0
defaults:
  - /experiment: rewarded_tau
  - /suite_dirs
  - override /env: tolman
  - _self_
policy:
  tau: 1.0
