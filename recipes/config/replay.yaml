# python recipes/replay.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: replay
  - _self_
