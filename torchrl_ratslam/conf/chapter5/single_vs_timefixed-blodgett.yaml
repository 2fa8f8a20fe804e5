# @package _global_
# Thesis 5.4 (Figs. 36-39): single-trial against time-fixed pre-exposure, blodgett maze.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=single_vs_timefixed-blodgett
defaults:
  - /experiment: single_vs_timefixed
  - /suite_dirs
  - override /env: blodgett
  - _self_
