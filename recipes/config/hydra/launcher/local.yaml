# The grid on local worker processes (joblib), N at once:
#   python recipes/grid.py suite=mini hydra/launcher=local hydra.launcher.n_jobs=2
# Each job uses one core for training and eval.num_workers for evaluation; jobs sharing a base
# session wait on its lock and load it.
defaults:
  - joblib
n_jobs: 2
