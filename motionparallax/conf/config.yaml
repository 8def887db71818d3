# motionparallax training config. Compose with e.g. `mp-train data=shift task=vergence seed=1`.
defaults:
  - coder: mp       # before task: a task may choose another coder (task=vergence, task=parallax: coder=mp_finest)
  - agent: nac
  - task: vergence
  - data: shift
  - perturb: none   # a change of the body (perturb=lateral_step|focal|eye_baseline|blur|misalign, perturb.value=V)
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
  resume: null           # a checkpoint or run dir to continue from, bit for bit (same config but train.steps etc.;
                         # with another perturb=: the run goes on with the changed body from the checkpoint's step);
                         # auto: this run directory's latest checkpoint if it has one, else a fresh start — so a
                         # job that is requeued (SLURM) or simply run again with the same hydra.run.dir continues
  fused: true           # the step on plain tensors (motionparallax/fused.py); false: TorchRL's env.step/loss/backward
  threads: 1             # torch intra-op threads: 1 = one core per job of a parallel sweep; for a single run use every
                         # core (train.threads=2 here: at B ≤ 4 the two scales then run side by side, 1.4× faster)
  progress: true         # tqdm progress bar
  calibrate: true        # parallax, looming: fit the depth head on known depths after training; false keeps the
                         # resumed checkpoint's head (a run continued on a changed body: the stale head)
  objective: final       # what the app returns to a sweeper (Optuna minimises it), from the logged training AME:
                         # final: the last value (train_ame_px); mean: the mean over the run (train_ame_mean_px),
                         # low when it falls early and stays low; tail: the mean over the last objective_tail of it
  objective_tail: 0.5    # the fraction of the logged points that `tail` averages
  select:                # parallax, looming: the stop chosen on validation (motionparallax/runtime/selection.py)
    after: ${oc.select:task.select_after,null}  # null: the run's end is its model (the task's choice; looming 30000);
                         # a step: the step checkpoints from it on and the end compete on greedy sweeps of the set
                         # below, the one that fixates best becomes checkpoints/best.pt (a run directory's model)
    builtin_seed: 2      # the validation set: fresh built-in textures of this seed, the project's validation seed
                         # (training: data.builtin_seed; mp-evaluate's fresh set: data.builtin_seed=1)
    builtin_count: 32
    images: null         # or a folder of validation images instead
    sweeps: 20           # greedy sweeps per training depth (each a new scene), the same for every candidate

selfcal:                 # mp-train train.resume=<integrated run> perturb=NAME perturb.value=V train.steps=N: the cues
                         # continue N agent steps each on the changed body, recalibrating without ground truth
                         # (motionparallax/apps/selfcal.py, docs/selfcal.md)
  every: 5000            # agent steps of every cue between recalibration rounds (and points of the recovery curves)
  recalibrate: true      # false: the depth heads stay as they were at the change (the stale control)
  lengthen: true         # a refitted sideways sweep that now sees less parallax (a shorter step) takes more steps
  match_eyes: true       # an eye with much finer detail than the other is blurred to match it for the stereo cue
  scenes: 60             # unlabelled scenes a round reads (the cues' training images), each from both ends of the
                         # head's forward travel
  tolerance: 0.1         # a cue whose motion gain (its depth change over the known travel) is within this of 1 is valid
  eval_scenes: 240       # labelled scenes of the recovery curves (only the report reads their depths); 60 were
                         # too few for bounds of 0.1 px and 1.5x (docs/selfcal.md, session 16); ~1 min an evaluation
  eval_images: null      # photographs training never saw, for the recovery curves; null: the built-in set, seed 1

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
