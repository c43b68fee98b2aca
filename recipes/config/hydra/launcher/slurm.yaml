# The grid on a SLURM cluster, one array job per (method, shots, seed), through submitit
# (pip install -e .[cluster]; make setup installs it):
#   python recipes/grid.py suite=fsail15 'seed=0,1,2' hydra/launcher=slurm hydra.launcher.partition=gpu
# Jobs sharing a base session wait on its lock (out_root must be on the shared file system).
defaults:
  - submitit_slurm
partition: null          # the SLURM partition (null: the cluster's default)
gpus_per_node: 0         # 1 on a GPU partition (the evaluation and training then use it)
cpus_per_task: 2         # one job trains on one core and evaluates on eval.num_workers
mem_gb: 16
timeout_min: 720         # per job; an fsail15 run on 2 CPU cores: BENCHMARKS.md
array_parallelism: 42    # jobs running at once: the whole 7 x 2 x 3 grid
