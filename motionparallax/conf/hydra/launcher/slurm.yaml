# A multirun's jobs as SLURM jobs (one job array), through submitit (pip install ".[cluster]"):
#   mp-train -m hydra/launcher=slurm seed=0,1,2 hydra.launcher.partition=gpu
# This extends the plugin's `submitit_slurm` (every field of its schema can be set here or on the command
# line as hydra.launcher.<field>=...). Edit what your cluster needs:
defaults:
  - submitit_slurm
  - _self_

partition: null        # your partition (sinfo lists them); null: the cluster's default
account: null          # the account to charge, where your cluster asks for one
qos: null
timeout_min: 120       # wall-clock limit per job; a default run takes 6-9 min on one core, a parallax one ~10 min
cpus_per_task: 2       # one for training (train.threads=1), one for the writer and the OS
mem_gb: 8
gpus_per_node: null    # 1 with device=cuda (null: no --gpus-per-node flag)
tasks_per_node: 1      # one training process per job
nodes: 1
array_parallelism: 64  # at most this many of the sweep's jobs run at once
# Near the time limit SLURM signals the job signal_delay_s early. submitit's own signal (USR2) would end
# the run mid-step; SIGTERM instead makes training stop gracefully: the step finishes, checkpoints/last.pt
# is written, train_summary.json says "interrupted": "SIGTERM" (so does pre-emption). Go on from there with
# train.resume=<that job's dir>.
signal_delay_s: 120
max_num_timeout: 0     # no automatic re-submission (it would start the run again from step 0)
setup: null            # shell lines run before the job, e.g. ["module load cuda", "source ~/mp/.venv/bin/activate"]
additional_parameters: # any other sbatch option, e.g. constraint: a100, mail-type: END
  signal: TERM@${..signal_delay_s}
