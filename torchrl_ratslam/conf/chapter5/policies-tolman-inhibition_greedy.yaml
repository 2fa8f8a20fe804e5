# @package _global_
# Thesis 5.5 (Fig. 41): inhibition-greedy latent and direct agents, tolman maze, beta = 10.
# A point of the chapter-5 suite (python -m torchrl_ratslam +experiment=suite); alone:
#   python -m torchrl_ratslam +experiment=suite +chapter5=policies-tolman-inhibition_greedy
defaults:
  - /experiment: policies
  - /suite_dirs
  - override /env: tolman
  - override /policy: inhibition_greedy
  - _self_
policy:
  beta: 10
