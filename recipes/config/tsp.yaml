# python recipes/tsp.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: tsp
  - _self_
