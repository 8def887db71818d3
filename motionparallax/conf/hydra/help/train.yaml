# `mp-train --help` (Hydra's help, per app; `--hydra-help` is Hydra's own).
app_name: mp-train
header: "mp-train: learn active depth perception — a sparse coder and a natural actor-critic, from one cost"
footer: |-
  Every setting and its default: mp-train --cfg job    Hydra's flags (-m, --cfg, -cd ...): mp-train --hydra-help
template: |-
  ${hydra.help.header}

  Trains the coder's dictionaries and the policy together (vergence on shifted images, or motion parallax
  and its depth head), then writes TensorBoard events (tb/), checkpoints (checkpoints/) and
  train_summary.json to the run directory (outputs/DATE/TIME, or hydra.run.dir=DIR) and prints the summary.

  Usage: mp-train [KEY=VALUE ...]          one run
         mp-train -m KEY=A,B [KEY=...]     a sweep: one run per combination (multirun/DATE/TIME/N_KEY=A,...)

  Main options (KEY=VALUE; a typo'd or unknown key is refused)
    task=vergence|parallax|parallax_thesis|parallax_rig|looming   what is learned (default: vergence)
    task=integrated task.cues.stereo=RUN task.cues.parallax=RUN [task.cues.looming=RUN]
                             compose trained cue runs on one head, calibrate their fusion (docs/integration.md)
    data=shift|pybullet|recorded|serial    where the views come from (default: shift, built-in images)
    seed=0                   drives Python, NumPy, torch and every env
    train.steps=N            agent steps of each eye (default: the task's: vergence 40000, parallax 60000)
    train.num_envs=B         eyes in one batch, one shared dictionary and policy (default: the task's)
    train.threads=N          torch threads (default 1: one core per job of a parallel sweep)
    train.resume=PATH|auto   continue a run bit for bit; auto: this run directory's latest checkpoint if any
    train.select.after=STEP  parallax, looming: the step checkpoints from STEP on and the end compete on fresh
                             textures, the best fixating one is checkpoints/best.pt (looming: 30000; null: off)
    train.fused=true|false   the step on plain tensors (default) or TorchRL's env.step/loss/backward
    agent.alpha=0.1 agent.beta=0.01 agent.xi=0.01 agent.anneal_steps=10000   the natural actor-critic
    coder.k=10 coder.lr=0.5 coder.anneal_steps=300                           the sparse coder
    data.images=DIR          train on a folder of your images instead of the built-in set
    device=cpu|cuda

  Config groups (GROUP=OPTION, e.g. task=parallax)
  $APP_CONFIG_GROUPS

  Examples
    mp-train
    mp-train task=parallax data=pybullet seed=1
    mp-train -m seed=0,1,2 hydra/launcher=joblib
    mp-train -m hydra/sweeper=optuna_nac hydra.sweeper.n_trials=20
    mp-train hydra.run.dir=runs/a train.resume=auto     (run again after a requeue: it continues)

  ${hydra.help.footer}
