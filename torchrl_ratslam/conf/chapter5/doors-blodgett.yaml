# @package _global_
# Thesis 5.5 (Fig. 40): one-way doors in both phases, blodgett maze.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=doors-blodgett
defaults:
  - /experiment: doors
  - /suite_dirs
  - override /env: blodgett
  - _self_
