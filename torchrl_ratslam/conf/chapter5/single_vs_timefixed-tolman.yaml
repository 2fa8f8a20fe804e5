# @package _global_
# Thesis 5.4 (Figs. 36-39): single-trial against time-fixed pre-exposure, tolman maze.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=single_vs_timefixed-tolman
defaults:
  - /experiment: single_vs_timefixed
  - /suite_dirs
  - override /env: tolman
  - _self_
