# @package _global_
# Where a point of the chapter-5 suite (conf/chapter5/) writes: multirun/suite/<point>/, in place of its
# experiment's multirun/<experiment>/<overrides>/ (see suite.yaml).
hydra:
  sweep:
    dir: multirun/suite
    subdir: ${hydra:runtime.choices.chapter5}
