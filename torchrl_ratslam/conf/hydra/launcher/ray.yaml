# @package hydra.launcher
# Sweep points as Ray tasks (pip install hydra-ray-launcher): a local Ray started on this machine, or an
# existing cluster with hydra.launcher.ray.init.address=auto (or ray://HOST:10001).
#   python -m torchrl_ratslam +experiment=latent_vs_direct -m hydra/launcher=ray
# Fields are hydra_plugins.hydra_ray_launcher._config.RayLauncherConf's: ray.init goes to ray.init(),
# ray.remote to ray.remote() of each point (its resources).
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:
    address: null         # null: start a local Ray; auto: join the running cluster
    num_cpus: null        # CPUs the local Ray may use (null: all)
  remote:
    num_cpus: 1           # CPUs reserved per point
    max_calls: 1          # a fresh worker process per point
