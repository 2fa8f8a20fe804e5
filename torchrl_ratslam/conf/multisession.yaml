# python -m torchrl_ratslam.multisession study=lab_tour     : one multisession study (thesis 4.3)
# python -m torchrl_ratslam.multisession -m study=virtual_tour,lab_tour,rat_sessions   : all three
# Writes results.json, results.md, maps.png (and stages.png for two-session studies) into hydra's output dir.
defaults:
  - study: lab_tour
  - _self_

hydra:
  job:
    name: multisession
    chdir: false
  run:
    dir: outputs/multisession/${study.name}
  sweep:
    dir: multirun/multisession
    subdir: ${study.name}
