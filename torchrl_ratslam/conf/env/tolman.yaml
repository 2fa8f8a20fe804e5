# tolman maze (torchrl_ratslam.envs.make_maze_env; keys = MazeConfig fields + device and seed; the run sets backend and batch_size)
_target_: torchrl_ratslam.envs.make_maze_env
device: cpu
seed: null
layout: tolman
doors: false
cell_size: 1.0
frames_per_step: 8
frame_dt: 0.1
height: 64
width: 256
fov_deg: 360.0
max_range: null
step_reward: -0.05
goal_reward: 5.0
rewarded: true
mode: single_trial
start_cells: null
goal_cells: null
max_steps: 1000
noise:
  image_std: 0.0
  range_std: 0.0
  vtrans_std: 0.0
  vrot_std: 0.0
