# An Optuna study over the natural actor-critic's step sizes and feature scaling (pip install ".[sweep]"):
#   mp-train -m hydra/sweeper=optuna_nac train.steps=10000
#   mp-train -m hydra/sweeper=optuna_nac hydra/launcher=joblib hydra.launcher.n_jobs=2 hydra.sweeper.n_jobs=2
# Each trial trains once and returns its objective; the best trial is written to
# <sweep dir>/optimization_results.yaml. This extends the plugin's `optuna` (TPE sampler).
defaults:
  - optuna
  - _self_

direction: minimize
study_name: nac_step_sizes
storage: null          # e.g. sqlite:///nac_study.db: the study is kept there and a later run goes on with it
n_trials: 40
n_jobs: 1              # trials per batch: with hydra/launcher=joblib, run in parallel
max_failure_rate: 1.0  # a diverged trial (NaN) is recorded as failed and the study goes on
sampler:
  seed: 0              # the same trials again for the same results
  n_startup_trials: 10 # random trials before TPE models the good ones
params:
  # the objective: the mean training AME over the whole run (see train.objective in config.yaml),
  # so the best trial is the one that converges early and stays converged, not the one that is low at the end
  train.objective: mean
  agent.alpha: tag(log, interval(0.02, 0.5))      # critic and natural-gradient step (default 0.1)
  agent.beta: tag(log, interval(0.001, 0.1))      # actor step (0.01)
  agent.xi: tag(log, interval(0.001, 0.1))        # average-reward step (0.01)
  agent.feature_gain: tag(log, interval(0.1, 2.0))  # ‖f‖ of the scaled features (0.5)
  agent.feature_scaling: choice(standardize, standardize_l2, rms_l2, l2)  # `none` diverges: left out
