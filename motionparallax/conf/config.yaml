# motionparallax training config. Compose with e.g. `mp-train data=shift task=vergence seed=1`.
defaults:
  - coder: mp       # before task: a task may choose another coder (task=vergence, task=parallax: coder=mp_finest)
  - agent: nac
  - task: vergence
  - data: shift
  - override hydra/help: train   # mp-train --help
  - _self_

seed: 0          # drives Python, NumPy, torch and every env
device: cpu      # or cuda

train:
  steps: ${task.train_steps}   # agent steps (each of the num_envs eyes moves once per step); default: the task's
  num_envs: ${task.num_envs}   # B eyes in one env batch, sharing one dictionary and policy; default: the task's
  log_every: 250         # TensorBoard scalars every so many steps
  atoms_every: 5000      # dictionary atoms as images
  checkpoint_every: 10000
  resume: null           # a checkpoint or run dir to continue from, bit for bit (same config but train.steps etc.);
                         # auto: this run directory's latest checkpoint if it has one, else a fresh start — so a
                         # job that is requeued (SLURM) or simply run again with the same hydra.run.dir continues
  fused: true           # the step on plain tensors (motionparallax/fused.py); false: TorchRL's env.step/loss/backward
  threads: 1             # torch intra-op threads: 1 = one core per job of a parallel sweep; for a single run use every
                         # core (train.threads=2 here: at B ≤ 4 the two scales then run side by side, 1.4× faster)
  progress: true         # tqdm progress bar
  objective: final       # what the app returns to a sweeper (Optuna minimises it), from the logged training AME:
                         # final: the last value (train_ame_px); mean: the mean over the run (train_ame_mean_px),
                         # low when it falls early and stays low; tail: the mean over the last objective_tail of it
  objective_tail: 0.5    # the fraction of the logged points that `tail` averages

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    # 0_seed=0, 1_seed=1: TensorBoard names a sweep's runs by their values.  An Optuna study's trials (values
    # too long for a file name): 0_nac_step_sizes, ... by the study's name; the HParams dashboard has the values
    subdir: ${hydra.job.num}_${oc.select:hydra.sweeper.study_name,${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [train.progress, train.threads, train.resume]   # bookkeeping, not what a job is
