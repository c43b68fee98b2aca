# python recipes/sprompts.py suite=mini shots=1 seed=0
defaults:
  - fsail
  - override method: sprompts
  - _self_
