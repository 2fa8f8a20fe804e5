# The chapter-5 suite: all five experiments on both mazes, one sweep point per file of conf/chapter5/
# (17 points: rewarded tau 3 + 4, latent vs direct 2, single vs time-fixed 2, doors 2, softmax and
# inhibition-greedy policies 2 + 2; the epsilon-greedy policies points are the latent_vs_direct runs).
#   python -m torchrl_ratslam +experiment=suite                               # one point after another
#   python -m torchrl_ratslam +experiment=suite hydra/launcher=joblib threads=1   # two at once (2 cores)
#   python -m torchrl_ratslam +experiment=suite '+chapter5=glob(rewarded_tau-*)'      # a subset
#   python -m torchrl_ratslam +experiment=suite +chapter5=doors-blodgett,doors-tolman
# Points run longest first. Every point lands in multirun/suite/<point>/ and resumes after a crash
# (resume: auto); the sweep ends with results.md, sweep_summary.csv and report_<experiment>.png across all
# points in multirun/suite/.
defaults:
  - train
  - suite_dirs     # multirun/suite/<point>/ (each point includes it again, after its experiment's own)
  - _self_

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      # every point, longest first (one-core training times measured at 30 simulations), so that a
      # parallel launcher does not end on a long point alone; +chapter5=... on the command line picks others
      +chapter5: >-
        single_vs_timefixed-tolman, latent_vs_direct-tolman, policies-tolman-inhibition_greedy,
        policies-tolman-softmax, single_vs_timefixed-blodgett, rewarded_tau-tolman-tau0.1,
        rewarded_tau-tolman-tau0.5, rewarded_tau-tolman-tau0.8, rewarded_tau-tolman-tau1.0,
        policies-blodgett-inhibition_greedy, latent_vs_direct-blodgett, policies-blodgett-softmax,
        doors-tolman, rewarded_tau-blodgett-tau0.1, rewarded_tau-blodgett-tau1.0, doors-blodgett,
        rewarded_tau-blodgett-tau0.5
  callbacks:
    sweep_summary:
      _target_: torchrl_ratslam.experiments.sweep_summary.SweepSummary
