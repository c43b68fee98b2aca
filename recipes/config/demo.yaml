# `make demo`: the grid (every method x 1 and 5 shots, seed 0) on mini, sized to finish in
# about an hour on 2 CPU cores (BENCHMARKS.md). The full settings are the grid's defaults (grid.yaml).
#   python recipes/grid.py --config-name demo
defaults:
  - grid
  - _self_
suite: mini
train:
  steps: 3000
session:
  steps: 150
eval:
  episodes: 5
  repeats: 1
out_root: outputs/demo/${suite}
