# `make demo`: the grid (every method, 5 shots, seed 0) on mini, sized to finish, set-up
# included, in 16-22 minutes on 2 CPU cores, by the host (BENCHMARKS.md, "make demo"): a small base
# session (as good as 4x the samples on mini's 10 evaluation episodes), short sessions, 5
# evaluation episodes per task (+-20 points per task), two jobs at a time. Both shot counts:
#   make demo ARGS="shots=1,5"          (about twice the grid's time)
# The paper's seven methods; LIBERO's lora and packnet too (a few minutes more):
#   make demo ARGS="method=finetune,replay,ewc,sprompts,lora,packnet,tsp,topic,joint"
# The full settings are the grid's defaults (grid.yaml):
#   python recipes/grid.py --config-name demo
defaults:
  - grid
  - override hydra/launcher: local
  - _self_
suite: mini
policy:
  keypose_prototypes: 64  # mini's three base tasks seed 11 templates, so 64 leave every session its own;
                          # the make-demo figures in BENCHMARKS.md were measured with 64 (128 not measured on mini)
train:
  steps: 400
  batch_size: 128
session:
  steps: 150
eval:
  episodes: 5
  repeats: 1
base_threads: 0          # the shared base trains on every core while the other job waits for it
progress: false          # two jobs share the terminal: one line per session each, no bars
out_root: outputs/demo/${suite}
hydra:
  sweeper:
    params:
      method: finetune,replay,ewc,sprompts,tsp,topic,joint
      shots: "5"
