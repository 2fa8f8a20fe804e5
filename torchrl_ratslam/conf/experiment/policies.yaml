# @package _global_
# Thesis 5.5 (Fig. 41): latent against direct agents for each exploration policy; one policy per sweep point.
#   python -m torchrl_ratslam -m +experiment=policies policy=epsilon_greedy,softmax,inhibition_greedy
# (softmax / inhibition-greedy beta: 5 on Blodgett, 10 on Tolman, as in the thesis: policy.beta=10)
defaults:
  - override /env: tolman
  - override /agent: dyna_dsr
  - override /policy: epsilon_greedy

experiment:
  name: policies
  arms:
    - {name: latent, pre_trials: 50, pre_design: single_trial}
    - {name: direct, pre_trials: 0}
  snapshot_trials: null   # SR / Q kept at the start of these trials; null: -50, 0, 24, 49, 50 (50: after the last)
  sr_rows: null                           # states drawn on the maze (null: blodgett 0, 10; tolman 0, 19)
  tf_starts: null                         # time-fixed start cycle (null: the thesis's, per maze)
  target_arm: null

simulations: 30          # per arm
trials: 50               # rewarded trials
premap: true
resume: auto             # the same command continues a killed run (crash-safe), or starts afresh
checkpoint_every: 5
policy:
  tau: null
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
