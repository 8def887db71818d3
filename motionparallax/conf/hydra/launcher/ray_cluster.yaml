# A multirun's jobs as Ray tasks on a Ray cluster (pip install ".[ray]": hydra-ray-launcher and Ray):
#   ray start --head                                   # or an existing cluster: see address below
#   mp-train -m hydra/launcher=ray_cluster seed=0,1,2 hydra.sweep.dir=/shared/mp/sweep1
# The plugin's `ray` launcher (`ray.init(**init)`, each job `ray.remote(**remote)`), written out here
# without the plugin's schema, so the config composes even where the plugin is not installed.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:
    # auto: the cluster this machine belongs to (`ray start`), or $RAY_ADDRESS where it is set;
    # a remote head through Ray Client: ray://<head>:10001
    address: auto
    # given (null), so that the plugin does not set its own store size, which ray.init refuses when it
    # joins an existing cluster
    object_store_memory: null
  remote:
    num_cpus: 1        # per job: train.threads=1 uses one core
    num_gpus: 0        # 1 with device=cuda
