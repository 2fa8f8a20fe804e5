# @package hydra.launcher
# Local parallel sweep points (pip install hydra-joblib-launcher):
#   python -m torchrl_ratslam +experiment=latent_vs_direct -m hydra/launcher=joblib
# Each point runs in its own loky worker process. joblib limits each worker to cpu_count() // n_jobs
# torch/OpenMP threads (1 per job on a 2-core machine) unless OMP_NUM_THREADS is set; to force one torch
# thread per job anywhere: OMP_NUM_THREADS=1 python -m torchrl_ratslam ... -m hydra/launcher=joblib
# Fields are joblib.Parallel's (hydra_plugins.hydra_joblib_launcher.config.JobLibLauncherConf); the
# backend is always loky.
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2                 # points run at once (-1: one per CPU)
backend: null
prefer: processes
require: null
verbose: 0
timeout: null             # seconds per point (loky); null: none
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
