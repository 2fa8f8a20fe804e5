# @package _global_
# Thesis 5.5 (Fig. 40): one-way doors in both phases, tolman maze.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=doors-tolman
defaults:
  - /experiment: doors
  - /suite_dirs
  - override /env: tolman
  - _self_
