# motionparallax training config. Compose with e.g. `mp-train data=shift task=vergence seed=1`.
defaults:
  - task: vergence
  - data: shift
  - coder: mp
  - agent: nac
  - _self_

seed: 0          # drives Python, NumPy, torch and every env
device: cpu      # or cuda

train:
  steps: ${task.train_steps}   # agent steps (each of the num_envs eyes moves once per step); default: the task's
  num_envs: ${task.num_envs}   # B eyes in one env batch, sharing one dictionary and policy; default: the task's
  log_every: 250         # TensorBoard scalars every so many steps
  atoms_every: 5000      # dictionary atoms as images
  checkpoint_every: 10000
  resume: null           # a checkpoint or run dir to continue from, bit for bit (same config but train.steps etc.)
  threads: 1             # torch intra-op threads (1 is fastest for B = 1 on a small CPU)
  progress: true         # tqdm progress bar

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
