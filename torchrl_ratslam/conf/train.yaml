# python -m torchrl_ratslam.train env=tolman agent=dyna_dsr policy=epsilon_greedy seed=0
# Swap any group from the command line (env=blodgett ratslam=maze agent=tabular_sr policy=softmax
# policy.beta=10) and sweep with -m (seed=0,1,2). Outputs go to hydra's run directory.
defaults:
  - env: tolman
  - ratslam: maze
  - agent: dyna_dsr
  - policy: epsilon_greedy
  - _self_

seed: 0
simulations: 4          # B independent simulations (env streams + agents) in one batched program
trials: 15
policy:
  tau: 0.5              # true exploration (thesis 5.1): a never-taken possible action with prob. tau; null: off
max_steps: null         # steps per trial; null: the env's own limit (env.max_steps)
premap: false           # drive the maze's fixed exploration order before the trials (latent learning)
transform:
  max_nodes: 1024
  min_range: 0.5        # thesis min_d (metres): a direction is possible when its range exceeds this
  min_move: 0.25
  view_frames: last     # last | all
  clear_on_reset: false
  initial_map: null     # a map.safetensors of an earlier run: start from its map (one stream serves every simulation)
checkpoint_every: 1     # trials
resume: false           # true: continue the run in the run directory; auto: continue it if there is one, else start
logger: csv             # csv | tensorboard (pip install tensorboard)
progress: true
plots: true
threads: null           # torch / numba threads of the run (null: torch's default); 1 per point with hydra/launcher=joblib
hydra:
  job:
    chdir: false
