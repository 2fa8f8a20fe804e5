# python -m torchrl_ratslam.tune -m            : tune RatSLAM on tune.tours (Optuna TPE, 60 trials, seed 0)
# python -m torchrl_ratslam.tune               : score the ratslam preset below on tune.tours (one trial)
# Objective: thesis Eq. 4.11 summed over tune.tours (torchrl_ratslam.ratslam.tuning); the sweep ends with
# best_preset.yaml, trials.csv, generalisation.md/.json, objective_history.png, maps.png in its sweep dir.
defaults:
  - ratslam: virtual_tour     # the default parameters: the start of the search and the baseline it is compared with
  - override hydra/sweeper: optuna
  - override hydra/sweeper/sampler: tpe
  - _self_

tune:
  tours: [lab_small_ccw]              # training tours v_k: lab_small_ccw|cw, lab_large_ccw|cw, lab_eight, virtual_tour
  test_tours: [lab_small_cw, lab_eight]   # held out: scored for the default and the best set after the sweep
  laps: 2.0                           # laps of each tour
  fps: 5.0                            # frames per second (the robot drives at 0.3 m/s; the ellipse at 0.5 m/s)
  height: 64                          # rendered panorama (360 degrees)
  width: 256
  odometry: visual                    # visual (RatSLAM's visual odometry from the images) | wheel (exact odometry)
  a: 0.5                              # recommended band [a, b] of R = templates / experiences
  b: 0.9
  penalty: band                       # band: 0 inside [a, b] (the thesis's description) | printed: Eq. 4.11 as printed
  objective: regularised              # regularised (Eq. 4.11) | unregularised (Eq. 4.10): what a trial returns
  spacing: 0.05                       # ICP sampling (m) of maps and paths
  failure_score: 1.0e4                # a tour whose map failed (RatSLAM raised or diverged, < 3 experiences)
  progress: true
  datasets: {}                        # your recordings as tours: {name: {source: video or image folder, odometry: CSV, fps: null}}

hydra:
  job:
    name: tune
    chdir: false
  run:
    dir: outputs/tune/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/tune/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    tune_summary:
      _target_: torchrl_ratslam.tune.TuneSummary
  sweeper:
    direction: minimize
    study_name: ratslam_tuning
    storage: null
    n_trials: 60
    n_jobs: 8                         # trials asked at once: one batch for the launcher (population: one RatSLAM)
    sampler:
      seed: 0
      n_startup_trials: 16
    params:                            # the thesis's main knobs, typed ranges
      ratslam.vt_match_threshold: tag(log, interval(0.01, 0.2))
      ratslam.pc_vt_inject_energy: tag(log, interval(0.01, 1.0))
      ratslam.exp_delta_pc_threshold: interval(0.5, 8.0)
      ratslam.pc_cell_x_size: tag(log, interval(0.1, 2.0))
      ratslam.vtrans_scaling: tag(log, interval(1.0, 300.0))
      ratslam.vtrans_max: tag(log, interval(0.05, 2.0))
      ratslam.vt_shift_match: int(interval(2, 10))
      ratslam.template_x_size: choice(64, 128)
