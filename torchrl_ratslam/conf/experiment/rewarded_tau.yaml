# @package _global_
# Thesis 5.2 (Figs. 30-31): the rewarded task with true exploration tau; no pre-mapping (the agent maps the
# maze as it explores), escape latency and the trial at which all states are known. One tau per sweep point:
#   python -m torchrl_ratslam -m +experiment=rewarded_tau env=blodgett policy.tau=0.1,0.5,1.0
#   python -m torchrl_ratslam -m +experiment=rewarded_tau env=tolman policy.tau=0.1,0.5,0.8,1.0
defaults:
  - override /env: tolman
  - override /agent: dyna_dsr
  - override /policy: epsilon_greedy

experiment:
  name: rewarded_tau
  arms:
    - {name: direct, pre_trials: 0}
  snapshot_trials: null   # SR / Q kept at the start of these trials; null: 0, 24, 49, 50 (50: after the last)
  sr_rows: null                           # states drawn on the maze (null: blodgett 0, 10; tolman 0, 19)
  tf_starts: null                         # time-fixed start cycle (null: the thesis's, per maze)
  target_arm: null

simulations: 30          # per arm
trials: 50               # rewarded trials
premap: false
resume: auto             # the same command continues a killed run (crash-safe), or starts afresh
checkpoint_every: 5
policy:
  tau: 1.0
transform:
  max_nodes: 128

hydra:
  job:
    name: train
    config:
      override_dirname:
        exclude_keys: [experiment, resume, progress, plots, checkpoint_every, logger]
  run:
    dir: outputs/${experiment.name}/${env.layout}/${hydra:job.override_dirname}
  sweep:
    dir: multirun/${experiment.name}
    subdir: ${hydra:job.override_dirname}
  callbacks:
    sweep_summary:   # a -m sweep ends with results.md, sweep_summary.csv and figures in its sweep dir
      _target_: torchrl_ratslam.experiments.sweep_summary.SweepSummary
