# @package _global_
# Thesis 5.2 (Figs. 30-31): the rewarded task, blodgett maze, true exploration tau = 0.1.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=rewarded_tau-blodgett-tau0.1
defaults:
  - /experiment: rewarded_tau
  - /suite_dirs
  - override /env: blodgett
  - _self_
policy:
  tau: 0.1
