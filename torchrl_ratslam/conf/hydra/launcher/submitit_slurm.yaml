# @package hydra.launcher
# One SLURM job per sweep point, submitted as a job array (pip install hydra-submitit-launcher):
#   python -m torchrl_ratslam +experiment=latent_vs_direct -m hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=cpu hydra.launcher.timeout_min=120
# Fields are hydra_plugins.hydra_submitit_launcher.config.SlurmQueueConf's; sbatch options without a
# field go in additional_parameters (e.g. {mail-type: END}). Job logs: <sweep dir>/.submitit/<job id>/.
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60           # wall time per point (minutes)
cpus_per_task: 2          # CPU threads of one point (torch + numba)
gpus_per_node: null       # e.g. 1 with backend=torch on a GPU partition
tasks_per_node: 1
mem_gb: 8
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null           # your cluster's partition (null: its default)
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0        # resubmissions after a timeout (runs resume from their checkpoint: resume=true)
additional_parameters: {}
array_parallelism: 64     # points running at once
setup: null               # shell lines run before the job, e.g. ["source ~/venv/bin/activate"]
